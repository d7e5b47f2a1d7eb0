"""``bruce-rl bench gpu-check``: the checks a GPU machine is lent for, as one command of < 10 minutes.

1. The paper's simulation-overhead table (``bench sim``: every variant, ``envs`` x ``steps``, step
   time and JIT time) on MJX and on MuJoCo Warp; an engine that cannot run here is reported as
   skipped, with the reason, not left out silently.
2. ``train_minutes`` of curriculum training on MJX (``training.run.train``: the ``bruce-rl train``
   machinery, its budget counting the compile), with ``ppo.num_envs = train_envs``; reported:
   the first iteration's time (compile + one iteration) and the env steps/s of the iterations
   after it.

Written under ``out``: ``sim_<engine>.json`` / ``.md`` (``bench sim``'s files), ``train/`` (a run
folder: ``--resume``-able, its metrics.csv per stage) and ``gpu_check.json`` / ``gpu_check.md``,
the summary, written last.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path

from bruce_rl.benchmarks import sim
from bruce_rl.files import UserError, atomic_write

CHECK_ENGINES = ("mjx", "warp")
#: the largest batch the check accepts without a GPU (the full check would take hours on a CPU)
CPU_MAX_ENVS = 1024
REDUCED = "--envs 16 --steps 20 --train-minutes 0.5 --train-envs 16"


@dataclasses.dataclass(frozen=True)
class GpuCheckConfig:
    envs: int = 8192
    steps: int = 400
    repeats: int = 2
    variants: tuple[str, ...] = sim.PAPER_VARIANTS
    engines: tuple[str, ...] = CHECK_ENGINES
    train_minutes: float = 5.0
    train_envs: int = 8192
    stages: tuple[str, ...] | None = None         # None: the whole curriculum (the minutes end it)
    settings: tuple[str, ...] = ()                # more ``train --set`` settings, applied last

    def __post_init__(self) -> None:
        for e in self.engines:
            if e not in CHECK_ENGINES:
                raise UserError(f"--engines: {e!r} is not checked here: choose from {', '.join(CHECK_ENGINES)}")
        # bench sim's own checks (steps, hold, repeats, variants), before anything runs
        sim.SimBenchConfig(engine="mjx", envs=self.envs, steps=self.steps, variants=self.variants,
                           repeats=self.repeats)
        if self.train_minutes <= 0:
            raise UserError(f"--train-minutes must be > 0, got {self.train_minutes}")
        if self.train_envs < 2 or self.train_envs % 2:
            raise UserError(f"--train-envs must be an even number >= 2 (two rollouts of every environment fill "
                            f"ppo.num_minibatches = 4 minibatches), got {self.train_envs}")

    def train_settings(self) -> list[str]:
        """``train --set`` settings of the check's run: ``train_envs`` environments with training's
        default two rollouts of each per iteration in 4 minibatches, MJX, no end-of-stage evaluation
        or video (MuJoCo C work that is not the check's), then ``settings``."""
        out = ["engine=mjx", f"ppo.num_envs={self.train_envs}", f"ppo.batch_size={self.train_envs // 2}",
               "ppo.num_minibatches=4", "eval_episodes=0", "video_seconds=0"]
        if self.stages:
            out.append("stages=" + json.dumps(list(self.stages)))
        return [*out, *self.settings]


def _refuse_used(out: Path) -> None:
    for name in ("gpu_check.json", "train"):
        if (out / name).exists():
            raise UserError(f"--out {out} already holds a GPU check ({out / name}): choose another --out or "
                            "remove that folder")


def training_speed(rows: list[dict], steps_per_iteration: int) -> dict:
    """Speed of a stage's logged iterations (``metrics.csv`` rows, in order): the first one's
    seconds (it includes the compile) and env steps/s after it (median of the iterations, and
    overall from the logged wall clock); None where there is no iteration after the first."""
    if not rows:
        return {"iterations": 0, "env_steps": 0, "first_iteration_s": None, "steps_per_s_median": None,
                "steps_per_s_overall": None}
    rest = rows[1:]
    per_iteration = sorted(r["steps_per_s"] for r in rest)
    overall = None
    if rest and rows[-1]["wall_s"] > rows[0]["wall_s"]:
        overall = len(rest) * steps_per_iteration / (rows[-1]["wall_s"] - rows[0]["wall_s"])
    return {"iterations": len(rows), "env_steps": int(rows[-1]["env_steps"]),
            "first_iteration_s": steps_per_iteration / rows[0]["steps_per_s"],
            "steps_per_s_median": per_iteration[len(per_iteration) // 2] if per_iteration else None,
            "steps_per_s_overall": overall}


def run(config: GpuCheckConfig, out: str | Path, progress: Callable[[str], None] = print) -> dict:
    from bruce_rl.engines import warp_available
    from bruce_rl.training import config as tconfig
    from bruce_rl.training.curves import read_rows
    from bruce_rl.training.run import train

    out = Path(out)
    _refuse_used(out)
    cfg = tconfig.load(None, config.train_settings())    # a bad --set fails here, before anything runs
    gpu = sim.gpu_available()
    if not gpu and max(config.envs, config.train_envs) > CPU_MAX_ENVS:
        raise UserError(f"no GPU here (JAX's backend is {sim.machine().get('jax_backend', 'cpu')}): "
                        f"{config.envs:,} envs on MJX would take hours on a CPU; run it reduced, e.g. {REDUCED}")
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    result = {"gpu": gpu, "config": dataclasses.asdict(config), "machine": sim.machine(), "sim": {}}
    for engine in config.engines:
        if engine == "warp":
            ok, why = warp_available()
            if not ok:
                progress(f"sim on warp: skipped, Warp does not load here ({why}); pip install 'bruce-rl[warp]'")
                result["sim"][engine] = {"skipped": f"Warp does not load here ({why}): pip install 'bruce-rl[warp]'"}
                continue
        progress(f"sim on {engine}: {config.envs:,} envs x {config.steps} steps, {len(config.variants)} variants")
        t0 = time.perf_counter()
        r = sim.run(sim.SimBenchConfig(engine=engine, envs=config.envs, steps=config.steps, variants=config.variants,
                                       repeats=config.repeats), progress=progress)
        r["wall_s"] = time.perf_counter() - t0
        sim.write_outputs(r, out / f"sim_{engine}.json", out / f"sim_{engine}.md")
        result["sim"][engine] = r
    progress(f"training on MJX for {config.train_minutes} min ({config.train_envs:,} envs) in {out / 'train'}")
    t0 = time.perf_counter()
    progress_data = train(cfg, out / "train", minutes=config.train_minutes, say=progress)
    stages = {}
    for stage, rec in progress_data["stages"].items():
        csv_path = out / "train" / stage / "metrics.csv"
        if csv_path.is_file():
            stages[stage] = {"status": rec.get("status"),
                             **training_speed(read_rows(csv_path), cfg.ppo.steps_per_iteration)}
    result["train"] = {"minutes": config.train_minutes, "wall_s": time.perf_counter() - t0,
                       "num_envs": cfg.ppo.num_envs, "steps_per_iteration": cfg.ppo.steps_per_iteration,
                       "stages": stages}
    result["wall_s"] = time.perf_counter() - t_start
    atomic_write(out / "gpu_check.md", markdown(result) + "\n")
    atomic_write(out / "gpu_check.json", json.dumps(result, indent=2))   # last: its presence says the check ended
    return result


def _num(x, fmt: str) -> str:
    return "—" if x is None else fmt.format(x)


def markdown(result: dict) -> str:
    m = result["machine"]
    where = "on a GPU" if result["gpu"] else "WITHOUT a GPU (JAX backend cpu): reduced size, not the GPU numbers"
    lines = [f"GPU check {where}: {', '.join(m.get('jax_devices', []))}; {m.get('cpu', '?')}; "
             f"total {result['wall_s']:.0f} s", ""]
    for engine, r in result["sim"].items():
        lines.append(f"### bench sim, {engine}")
        lines.append("")
        lines.append(f"not run: {r['skipped']}" if "skipped" in r else sim.markdown(r))
        lines.append("")
    t = result["train"]
    lines += [f"### training on MJX, {t['minutes']} min ({t['wall_s']:.0f} s with the run's start and end), "
              f"{t['num_envs']:,} envs, {t['steps_per_iteration']:,} env steps per iteration", "",
              "| stage | status | iterations | env steps | first iteration [s] (with compile) | "
              "steps/s (median after it) | steps/s (overall after it) |", "|---|---|---|---|---|---|---|"]
    for stage, s in t["stages"].items():
        lines.append(f"| {stage} | {s['status']} | {s['iterations']} | {s['env_steps']:,} | "
                     f"{_num(s['first_iteration_s'], '{:.1f}')} | {_num(s['steps_per_s_median'], '{:,.0f}')} | "
                     f"{_num(s['steps_per_s_overall'], '{:,.0f}')} |")
    return "\n".join(lines)
