"""MuJoCo Warp (``--engine warp``: MJX with ``impl="warp"``) against MuJoCo C on a tiny batch.

Skipped where Warp does not load (``pip install 'bruce-rl[warp]'``). Out of the default suite
(``BRUCE_RL_WARP_TESTS=1`` runs it) because on a CPU Warp compiles its kernels for the first call:
see docs/benchmarks.md, "MuJoCo Warp on this CPU", for what it took here.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bruce_rl.engines import make_engine, warp_available

_OK, _WHY = warp_available()
pytestmark = [
    pytest.mark.skipif(not _OK, reason=f"MuJoCo Warp does not load here ({_WHY}): pip install 'bruce-rl[warp]'"),
    pytest.mark.skipif(os.environ.get("BRUCE_RL_WARP_TESTS", "") in ("", "0"),
                       reason="Warp's kernel compilation on a CPU is slow: set BRUCE_RL_WARP_TESTS=1 to run it"),
]

B, STEPS, SUBSTEPS = 2, 5, 10   # 5 control steps of 10 x 2 ms: 0.1 s


def test_warp_steps_like_mujoco_c():
    from bruce_rl.benchmarks.sim import variant_model

    m = variant_model("serial")
    key = m.key("home").id
    q0 = jnp.broadcast_to(jnp.asarray(m.key_qpos[key], jnp.float32), (B, m.nq))
    v0 = jnp.zeros((B, m.nv))
    rng = np.random.default_rng(0)
    acts = jnp.asarray(m.key_ctrl[key] + rng.normal(0, 0.05, (STEPS, B, m.nu)), jnp.float32)

    def rollout(engine):
        s = jax.vmap(engine.init)(q0, v0, acts[0])
        body = jax.vmap(engine.step)
        return jax.jit(lambda s: jax.lax.scan(lambda s, a: (body(s, a),) * 2, s, acts)[1])(s)

    ref = rollout(make_engine("mujoco", m, SUBSTEPS))
    warp = rollout(make_engine("warp", m, SUBSTEPS))
    assert not bool(np.asarray(warp.diverged).any())
    np.testing.assert_allclose(np.asarray(warp.time), np.asarray(ref.time), atol=1e-5)
    # float32 against MuJoCo C's float64 with contacts: the trajectories agree to a fraction of
    # the servo perturbation (0.05 rad) over 0.1 s
    np.testing.assert_allclose(np.asarray(warp.qpos), np.asarray(ref.qpos), atol=5e-3)
    moved = float(np.abs(np.asarray(ref.qpos[-1]) - np.asarray(q0)).max())
    assert moved > 1e-3       # the robot was driven: the comparison is not of two robots lying still


def test_bench_sim_runs_on_warp():
    from bruce_rl.benchmarks import sim

    cfg = sim.SimBenchConfig(engine="warp", envs=2, steps=10, hold=5, variants=("serial",), repeats=1)
    (row,) = sim.run(cfg, progress=lambda _: None)["rows"]
    assert row["unstable"] == 0 and row["compile_s"] > 0 and row["us_per_step"]["median"] > 0
