"""``bruce-rl bench mpc``: the model-based baseline's compute per 2 ms control tick, on one core.

The paper's MPC runs at 500 Hz on BRUCE's onboard computer: one tick (the footstep QP where it
replans, the whole-body QP every tick, the model queries, the torque map, with the estimator its
update) must fit in 2 ms. This runs the controller in closed loop against MuJoCo C (stepping in
place by default), pinned to one CPU core where the OS allows it, and reports the tick's median,
99th percentile and maximum, and each part's median and p99 (``Controller.last_timing``). The
simulator's own step is not counted: on the robot it is the world.

Ticks are wall-clock times (``time.perf_counter``). Beside them, each tick's CPU time
(``time.thread_time``: the time this thread actually ran): on a core shared with another process
the wall time's tail is the scheduler's (a tick preempted for the other process's time slice), the
CPU time is what the tick costs when it has the core to itself.

The objects made before the loop (the CLI's imports, the model, the controller) are frozen out of
Python's garbage collector (``gc.freeze``), as a real-time loop does: a full collection that scans
them pauses one tick by ~14 ms (measured through the CLI), which is Python's, not the controller's.
"""

from __future__ import annotations

import dataclasses
import gc
import os
import time

import numpy as np

PARTS = ("estimator", "model", "planner", "gait_and_tasks", "torque_map", "wbc")


@dataclasses.dataclass(frozen=True)
class MpcBenchConfig:
    seconds: float = 6.0               # simulated; the first second (stand, weight shift) included
    command: tuple[float, float, float] = (0.0, 0.0, 0.0)
    state: str = "true"                # true | estimated
    warmup_ticks: int = 50             # OSQP's set-up and the first solves
    core: int | None = 0               # pin to this core (None: leave the affinity as it is)
    replan_ticks: int | None = None    # the controller's settings to time (None: its defaults)
    wbc_max_iter: int | None = None
    planner_max_iter: int | None = None

    def controller(self):
        from bruce_rl.control.controller import ControllerConfig

        c = ControllerConfig()
        planner = {k: v for k, v in (("replan_ticks", self.replan_ticks), ("max_iter", self.planner_max_iter))
                   if v is not None}
        wbc = {"max_iter": self.wbc_max_iter} if self.wbc_max_iter is not None else {}
        return dataclasses.replace(c, planner=dataclasses.replace(c.planner, **planner),
                                   wbc=dataclasses.replace(c.wbc, **wbc))

    def __post_init__(self) -> None:
        if self.state not in ("true", "estimated"):
            raise ValueError(f"state must be true or estimated, got {self.state!r}")
        if self.seconds <= 0:
            raise ValueError(f"seconds must be > 0, got {self.seconds}")


def _pin(core: int | None) -> tuple[str, set | None]:
    """Pin this process to ``core``; returns what to report and the affinity to restore."""
    if core is None or not hasattr(os, "sched_setaffinity"):
        return "not pinned", None
    allowed = os.sched_getaffinity(0)
    if core not in allowed:
        raise ValueError(f"core {core} is not available to this process (allowed: {sorted(allowed)}): "
                         f"pass --core with one of them")
    os.sched_setaffinity(0, {core})
    return f"core {core}", allowed


def run(cfg: MpcBenchConfig, progress=print) -> dict:
    """The benchmark; the process's CPU affinity is restored afterwards (it may be a test runner)."""
    pinned, restore = _pin(cfg.core)
    try:
        return _run(cfg, pinned, progress)
    finally:
        if restore is not None:
            os.sched_setaffinity(0, restore)


def _run(cfg: MpcBenchConfig, pinned: str, progress) -> dict:
    import mujoco

    from bruce_rl.control.closed_loop import make_sim
    from bruce_rl.control.controller import Controller
    from bruce_rl.control.estimator import SensedState
    from bruce_rl.env import termination

    model, data = make_sim()
    mujoco.mj_forward(model, data)
    sensed = SensedState(model, data) if cfg.state == "estimated" else None
    c = cfg.controller()
    ctl = Controller(c).reset(model, sensed.seen if sensed else data)
    n = int(round(cfg.seconds / model.opt.timestep))
    ticks, cpu, parts, fell = [], [], {p: [] for p in PARTS}, None
    progress(f"bench mpc: {cfg.seconds:g} s of control at 500 Hz, {cfg.state} state, command {list(cfg.command)}, "
             f"{pinned}; footstep QP ({c.planner.solver}, cap {c.planner.max_iter}) every {c.planner.replan_ticks} "
             f"tick(s), whole-body QP ({c.wbc.solver}, cap {c.wbc.max_iter})")
    gc.collect()
    gc.freeze()
    try:
        for k in range(n):
            t0, c0 = time.perf_counter(), time.thread_time()
            if sensed:
                seen = sensed.update(data, ctl.stance_feet)
                t_est = time.perf_counter() - t0
                data.ctrl[:] = ctl.control(model, seen, cfg.command, touch=sensed.touch())
                sensed.applied(ctl)
            else:
                t_est = 0.0
                data.ctrl[:] = ctl.control(model, data, cfg.command)
            tick, tick_cpu = time.perf_counter() - t0, time.thread_time() - c0
            if k >= cfg.warmup_ticks:
                ticks.append(tick)
                cpu.append(tick_cpu)
                parts["estimator"].append(t_est)
                for p, v in ctl.last_timing.items():
                    parts[p].append(v)
            mujoco.mj_step(model, data)
            if termination.sim_fallen(data, termination.DEFAULT):
                fell = float(data.time)
                break
    finally:
        gc.unfreeze()
    if not ticks:
        raise RuntimeError(f"the robot fell at {fell} s, before the {cfg.warmup_ticks} warm-up ticks were over")
    ms = 1e3 * np.asarray(ticks)
    stat = lambda x: {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)),   # noqa: E731
                      "max": float(np.max(x))}
    return {"config": dataclasses.asdict(cfg), "pinned": pinned, "ticks": len(ticks), "fell_at": fell,
            "steps_taken": ctl.steps_taken, "tick_ms": stat(ms), "mean_ms": float(ms.mean()),
            "tick_cpu_ms": stat(1e3 * np.asarray(cpu)),
            "real_time_share": float(np.mean(ms <= 2.0)),
            "parts_ms": {p: stat(1e3 * np.asarray(v)) for p, v in parts.items() if v and np.max(v) > 0},
            "fallbacks": ctl.fallbacks}


def markdown(result: dict) -> str:
    t, c = result["tick_ms"], result["tick_cpu_ms"]
    lines = [f"MPC tick, {result['config']['state']} state, {result['ticks']} ticks ({result['pinned']}): "
             f"median {t['median']:.2f} ms, p99 {t['p99']:.2f} ms, max {t['max']:.2f} ms, mean "
             f"{result['mean_ms']:.2f} ms; {100 * result['real_time_share']:.1f} % of ticks within 2 ms"
             + ("" if result["fell_at"] is None else f"; FELL at {result['fell_at']:.2f} s"),
             f"CPU time of the tick (this thread's, without the time the OS gave the core to others): "
             f"median {c['median']:.2f} ms, p99 {c['p99']:.2f} ms, max {c['max']:.2f} ms", "",
             "| part | median (ms) | p99 (ms) | max (ms) |", "|---|---|---|---|"]
    for p, s in result["parts_ms"].items():
        lines.append(f"| {p} | {s['median']:.3f} | {s['p99']:.3f} | {s['max']:.3f} |")
    fb = result["fallbacks"]
    lines.append("")
    lines.append(f"QP fallbacks: planner {sum(fb['planner'].values())}, wbc {sum(fb['wbc'].values())}")
    return "\n".join(lines)
