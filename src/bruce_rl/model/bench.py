"""Physics throughput of MuJoCo C, many simulations of one model on a thread pool.

``python -m bruce_rl.model.bench [--variants none all] [--nsims 256] [--nthreads 2] [--steps 500]``
prints one line per model variant (a command that reports numbers, not a timed test).

The stepping API is ``mujoco.batch.Batch`` (mujoco >= 4): it keeps every simulation's state in a
row of one array and steps them on its own thread pool inside one call, with no per-step Python
work. Without it (older mujoco) the fallback is ``mujoco.rollout.Rollout``, whose thread pool
persists across calls, rolling open-loop trajectories out from the same initial states.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import mujoco
import numpy as np

try:  # mujoco >= 4
    from mujoco import batch as _batch
except ImportError:  # pragma: no cover - older mujoco
    _batch = None


def _initial_conditions(model: mujoco.MjModel, nsims: int, seed: int, qvel_noise: float,
                        ctrl_noise: float, key: int) -> tuple[np.ndarray, np.ndarray]:
    """(nsims, nv) qvel perturbations and (nsims, nu) held controls around keyframe ``key``."""
    rng = np.random.default_rng(seed)
    qvel = model.key_qvel[key][None, :] + rng.normal(0.0, qvel_noise, size=(nsims, model.nv))
    ctrl = model.key_ctrl[key][None, :] + rng.normal(0.0, ctrl_noise, size=(nsims, model.nu))
    limited = model.actuator_ctrllimited.astype(bool)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    ctrl[:, limited] = np.clip(ctrl[:, limited], lo[limited], hi[limited])
    return qvel, ctrl


def _result(api: str, nsims: int, nthreads: int, steps: int, walls: list[float], qpos: np.ndarray,
            **extra) -> dict:
    total = nsims * steps
    wall = min(walls)
    return {"api": api, "nsims": nsims, "nthreads": nthreads, "steps": steps, "wall_s": wall,
            "steps_per_s": total / wall, "ns_per_step_per_sim": wall * 1e9 / total,
            "repeats": len(walls), "wall_s_all": walls,
            "nonfinite_sims": int(np.sum(~np.all(np.isfinite(qpos), axis=1))), **extra}


def _bench_batch(model, nsims, nthreads, steps, qvel, ctrl, key, loop_steps, repeats) -> dict:
    batch = _batch.Batch(model, nsim=nsims, nthread=nthreads)
    walls = []
    for _ in range(repeats):
        batch.reset(keyframe=key)
        batch.qvel = qvel
        batch.ctrl = ctrl
        batch.step(nstep=5)  # warm-up: thread pool, caches, first contacts (not timed)
        start = time.perf_counter()
        batch.step(nstep=steps)
        walls.append(time.perf_counter() - start)
    qpos = np.array(batch.bind("qpos"))
    extra = {}
    if loop_steps:
        # The RL pattern: one batch.step() per control step, Python in between.
        start = time.perf_counter()
        for _ in range(loop_steps):
            batch.step()
        loop_wall = time.perf_counter() - start
        extra = {"loop_steps": loop_steps, "loop_steps_per_s": nsims * loop_steps / loop_wall,
                 "loop_ns_per_step_per_sim": loop_wall * 1e9 / (nsims * loop_steps)}
    return _result("mujoco.batch.Batch", nsims, nthreads, steps, walls, qpos, **extra)


def _bench_rollout(model, nsims, nthreads, steps, qvel, ctrl, key, repeats) -> dict:
    from mujoco import rollout

    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, key)
    mujoco.mj_forward(model, data)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state0, spec)
    initial = np.tile(state0, (nsims, 1))
    # FULLPHYSICS = time, qpos, qvel, act, ...: qvel follows time (1) and qpos (nq).
    initial[:, 1 + model.nq:1 + model.nq + model.nv] = qvel
    control = np.repeat(ctrl[:, None, :], steps, axis=1)
    datas = [mujoco.MjData(model) for _ in range(max(1, nthreads))]
    with rollout.Rollout(nthread=nthreads) as pool:
        pool.rollout(model, datas, initial, control[:, :5])  # warm-up
        walls = []
        for _ in range(repeats):
            start = time.perf_counter()
            state, _ = pool.rollout(model, datas, initial, control)
            walls.append(time.perf_counter() - start)
    qpos = state[:, -1, 1:1 + model.nq]
    return _result("mujoco.rollout.Rollout", nsims, nthreads, steps, walls, qpos)


def physics_steps_per_second(model: mujoco.MjModel, nsims: int = 256, nthreads: int = 2, steps: int = 500,
                             seed: int = 0, *, key: int = 0, qvel_noise: float = 0.05, ctrl_noise: float = 0.02,
                             loop_steps: int = 0, repeats: int = 1, api: str = "auto") -> dict:
    """Physics steps per wall second of ``nsims`` simulations of ``model`` on ``nthreads`` threads.

    Every simulation starts from keyframe ``key`` with its qvel perturbed by N(0, qvel_noise)
    (rad/s, m/s) and holds the keyframe's ctrl plus N(0, ctrl_noise) rad for ``steps`` steps,
    all in one call (after a 5-step untimed warm-up). ``steps_per_s`` counts the steps of all
    simulations; ``ns_per_step_per_sim`` is its inverse in ns; ``nonfinite_sims`` counts the
    simulations whose qpos ended non-finite. ``loop_steps > 0`` also times that many single-step
    calls (``loop_*`` fields), the per-control-step pattern of an RL loop. ``repeats > 1`` times
    the rollout that many times from the same start and reports the fastest (``wall_s_all`` has
    every time): on a shared machine the minimum is the least disturbed. ``api``: ``"auto"``
    (Batch if available), ``"batch"`` or ``"rollout"``.
    """
    if nsims < 1 or steps < 1 or nthreads < 0 or repeats < 1:
        raise ValueError(f"need nsims >= 1, steps >= 1, nthreads >= 0, repeats >= 1; "
                         f"got {nsims}, {steps}, {nthreads}, {repeats}")
    qvel, ctrl = _initial_conditions(model, nsims, seed, qvel_noise, ctrl_noise, key)
    if api == "auto":
        api = "batch" if _batch is not None else "rollout"
    if api == "batch":
        if _batch is None:
            raise RuntimeError("mujoco.batch is not available in this mujoco (needs mujoco >= 4)")
        return _bench_batch(model, nsims, nthreads, steps, qvel, ctrl, key, loop_steps, repeats)
    if api == "rollout":
        return _bench_rollout(model, nsims, nthreads, steps, qvel, ctrl, key, repeats)
    raise ValueError(f"api must be 'auto', 'batch' or 'rollout', got {api!r}")


_HEADER = (f"{'variant':<10} {'nq':>3} {'nv':>3} {'neq':>3} {'nsims':>5} {'thr':>3} {'steps':>5} "
           f"{'wall s':>7} {'steps/s':>10} {'ns/step/sim':>12} {'bad':>3}  api")


def _line(r: dict) -> str:
    return (f"{r['variant']:<10} {r['nq']:>3} {r['nv']:>3} {r['neq']:>3} {r['nsims']:>5} {r['nthreads']:>3} "
            f"{r['steps']:>5} {r['wall_s']:>7.3f} {r['steps_per_s']:>10.0f} {r['ns_per_step_per_sim']:>12.0f} "
            f"{r['nonfinite_sims']:>3}  {r['api']}")


def run_benchmark(variants: Sequence[str] = ("none", "all"), nsims: int = 256, nthreads: int = 2,
                  steps: int = 500, **kwargs) -> list[dict]:
    """Build each variant (``BuildOptions(mechanisms=variant)``), benchmark it, print a table line each."""
    from bruce_rl.model.builder import BuildOptions, build

    print(_HEADER, flush=True)
    results = []
    for variant in variants:
        model = build(BuildOptions(mechanisms=variant)).model
        r = physics_steps_per_second(model, nsims=nsims, nthreads=nthreads, steps=steps, **kwargs)
        r = {"variant": variant, "nq": model.nq, "nv": model.nv, "neq": model.neq, **r}
        print(_line(r), flush=True)
        results.append(r)
    return results
