"""CI proves the README: every command in the command blocks of README.md and docs/*.md runs.

The commands are read from the Markdown files themselves, so a command added to the docs is run
here with nothing to add, and one that does not run (or is not known) fails this test.

Which lines are commands:

* Fenced blocks whose language is ``bash``, ``sh``, ``shell`` or none. Blocks of any other language
  (```` ```python ````) are code to read, not commands.
* In a ``bash`` block every non-blank line that is not a ``#`` comment is a command. In a block
  without a language only a line whose first word is a program (``bruce-rl``, ``python``,
  ``python3``, ``pip``, ``tensorboard`` or one in ``.venv/bin/``) is; its other lines are diagrams
  or prose.
* A trailing ``\\`` joins the next line; ``# ...`` ends a command; ``a && b`` is two commands.

How they run: in the order of the file, in one temporary folder per file (a copy of the repo's
``policies/`` in it), so a command may use what an earlier one of the same file wrote (train
writes ``runs/main``, ``play`` films ``runs/main/kicks/policy``). ``bruce-rl`` commands run in this
process (no JAX import per command) with ``BRUCE_RL_SMOKE=1``, which shrinks every size to the
smallest run of the same code path (``bruce_rl/smoke.py``). Each must return 0, and every file it
says it writes (its parser's ``-o/--output``, ``--out``, ``--json FILE``, ``--markdown``,
``--run-dir``, ``--export``, ``--record-reference``; ``play``'s and ``report``'s defaults) must
exist and not be empty. A command identical to one already run in the same file runs once (the
README repeats its main job), and a file whose first bruce-rl commands are those an earlier file
ran first starts from a copy of that file's folder after them (docs/training.md starts with the
README's main job and its --resume). Commands that cannot run here are in ``NOT_RUN``, each with
its reason and what is checked instead; any other command that is not ``bruce-rl`` fails.
"""

from __future__ import annotations

import functools
import importlib.metadata
import json
import importlib.util
import re
import shlex
import shutil
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from bruce_rl.cli.main import build_parser, main

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
SHELL = {"bash", "sh", "shell"}
PROGRAMS = re.compile(r"^(bruce-rl|python3?|pip|tensorboard|\.venv/bin/\S+)(\s|$)")
OUTPUT_DESTS = ("output", "out", "json", "markdown", "run_dir", "export", "record_reference")


# ----------------------------------------------------------------------------- reading the docs
@dataclass(frozen=True)
class Command:
    file: str
    line: int
    text: str                      # one command: no comment, no continuation, no '&&'

    @property
    def argv(self) -> list[str]:
        return shlex.split(self.text)


def commands(path: Path) -> list[Command]:
    """The commands of ``path``'s command blocks, in order (the rules are the module docstring's)."""
    out: list[Command] = []
    lang = None                    # None: outside a block
    pending, start = "", 0
    for n, raw in enumerate(path.read_text().splitlines(), 1):
        fence = re.match(r"^\s*```\s*(\S*)", raw)
        if fence:
            if lang is not None and pending:
                raise AssertionError(f"{path.name}:{start}: a '\\' continuation runs into the end of the block")
            lang = None if lang is not None else fence.group(1).lower()
            continue
        if lang is None or (lang and lang not in SHELL):
            continue
        line = raw.strip()
        if not pending:
            start = n
            if not line or line.startswith("#") or (not lang and not PROGRAMS.match(line)):
                continue
        joined = pending + " " + line if pending else line
        if joined.endswith("\\"):
            pending = joined[:-1].rstrip()
            continue
        pending = ""
        # shlex drops the comment and keeps quoting; '&&' separates commands
        words = shlex.split(joined, comments=True)
        part: list[str] = []
        for w in [*words, "&&"]:
            if w == "&&":
                if part:
                    out.append(Command(path.name, start, shlex.join(part)))
                part = []
            else:
                part.append(w)
    return out


# ----------------------------------------------------------------------------- what is not run
def _is_bruce_rl(argv: list[str]) -> bool:
    return Path(argv[0]).name == "bruce-rl"


def _python_m(argv: list[str], module: str) -> bool:
    return Path(argv[0]).name.startswith("python") and argv[1:3] == ["-m", module]


def _check_extras_exist(argv: list[str], cwd: Path) -> None:
    # what it would install is installed: this package, with the extras the docs name
    extras = importlib.metadata.metadata("bruce-rl").get_all("Provides-Extra") or []
    for spec in argv[2:]:
        for name in re.findall(r"\[([^\]]+)\]", spec):
            for extra in name.split(","):
                assert extra.strip() in extras, f"pip install {spec}: bruce-rl has no extra {extra!r}"


def _check_mjcf_loads(argv: list[str], cwd: Path) -> None:
    import mujoco

    (path,) = [a.split("=", 1)[1] for a in argv if a.startswith("--mjcf=")]
    mujoco.MjModel.from_xml_path(str(cwd / path))   # the file an earlier command wrote


def _check_tensorboard_logs(argv: list[str], cwd: Path) -> None:
    logdir = cwd / argv[argv.index("--logdir") + 1]
    assert any(p.stat().st_size > 0 for p in logdir.rglob("events.out.tfevents.*")), f"no event file in {logdir}"


def _check_train_parses(argv: list[str], cwd: Path) -> None:
    from bruce_rl.training import config as tconfig
    from bruce_rl.training.config import env_config

    args = build_parser().parse_args(argv[1:])
    cfg = tconfig.load(args.config, [*(args.set or []), f"engine={args.engine}"])
    for stage in cfg.stages:       # what train checks before it starts
        env_config(cfg, stage)
    assert importlib.util.find_spec("mujoco.mjx") is not None


def _check_ablation_configs(argv: list[str], cwd: Path) -> None:
    from bruce_rl.evaluation import ablation
    from bruce_rl.training import config as tconfig
    from bruce_rl.training.config import env_config

    args = build_parser().parse_args(argv[1:])
    stages = ablation.parse_list(args.stage, None, "--stage")
    for v in ablation.parse_list(args.variants, ablation.VARIANTS, "--variants"):   # each run's configuration
        cfg = tconfig.load(None, [*(args.set or []), *ablation.VARIANTS[v], "stages=" + json.dumps(stages)])
        for stage in cfg.stages:
            env_config(cfg, stage)


@dataclass(frozen=True)
class NotRun:
    matches: Callable[[list[str]], bool]
    reason: str
    check: Callable[[list[str], Path], None] | None = None   # what is checked instead


NOT_RUN = {
    "venv": NotRun(lambda a: _python_m(a, "venv"), "creates the virtual environment this test runs in"),
    "pip install": NotRun(lambda a: Path(a[0]).name == "pip" and a[1:2] == ["install"],
                          "installs the project this test imports", _check_extras_exist),
    "pytest": NotRun(lambda a: _python_m(a, "pytest"), "the test suite this test is part of"),
    "viewer": NotRun(lambda a: _python_m(a, "mujoco.viewer"), "an interactive window; its MJCF must load",
                     _check_mjcf_loads),
    "tensorboard": NotRun(lambda a: a[0] == "tensorboard",
                          "a server that runs until stopped (and not a dependency); its log folder must hold events",
                          _check_tensorboard_logs),
    "train on mjx": NotRun(lambda a: _is_bruce_rl(a) and a[1:2] == ["train"] and "mjx" in a
                           and "--coordinator" not in a,
                           "each stage compiles its own MJX training iteration, 2-7 min on this CPU, ~20 min for "
                           "all four; tests/test_training.py trains two MJX iterations and checks them against "
                           "MuJoCo C; its arguments and configuration must load",
                           _check_train_parses),
    "train across hosts": NotRun(lambda a: _is_bruce_rl(a) and a[1:2] == ["train"] and "--coordinator" in a,
                                 "waits for its peer hosts; tests/test_ppo_learns.py joins two processes through "
                                 "the same code; its arguments and configuration must load",
                                 _check_train_parses),
    "gpu check": NotRun(lambda a: _is_bruce_rl(a) and a[1:3] == ["bench", "gpu-check"],
                        "even smoke-sized it compiles MJX's step for bench sim and MJX's training iteration, "
                        "263-418 s here; its parts run in tests/test_training.py (MJX training), "
                        "tests/test_bench_sim.py and tests/test_bench_compile.py; its arguments must parse",
                        lambda a, _cwd: build_parser().parse_args(a[1:])),
    "ablation": NotRun(lambda a: _is_bruce_rl(a) and a[1:2] == ["ablation"],
                       "even smoke-sized it trains two runs of two stages and compiles six evaluations, ~7 min "
                       "here; tests/test_ablation.py runs the same machinery on one stage and one test robot and "
                       "checks what it trains and evaluates; every variant's configuration must load",
                       _check_ablation_configs),
}


def not_run(argv: list[str]) -> str | None:
    names = [name for name, nr in NOT_RUN.items() if nr.matches(argv)]
    assert len(names) <= 1, f"{shlex.join(argv)} matches several entries of NOT_RUN: {names}"
    return names[0] if names else None


# ----------------------------------------------------------------------------- running them
def outputs(argv: list[str]) -> list[str]:
    """The files and folders a bruce-rl command says it writes."""
    args = build_parser().parse_args(argv[1:])
    paths = [v for d in OUTPUT_DESTS if isinstance(v := getattr(args, d, None), str)]
    if args.group == "play" and args.output is None:
        paths.append("play.mp4")               # headless (DISPLAY is unset here)
    if args.group == "report" and args.output is None:
        paths.append(str(Path(args.dir) / "report.html"))
    return paths


def _nonempty(path: Path) -> bool:
    if path.is_dir():
        return any(p.is_file() and p.stat().st_size > 0 for p in path.rglob("*"))
    return path.is_file() and path.stat().st_size > 0


def plan(doc: Path) -> list[tuple[Command, list[str], str | None]]:
    """Every command of ``doc`` with its argv and what happens to it: None (run), "again" (a
    repeat) or its ``NOT_RUN`` entry. Raises on a command that is neither bruce-rl nor listed."""
    out, seen = [], set()
    for c in commands(doc):
        argv = c.argv
        if argv[0].startswith(".venv/bin/"):
            argv = [argv[0].removeprefix(".venv/bin/"), *argv[1:]]   # this test runs in that venv
        kind = not_run(argv)
        if kind is None:
            if not _is_bruce_rl(argv):
                raise AssertionError(f"{c.file}:{c.line}: {c.text}: not a bruce-rl command and not in NOT_RUN "
                                     "(add a reason there)")
            key = shlex.join(argv)
            kind = "again" if key in seen else None
            seen.add(key)
        out.append((c, argv, kind))
    return out


def run_keys(doc: Path) -> list[str]:
    return [shlex.join(argv) for _, argv, kind in plan(doc) if kind is None]


def _paths_read(argv: list[str]) -> list[str]:
    """Every argument that may name a file (``--mjcf=x`` gives ``x``), without a trailing ``/``;
    not the subcommand's own words (``eval``, ``model export``: a command group has a second)."""
    args = argv[3:] if argv[1:2] in (["model"], ["bench"]) else argv[2:]
    words = [a.split("=", 1)[1] if a.startswith("-") and "=" in a else a for a in args]
    return [w.rstrip("/") for w in words if w]


def _touches(word: str, path: str) -> bool:
    return word == path or word.startswith(path + "/") or path.startswith(word + "/")


@functools.lru_cache(maxsize=None)
def chains(doc: Path) -> list[list[tuple[Command, list[str], str | None]]]:
    """``plan(doc)`` cut into independent chains, each in the file's order: a command joins the
    chain of every earlier command whose written file or folder (``outputs``) it names (``play
    --policy runs/main/kicks/policy`` follows ``train --run-dir runs/main``; ``report eval/a``
    follows ``eval --out eval/a``). Repeats are left out. Each chain runs as its own test, in its
    own folder, so xdist spreads one file's commands over the workers."""
    steps = [s for s in plan(doc) if s[2] != "again"]
    parent = list(range(len(steps)))

    def root(i: int) -> int:
        while parent[i] != i:
            i = parent[i]
        return i

    written: list[tuple[int, str]] = []
    for i, (_, argv, kind) in enumerate(steps):
        for j, path in written:
            if any(_touches(w, path) for w in _paths_read(argv)):
                parent[root(i)] = root(j)
        if kind is None:
            written += [(i, p.rstrip("/")) for p in outputs(argv)]
    groups: dict[int, list] = {}
    for i, step in enumerate(steps):
        groups.setdefault(root(i), []).append(step)
    return list(groups.values())


def run_file(doc: Path, cwd: Path, capfd, folders: dict | None = None,
             store: Path | None = None, chain: list | None = None) -> list[tuple[str, float]]:
    """Run every command of ``doc`` (or only those of ``chain``, one of ``chains(doc)``) in ``cwd``
    (the current folder); returns (command, seconds).

    ``folders``: the bruce-rl commands a chain ran first -> a copy of its folder after them (kept
    in ``store``). A chain that starts with the same commands starts from that copy instead of
    running them again (training.md starts with the README's main job)."""
    steps = plan(doc) if chain is None else chain
    assert steps, f"{doc.name} has command blocks without a command"
    shutil.copytree(REPO / "policies", cwd / "policies")
    keys = [shlex.join(argv) for _, argv, kind in steps if kind is None]
    others = [[shlex.join(a) for _, a, k in ch if k is None] for d in DOCS if d != doc for ch in chains(d)] \
        if folders is not None else []
    reused = max((n for n in range(1, len(keys) + 1) if tuple(keys[:n]) in (folders or {})), default=0)
    if reused:
        shutil.copytree(folders[tuple(keys[:reused])], cwd, dirs_exist_ok=True)
    times, history = [], []
    for c, argv, kind in steps:
        where = f"{c.file}:{c.line}: {c.text}"
        if kind == "again":
            continue
        if kind is not None:
            if NOT_RUN[kind].check:
                NOT_RUN[kind].check(argv, cwd)
            times.append((f"[not run: {kind}] {c.text}", 0.0))
            continue
        history.append(shlex.join(argv))
        if len(history) <= reused:
            times.append((f"[folder of an earlier file] {c.text}", 0.0))
            continue
        t0 = time.perf_counter()
        try:
            rc = main(argv[1:])
        except SystemExit as e:             # argparse refuses it
            rc = e.code
        except Exception:  # noqa: BLE001 - a crash: its traceback is the message
            rc = traceback.format_exc()
        log = capfd.readouterr()
        times.append((c.text, time.perf_counter() - t0))
        if rc != 0:
            raise AssertionError(f"{where}\nexit {rc}\n--- stdout\n{log.out[-3000:]}\n--- stderr\n{log.err[-3000:]}")
        for p in outputs(argv):
            if not _nonempty(cwd / p):
                raise AssertionError(f"{where}: wrote no {p} (or an empty one)\n{log.out[-2000:]}")
        if any(o[:len(history)] == history for o in others):     # another file starts so: keep this folder
            dest = Path(tempfile.mkdtemp(prefix=f"{doc.stem}-{len(history)}-", dir=store))   # one per chain
            shutil.copytree(cwd, dest, dirs_exist_ok=True)
            folders[tuple(history)] = dest
    return times


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    return {}, tmp_path_factory.mktemp("doc-folders")


def _chain_params():
    """One test per chain of every doc. Chains of different files that start with the same
    command (the README's main job, which training.md starts with) share an xdist group, so the
    later one finds the earlier one's folder (``folders`` is per process)."""
    out = []
    for doc in DOCS:
        if not commands(doc):
            out.append(pytest.param(doc, None, id=doc.name))
            continue
        for chain in chains(doc):
            first = next((shlex.join(a) for _, a, k in chain if k is None), None)
            marks = [pytest.mark.xdist_group("docs-" + first)] if first and any(
                first in (shlex.join(a) for _, a, k in ch if k is None)
                for d in DOCS if d != doc for ch in chains(d)) else []
            c, argv, kind = chain[0]
            what = kind or " ".join(argv[1:3] if argv[1] in ("model", "bench") else argv[1:2])
            out.append(pytest.param(doc, chain, id=f"{doc.name}:{c.line} {what}", marks=marks))
    return out


@pytest.mark.parametrize("doc,chain", _chain_params())
def test_every_command_of_the_doc_runs(doc, chain, tmp_path, monkeypatch, capfd, folders):
    if chain is None:
        pytest.skip(f"{doc.name}: no command blocks")
    import jax

    monkeypatch.setenv("BRUCE_RL_SMOKE", "1")
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.delenv("DISPLAY", raising=False)     # play writes MP4s instead of opening a viewer
    monkeypatch.chdir(tmp_path)
    # smoke runs execute each compiled step a few times: XLA's optimisations cost more than they save
    before = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", True)
    try:
        times = run_file(doc, tmp_path, capfd, *folders, chain=chain)
    finally:
        jax.config.update("jax_disable_most_optimizations", before)
    print("\n".join(f"{s:7.1f} s  {t}" for t, s in times))   # the cost of each command: `pytest -rP`


# ----------------------------------------------------------------------------- the reader itself
def test_reader_follows_the_rules(tmp_path):
    md = tmp_path / "x.md"
    md.write_text("```bash\n"
                  "# a comment\n"
                  "bruce-rl eval --policy policies/stand \\\n"
                  "    --out eval/a   # why\n"
                  "python3 -m venv .venv && .venv/bin/pip install -e \".[test]\"\n"
                  "```\n"
                  "```python\nimport bruce_rl\n```\n"
                  "```\npolicy folder  --bruce-rl export-->  policy.onnx\nbruce-rl report eval/a\n```\n")
    assert [c.text for c in commands(md)] == [
        "bruce-rl eval --policy policies/stand --out eval/a", "python3 -m venv .venv",
        ".venv/bin/pip install -e '.[test]'", "bruce-rl report eval/a"]
    assert [c.line for c in commands(md)] == [3, 5, 5, 12]


@pytest.mark.parametrize("block,needle", [
    ("mjpython -m mujoco.viewer\n", "not a bruce-rl command and not in NOT_RUN"),     # an unknown command
    ("bruce-rl model info --json\nbruce-rl report nowhere\n", r"x.md:3: bruce-rl report nowhere\nexit 2"),
])
def test_an_unknown_or_failing_command_fails(tmp_path, monkeypatch, capfd, block, needle):
    doc = tmp_path / "x.md"
    doc.write_text(f"```bash\n{block}```\n")
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    with pytest.raises(AssertionError, match=needle):
        run_file(doc, work, capfd)


def test_commands_that_read_what_another_wrote_share_its_chain(tmp_path):
    md = tmp_path / "x.md"
    md.write_text("```bash\n"
                  "bruce-rl train --run-dir runs/a\n"             # 1
                  "bruce-rl eval --policy policies/stand --out eval/s\n"
                  "bruce-rl play --policy runs/a/kicks/policy\n"  # reads inside runs/a
                  "bruce-rl eval --policy zero --out eval/z\n"     # 'eval' is the subcommand, not eval/s
                  "bruce-rl report eval/s\n"
                  "bruce-rl model export -o m.xml\n"
                  "python -m mujoco.viewer --mjcf=m.xml\n"        # a NOT_RUN check of the file
                  "bruce-rl train --run-dir runs/a --resume\n"
                  "bruce-rl train --run-dir runs/a\n"             # a repeat: left out
                  "```\n")
    assert [[c.line for c, _, _ in ch] for ch in chains(md)] == [[2, 4, 9], [3, 6], [5], [7, 8]]


def test_the_outputs_a_command_names():
    assert outputs(["bruce-rl", "model", "info", "--json"]) == []             # a flag, not a file
    assert outputs(["bruce-rl", "model", "check", "--json", "c.json"]) == ["c.json"]
    assert outputs(["bruce-rl", "train", "--run-dir", "runs/x", "--export", "p"]) == ["runs/x", "p"]
    assert outputs(["bruce-rl", "eval", "--policy", "zero"]) == ["eval"]      # the default folder
    assert outputs(["bruce-rl", "play", "--seconds", "1"]) == ["play.mp4"]
    assert outputs(["bruce-rl", "report", "eval/a"]) == ["eval/a/report.html"]
    assert outputs(["bruce-rl", "mpc", "--record-reference", "g.json"]) == ["g.json"]


def test_every_not_run_entry_is_used():
    # the list stays short: an entry no doc needs any more goes
    used = {kind for doc in DOCS for _, _, kind in plan(doc)}
    assert set(NOT_RUN) <= used, f"NOT_RUN entries no doc uses: {sorted(set(NOT_RUN) - used)}"


def test_smoke_mode_shrinks_only_when_asked(monkeypatch):
    from bruce_rl import smoke
    from bruce_rl.evaluation.scenarios import PUSHES, Suite

    parse = build_parser().parse_args
    monkeypatch.delenv("BRUCE_RL_SMOKE", raising=False)
    args = smoke.shrink(parse(["train", "--minutes", "15"]))
    assert args.minutes == 15 and args.set is None                  # a real run is left alone
    monkeypatch.setenv("BRUCE_RL_SMOKE", "0")
    assert smoke.shrink(parse(["bench", "env"])).envs == 256
    monkeypatch.setenv("BRUCE_RL_SMOKE", "1")
    args = smoke.shrink(parse(["train", "--minutes", "15", "--set", "ppo.num_envs=512"]))
    assert args.minutes is None and args.set[0] == "ppo.num_envs=512" and "ppo.num_envs=8" in args.set[1:]
    assert smoke.shrink(parse(["train", "--resume"])).set is None    # --resume refuses --set
    suite = smoke.shrink(parse(["eval", "--suite", "paper"])).suite
    assert isinstance(suite, Suite) and suite.name == "paper" and suite.episodes == 1
    assert len(suite.pushes) == len(PUSHES) and max(p.duration_s for p in suite.pushes) == 1.0
    args = smoke.shrink(parse(["bench", "formulations", "--callgrind"]))
    assert (args.envs, args.steps, args.repeats, args.only, args.callgrind) == (2, 10, 1, "serial", True)
    args = smoke.shrink(parse(["bench", "compile", "--engine", "mjx"]))
    assert (args.envs, args.variants, args.only) == (2, "serial", "step")
