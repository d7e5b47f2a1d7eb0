"""`bruce-rl bench inference`: latency of one policy inference (batch of one), paper §V-B.

The paper runs its policy at 50 Hz on the robot's ARM computer at 3.2 ms per inference (Cortex-A76);
the goal here is <= 0.05 ms on one core of a desktop CPU. Both forward passes of ``policy.py`` are
timed call by call (``time.perf_counter_ns``) after a warm-up: onnxruntime with one intra-op
thread, and the pure-numpy pass. ``core`` pins the process to one CPU (Linux) so the figures are
one core's, whatever else runs on the machine.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from bruce_rl.deploy.policy import NumpyPolicy, OnnxPolicy
from bruce_rl.files import UserError

GOAL_MS, PAPER_MS = 0.05, 3.2


def _time(fn, obs, n: int, warmup: int) -> dict:
    for _ in range(warmup):
        fn(obs)
    t = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn(obs)
        t[i] = time.perf_counter_ns() - t0
    ms = t * 1e-6
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)), "mean_ms": float(ms.mean()),
            "min_ms": float(ms.min()), "calls": n}


def bench_inference(onnx_path: str | Path, n: int = 5000, warmup: int = 500, core: int | None = None,
                    seed: int = 0) -> dict:
    """The timings, pinned to ``core`` if given; the process's CPU affinity is restored afterwards
    (it may be a test runner, whose later work would otherwise keep to that one core)."""
    if n < 1 or warmup < 0:
        raise UserError(f"--calls must be >= 1 and --warmup >= 0, got {n} and {warmup}")
    if core is None:
        return _bench(onnx_path, n, warmup, core, seed)
    if not hasattr(os, "sched_setaffinity"):
        raise UserError("--core needs Linux (os.sched_setaffinity)")
    allowed = os.sched_getaffinity(0)
    try:
        os.sched_setaffinity(0, {core})
    except OSError as e:
        raise UserError(f"cannot pin to core {core} ({e}): choose one of {sorted(allowed)}")
    try:
        return _bench(onnx_path, n, warmup, core, seed)
    finally:
        os.sched_setaffinity(0, allowed)


def _bench(onnx_path, n: int, warmup: int, core: int | None, seed: int) -> dict:
    ort_pol, np_pol = OnnxPolicy(onnx_path, threads=1), NumpyPolicy(onnx_path)
    # an observation like the training data: the normaliser's mean +- one std
    rng = np.random.default_rng(seed)
    obs = (np_pol.mean + np_pol.std * rng.normal(0, 1, ort_pol.config.observation_size)).astype(np.float32)
    gap = float(np.max(np.abs(ort_pol(obs) - np_pol(obs))))
    return {"policy": str(onnx_path), "observation_size": ort_pol.config.observation_size,
            "action_size": ort_pol.config.action_size, "core": core,
            "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "onnxruntime": {**_time(ort_pol, obs, n, warmup), "intra_op_num_threads": 1},
            "numpy": _time(np_pol, obs, n, warmup), "max_abs_difference_onnx_numpy": gap,
            "goal_ms": GOAL_MS, "paper_ms": PAPER_MS}


def report(r: dict) -> str:
    lines = [f"policy {r['policy']}: {r['observation_size']} -> {r['action_size']}, batch 1, "
             f"cores {r['affinity']}"]
    for k in ("onnxruntime", "numpy"):
        x = r[k]
        ok = "meets" if x["median_ms"] <= GOAL_MS else "misses"
        lines.append(f"  {k:12s} median {x['median_ms'] * 1e3:7.1f} us   p99 {x['p99_ms'] * 1e3:7.1f} us   "
                     f"({x['calls']} calls; {ok} the {GOAL_MS * 1e3:.0f} us goal; paper {PAPER_MS} ms on a Cortex-A76)")
    lines.append(f"  onnx vs numpy max |difference| {r['max_abs_difference_onnx_numpy']:.2e}")
    return "\n".join(lines)
