"""``bruce-rl ablation``: does training on the closed chains (and their backlash) make a better
policy? The paper's thesis (its controlled comparison is left to future work, §V), measured in
simulation, where the "real robot" is the highest-fidelity model.

Each training model (``VARIANTS``, a set of ``--set`` overrides of the one training
configuration: the robot is part of it and of every policy's metadata) trains the same stages
with the same seeds and the same budget; every policy is then evaluated, in MuJoCo C, on

* the **test robot**: all chains closed (the loop / point constraints), the backlash of every
  mechanism fixed at each of ``TEST_BACKLASH_DEG``, the rest of the training randomisation and
  the stage's kicks;
* its **own training model** (its training randomisation as it was): the gap between the two is
  the sim-to-"real" gap of the paper.

Results: ``OUT/ablation.json`` (every run of the invocation), ``ablation.csv``, ``ablation.md`` (the table, survival
with 95 % Wilson intervals over the pooled episodes of the seeds) and ``ablation.png`` (survival vs
the test robot's backlash, one line per training model). A run folder ``OUT/<variant>/seed<k>``
that already holds a finished run is evaluated as it is, once: ``OUT/evaluations.json`` keeps every
evaluation made there, which a later invocation reuses; an unfinished run is resumed. ``jobs`` > 1
trains that many runs at once, each in a spawned process pinned to its share of the cores.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path

from bruce_rl.files import UserError, atomic_path, atomic_write

#: training model -> its overrides of the training configuration (``--set`` syntax)
VARIANTS = {
    "serial": ("env.model.mechanisms=none", "env.randomization.backlash_deg=[0.0, 0.0]"),
    "closed": ("env.randomization.backlash_deg=[0.0, 0.0]",),
    "backlash": (),                              # closed chains, backlash randomised as in training
    "poly": ("env.model.four_bar=poly", "env.model.five_bar=poly"),
    "rods": ("env.model.four_bar=rod", "env.model.five_bar=rod"),
}
DESCRIPTIONS = {
    "serial": "serial robot (every mechanism open: the ideal serial mappings)",
    "closed": "closed chains, no backlash",
    "backlash": "closed chains, backlash randomised 0-1 deg (today's training)",
    "poly": "closed chains, polynomial four-bar and five-bar couplings, backlash randomised",
    "rods": "closed chains, four-bar and five-bar couplers as distance constraints (rods), backlash randomised",
}
TEST_BACKLASH_DEG = (0.5, 1.0)


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def parse_list(text: str, allowed=None, what: str = "") -> list[str]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise UserError(f"{what}: give a comma list")
    if allowed is not None:
        bad = [x for x in items if x not in allowed]
        if bad:
            raise UserError(f"{what}: unknown {bad}; choose from {', '.join(allowed)}")
    return items


def train_runs(out: Path, variants, seeds, stages, settings=(), minutes: float | None = None,
               steps: int | None = None, say: Callable[[str], None] = print,
               jobs: int = 1) -> dict[tuple[str, int], Path]:
    """Train (or resume) every variant x seed; returns their run folders. ``jobs`` > 1 trains that
    many runs at once, each in its own process on its own share of the cores."""
    from bruce_rl.training import config as tconfig

    runs, todo = {}, []
    # seed-major: a run stopped part-way leaves every variant trained on the first seeds
    for seed in seeds:
        for v in variants:
            run_dir = out / v / f"seed{seed}"
            runs[(v, seed)] = run_dir
            if _finished(run_dir, stages):
                say(f"[ablation] {v} seed {seed}: trained ({run_dir})")
                continue
            resume = (run_dir / "config.json").is_file()
            say(f"[ablation] {v} seed {seed}: {'resuming' if resume else 'training'} {','.join(stages)} in {run_dir}")
            # the run's own end-of-stage evaluation is the ablation's job, on the test robot
            run_settings = [*settings, *VARIANTS[v], f"ppo.seed={seed}", "stages=" + json.dumps(list(stages)),
                            "eval_episodes=0", "video_seconds=0"]
            tconfig.load(None, run_settings)        # a bad --set fails here, before any run starts
            todo.append((run_dir, run_settings, resume))
    if jobs <= 1:
        for run_dir, run_settings, resume in todo:
            _train_one(run_dir, run_settings, resume, minutes, steps, say)
    elif todo:
        _train_parallel(todo, minutes, steps, jobs, say)
    return runs


def _finished(run_dir: Path, stages) -> bool:
    """Whether ``run_dir`` holds a run of ``stages`` that is done; a run of other stages is refused
    (its saved configuration is what a resume would train, not ``stages``)."""
    progress = run_dir / "progress.json"
    if not progress.is_file():
        return False
    recorded = json.loads(progress.read_text())["stages"]
    if list(recorded) != list(stages):
        raise UserError(f"{run_dir} holds a run of the stages {','.join(recorded)}, not {','.join(stages)}: "
                        f"give another --out (a resumed run trains the stages it was started with)")
    return all(r.get("status") == "done" for r in recorded.values())


def _train_one(run_dir: Path, run_settings, resume: bool, minutes, steps, say=print) -> None:
    from bruce_rl.training import config as tconfig
    from bruce_rl.training.run import train

    train(tconfig.load(None, run_settings), run_dir, resume=resume, minutes=minutes, steps=steps, say=say)


def core_groups(jobs: int) -> list[list[int]]:
    """The cores this process may use, split into ``jobs`` contiguous groups as even as they go."""
    from bruce_rl.engines.base import usable_cores

    cores = usable_cores()
    if not 1 <= jobs <= len(cores):
        raise UserError(f"--jobs {jobs}: this process may use {len(cores)} core(s); give --jobs 1 to {len(cores)}")
    return [cores[i * len(cores) // jobs:(i + 1) * len(cores) // jobs] for i in range(jobs)]


def _pin(slots) -> None:
    """A worker's initialiser: keep to one group of cores (MuJoCo C's threads follow the affinity)."""
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, slots.get())


def _train_logged(run_dir: str, run_settings, resume: bool, minutes, steps) -> None:
    """One run in a worker process, its output (progress bars included) in ``RUN/train.log``."""
    import contextlib

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    with open(run_dir / "train.log", "a", buffering=1) as log, contextlib.redirect_stdout(log), \
            contextlib.redirect_stderr(log):
        _train_one(run_dir, run_settings, resume, minutes, steps, say=lambda m: print(m, flush=True))


def _train_parallel(todo, minutes, steps, jobs: int, say) -> None:
    """``todo``'s runs, ``jobs`` at a time in spawned processes; a status line per running run
    every minute (from its progress and metrics files). A failed run cancels those not started;
    the running ones finish (or checkpoint) first, then the failure is raised."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    ctx = multiprocessing.get_context("spawn")      # a fresh interpreter: no forked JAX or MuJoCo threads
    slots = ctx.Queue()
    for group in core_groups(jobs):
        slots.put(group)
    say(f"[ablation] {len(todo)} run(s), {jobs} at a time; each one's output in RUN/train.log")
    failure = None
    with ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_pin, initargs=(slots,)) as pool:
        pending = {pool.submit(_train_logged, str(r), s, resume, minutes, steps): r for r, s, resume in todo}
        while pending:
            done, _ = wait(pending, timeout=60.0, return_when=FIRST_COMPLETED)
            for f in done:
                run_dir = pending.pop(f)
                if f.cancelled():
                    continue
                try:
                    f.result()
                except Exception as e:
                    failure = failure or UserError(f"training {run_dir} failed ({e}); its output is in "
                                                   f"{run_dir}/train.log")
                    cancelled = sum(g.cancel() for g in pending)
                    say(f"[ablation] {run_dir} failed: {cancelled} run(s) not started are cancelled, "
                        f"the running ones finish first")
                    continue
                say(f"[ablation] {run_dir}: trained")
            for f, run_dir in pending.items():
                line = _status(run_dir) if f.running() else ""
                if line:
                    say(f"[ablation] {run_dir}: {line}")
    if failure is not None:
        raise failure


def _status(run_dir: Path) -> str:
    """Where a run stands: its running stage, steps and last training survival (empty before it starts)."""
    progress = run_dir / "progress.json"
    if not progress.is_file():
        return ""
    for stage, rec in json.loads(progress.read_text())["stages"].items():
        if rec.get("status") != "done":
            from bruce_rl.training.curves import read_rows

            metrics = run_dir / stage / "metrics.csv"
            rows = read_rows(metrics) if metrics.is_file() else []
            if not rows:
                return f"{stage} starting"
            return f"{stage} {rows[-1]['env_steps']:,.0f} steps, training survival {rows[-1]['survival']:.2f}"
    return "finishing"


def test_config(policy_cfg, backlash_deg: float | None, seconds: float):
    """The policy's environment on the test robot (all chains closed, every mechanism's backlash
    ``backlash_deg``; None: the policy's own training model and randomisation), ``seconds`` long."""
    from bruce_rl.env.config import ModelConfig

    cfg = dataclasses.replace(policy_cfg, episode_steps=max(1, int(round(seconds / policy_cfg.control_dt_s))))
    if backlash_deg is None:
        return cfg
    rnd = dataclasses.replace(cfg.randomization, backlash_deg=(backlash_deg, backlash_deg))
    # point constraints: the loops with their couplers' mass, whatever the training default
    return dataclasses.replace(cfg, model=ModelConfig(four_bar="loop", five_bar="loop"), randomization=rnd)


def _evaluations(out: Path) -> list[dict]:
    """The evaluation rows made in ``out`` before (``evaluations.json``; else the last ``ablation.json``'s)."""
    for name, field in (("evaluations.json", None), ("ablation.json", "runs")):
        if (out / name).is_file():
            data = json.loads((out / name).read_text())
            return data if field is None else data[field]
    return []


def _evaluation_key(r: dict) -> tuple:
    """What makes an evaluation row one of its own: the run, its policy, the protocol, the robot."""
    return (r["variant"], r["seed"], r["stage"], r["train_steps"], r["episodes"], r["seconds"], r["where"],
            r["test_backlash_deg"], r.get("kick_scale", 1.0))


def _reusable(previous: list[dict], v: str, seed: int, stage: str, steps, episodes: int, seconds: float,
              kick_scale: float = 1.0) -> list[dict]:
    """The rows of an earlier evaluation of this very run (same stage and steps, same protocol), if complete."""
    rows = [r for r in previous if r["variant"] == v and r["seed"] == seed and r["stage"] == stage
            and r["train_steps"] == steps and r["episodes"] == episodes and r["seconds"] == seconds
            and r.get("kick_scale", 1.0) == kick_scale]
    wanted = {("test", b) for b in TEST_BACKLASH_DEG} | {("own", None)}
    return rows if {(r["where"], r["test_backlash_deg"]) for r in rows} == wanted and len(rows) == len(wanted) else []


def evaluate_runs(runs: dict, episodes: int, seconds: float, say: Callable[[str], None] = print,
                  previous: list[dict] = (), kick_scale: float = 1.0) -> list[dict]:
    """Every run's last finished (or exported) stage policy on the test robots and on its own model,
    the stage's kicks at ``kick_scale`` x their speed; a run whose evaluation is in ``previous`` (the
    rows of :func:`_evaluations`) is not evaluated again."""
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.policy import load
    from bruce_rl.training.survival import survival

    rows = []
    for (v, seed), run_dir in runs.items():
        progress = json.loads((run_dir / "progress.json").read_text())["stages"]
        stage = [s for s, r in progress.items() if (run_dir / s / "policy" / "policy.json").is_file()][-1]
        rec = progress[stage]
        earlier = _reusable(previous, v, seed, stage, rec.get("steps", rec.get("eval_steps")), episodes, seconds,
                            kick_scale)
        if earlier:
            say(f"[ablation] {v} seed {seed}: evaluated before ({len(earlier)} rows), not again")
            rows.extend(earlier)
            continue
        trained = load(run_dir / stage / "policy")
        for where, backlash in [*(("test", b) for b in TEST_BACKLASH_DEG), ("own", None)]:
            # the same test robot for every variant: from_config keeps it, one compile of its step
            env = LocomotionEnv.from_config(test_config(trained.env_config, backlash, seconds))
            r = survival(env, trained.act, episodes, kick_scale=kick_scale)
            ok = episodes - r["falls"]
            lo, hi = wilson(ok, episodes)
            o = env.bm.options
            rows.append({"variant": v, "seed": seed, "stage": stage, "where": where,
                         "test_backlash_deg": backlash, "model": o.variant, "four_bar": o.four_bar, "five_bar": o.five_bar,
                         "backlash_range_deg": list(env.cfg.randomization.backlash_deg),
                         "episodes": episodes, "seconds": seconds, "kick_scale": kick_scale,
                         "survival": r["survival"], "ci95": [lo, hi],
                         "mean_time_to_fall_s": r["mean_time_to_fall_s"],
                         "train_steps": rec.get("steps", rec.get("eval_steps")), "train_wall_s": rec.get("wall_s")})
            say(f"[ablation] {v} seed {seed} on {where}"
                + (f" (backlash {backlash} deg)" if backlash is not None else "")
                + f": survival {r['survival']:.0%} [{lo:.0%}, {hi:.0%}]")
    return rows


def pooled(rows: list[dict]) -> list[dict]:
    """Per variant and evaluation robot: the seeds' episodes pooled (survival, Wilson interval),
    the spread of the seeds' survivals, and the training cost."""
    out = []
    keys = sorted({(r["variant"], r["where"], r["test_backlash_deg"] if r["test_backlash_deg"] is not None else -1.0)
                   for r in rows}, key=lambda k: (list(VARIANTS).index(k[0]), k[1] != "test", k[2]))
    for v, where, b in keys:
        sel = [r for r in rows if r["variant"] == v and r["where"] == where
               and (r["test_backlash_deg"] if r["test_backlash_deg"] is not None else -1.0) == b]
        n = sum(r["episodes"] for r in sel)
        ok = sum(round(r["survival"] * r["episodes"]) for r in sel)
        falls = [r["mean_time_to_fall_s"] for r in sel if r["mean_time_to_fall_s"] is not None]
        out.append({"variant": v, "where": where, "test_backlash_deg": None if b < 0 else b, "seeds": len(sel),
                    "episodes": n, "survival": ok / max(n, 1), "ci95": list(wilson(ok, n)),
                    "seed_survivals": [r["survival"] for r in sel],
                    "mean_time_to_fall_s": sum(falls) / len(falls) if falls else None,
                    "train_steps_mean": sum(r["train_steps"] or 0 for r in sel) / len(sel),
                    "train_wall_s_mean": sum(r["train_wall_s"] or 0.0 for r in sel) / len(sel)})
    return out


def markdown(summary: list[dict], stages, budget: str, settings=(), kick_scale: float = 1.0) -> str:
    kicks = "the stage's kicks" if kick_scale == 1.0 else f"the stage's kicks at {kick_scale:g} x their speed"
    lines = [f"# Ablation: the training model ({','.join(stages)}, {budget} per run)", "",
             *([f"Settings of every run: `{' '.join(settings)}`.", ""] if settings else []),
             "Survival over 20-s episodes in MuJoCo C, the seeds' episodes pooled (95 % Wilson interval); "
             "test robot = all chains closed, every mechanism's backlash fixed, the rest of the training "
             f"randomisation and {kicks}; own = the policy's training model.", "",
             "| training model | evaluated on | seeds x episodes | survival [95 % CI] | seeds | mean fall (s) | "
             "steps | wall (min) |", "|---|---|---|---|---|---|---|---|"]
    for s in summary:
        on = f"test, backlash {s['test_backlash_deg']:g} deg" if s["where"] == "test" else "own training model"
        fall = "-" if s["mean_time_to_fall_s"] is None else f"{s['mean_time_to_fall_s']:.1f}"
        lines.append(f"| {s['variant']} | {on} | {s['seeds']} x {s['episodes'] // max(s['seeds'], 1)} | "
                     f"{s['survival']:.0%} [{s['ci95'][0]:.0%}, {s['ci95'][1]:.0%}] | "
                     f"{', '.join(f'{x:.0%}' for x in s['seed_survivals'])} | {fall} | "
                     f"{s['train_steps_mean']:,.0f} | {s['train_wall_s_mean'] / 60:.1f} |")
    lines += ["", *(f"* **{v}**: {DESCRIPTIONS[v]}" for v in dict.fromkeys(s["variant"] for s in summary))]
    return "\n".join(lines) + "\n"


def plot(summary: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for v in dict.fromkeys(s["variant"] for s in summary):
        pts = [s for s in summary if s["variant"] == v and s["where"] == "test"]
        x = [s["test_backlash_deg"] for s in pts]
        y = [s["survival"] for s in pts]
        err = [[s["survival"] - s["ci95"][0] for s in pts], [s["ci95"][1] - s["survival"] for s in pts]]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=4, label=v)
    ax.set_xlabel("test robot backlash (deg, every mechanism)")
    ax.set_ylabel("survival, 20 s (95 % CI)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(title="training model")
    ax.set_title("Closed-chain test robot: survival by training model")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def run(out: str | Path, variants=tuple(VARIANTS), seeds=(0, 1, 2), stages=("stand", "kicks"), settings=(),
        minutes: float | None = 15.0, steps: int | None = None, episodes: int = 100, seconds: float = 20.0,
        kick_scale: float = 1.0, say: Callable[[str], None] = print, jobs: int = 1) -> dict:
    if minutes is not None and steps is not None:
        raise UserError("give --minutes or --steps per run, not both")
    if not 0.0 <= kick_scale <= 1.0:
        raise UserError(f"--kick-scale must be in [0, 1] (a fraction of the stage's kick speeds), got {kick_scale}")
    if episodes < 1 or seconds <= 0:
        raise UserError(f"--episodes must be >= 1 and --seconds > 0, got {episodes}, {seconds}")
    core_groups(jobs)                       # a --jobs this machine cannot give fails before any training
    out = Path(out)
    t0 = time.time()
    runs = train_runs(out, variants, seeds, stages, settings, minutes, steps, say, jobs)
    previous = _evaluations(out)
    rows = evaluate_runs(runs, episodes, seconds, say, previous, kick_scale)
    # every evaluation made in OUT, this invocation's and earlier ones' (of runs it did not ask for too)
    kept = {_evaluation_key(r): r for r in [*previous, *rows]}
    atomic_write(out / "evaluations.json", json.dumps(list(kept.values()), indent=1))
    summary = pooled(rows)
    budget = f"{minutes:g} min" if minutes is not None else (f"{steps:,} steps" if steps else "the stages' budgets")
    result = {"variants": list(variants), "seeds": list(seeds), "stages": list(stages), "settings": list(settings),
              "budget": budget, "kick_scale": kick_scale, "test_backlash_deg": list(TEST_BACKLASH_DEG), "runs": rows, "summary": summary,
              "wall_s": time.time() - t0}
    atomic_write(out / "ablation.json", json.dumps(result, indent=1))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    atomic_write(out / "ablation.csv", buf.getvalue())
    md = markdown(summary, stages, budget, settings, kick_scale)
    atomic_write(out / "ablation.md", md)
    plot(summary, out / "ablation.png")
    say(md)
    say(f"[ablation] wrote {out}/ablation.json, ablation.csv, ablation.md, ablation.png")
    return result
