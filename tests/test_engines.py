"""Engines: MuJoCo C under jit/vmap (pure, deterministic), divergence per env, parity with MJX."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bruce_rl.engines import make_engine
from bruce_rl.model import build

B = 4
STEPS = 50  # control steps of 20 ms: 1 s


@pytest.fixture(scope="module")
def setup():
    m = build().model
    key = m.key("home").id
    q0 = jnp.broadcast_to(jnp.asarray(m.key_qpos[key], jnp.float32), (B, m.nq))
    v0 = jnp.zeros((B, m.nv))
    c0 = jnp.broadcast_to(jnp.asarray(m.key_ctrl[key], jnp.float32), (B, m.nu))
    rng = np.random.default_rng(0)
    acts = jnp.asarray(m.key_ctrl[key] + rng.normal(0, 0.05, (STEPS, B, m.nu)), jnp.float32)
    return m, q0, v0, c0, acts


def _rollout(engine, q0, v0, c0, acts):
    s = jax.vmap(engine.init)(q0, v0, c0)

    def body(s, a):
        s = jax.vmap(engine.step)(s, a)
        return s, (s.qpos, s.diverged, s.time)

    return jax.jit(lambda: jax.lax.scan(body, s, acts))()


def test_mujoco_engine_is_pure_and_deterministic(setup):
    m, q0, v0, c0, acts = setup
    engine = make_engine("mujoco", m, substeps=10)
    _, (q1, div1, t1) = _rollout(engine, q0, v0, c0, acts)
    _, (q2, _, _) = _rollout(engine, q0, v0, c0, acts)
    np.testing.assert_array_equal(np.asarray(q1), np.asarray(q2))
    assert not bool(div1.any())
    np.testing.assert_allclose(np.asarray(t1[:, 0]), 0.02 * np.arange(1, STEPS + 1), atol=1e-5)
    # the robot is driven, not lying still, and stays up
    assert float(jnp.abs(q1[-1] - q0).max()) > 1e-3
    assert float(q1[-1, :, 2].min()) > 0.3


def test_a_diverging_env_is_flagged_alone(setup):
    m, q0, v0, c0, _ = setup
    engine = make_engine("mujoco", m, substeps=10)
    s = jax.jit(jax.vmap(engine.init))(q0, v0, c0)
    bad = s.qvel.at[2].set(jnp.nan)
    s = jax.vmap(engine.step)(type(s)(s.qpos, bad, s.act, s.qacc_warmstart, s.time, s.sensordata, s.diverged), c0)
    assert np.asarray(s.diverged).tolist() == [False, False, True, False]
    assert bool(jnp.all(jnp.isfinite(s.qpos)))


def test_mjx_engine_agrees_with_mujoco_over_a_control_step(setup):
    """One 20 ms control step (10 substeps) from the same state: the engines agree closely.

    The 1 s rollout comparison of the same model is tests/test_mjx_parity.py (a scan here would
    compile for minutes on this CPU).
    """
    m, q0, v0, c0, acts = setup
    out = {}
    for name in ("mujoco", "mjx"):
        engine = make_engine(name, m, 10)
        s = jax.jit(jax.vmap(engine.init))(q0[:2], v0[:2], c0[:2])  # eager MJX would dispatch op by op
        out[name] = jax.jit(jax.vmap(engine.step))(s, acts[0, :2])
    assert not bool(out["mjx"].diverged.any())
    np.testing.assert_allclose(np.asarray(out["mjx"].time), np.asarray(out["mujoco"].time), atol=1e-6)
    assert float(jnp.abs(out["mjx"].qpos - out["mujoco"].qpos)[:, :3].max()) < 1e-3  # base position, m (2e-4 seen)
    assert float(jnp.abs(out["mjx"].qpos - out["mujoco"].qpos).max()) < 5e-3       # any joint, rad
    assert float(jnp.abs(out["mjx"].sensordata - out["mujoco"].sensordata)[:, :3].max()) < 0.05  # gyro, rad/s
