"""Engines: MuJoCo C under jit/vmap (pure, deterministic), divergence per env (MJX parity through the
whole environment: tests/test_env_parity.py)."""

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


def test_first_call_of_a_new_batch_size_returns_real_sensors(setup):
    """Regression: a fresh mujoco.batch returned zero sensordata on its first step."""
    import mujoco

    m = setup[0]
    engine = make_engine("mujoco", m, 1)
    q = np.array(m.key_qpos[m.key("home").id])
    q[2] += 0.1
    out = engine._run(q[None], np.zeros((1, m.nv)), np.zeros((1, m.na)), np.zeros((1, m.nv)), np.zeros(1),
                      m.key_ctrl[:1], nstep=1)
    d = mujoco.MjData(m)
    d.qpos[:], d.ctrl[:] = q, m.key_ctrl[0]
    mujoco.mj_step(m, d)
    np.testing.assert_allclose(out[5][0], d.sensordata, atol=1e-4 * (1 + np.abs(d.sensordata).max()))


def test_a_control_step_is_plain_mj_step_substeps(setup):
    """The engine computes the sensors in the last substep only: state and sensors must be those of
    ``substeps`` plain ``mj_step`` calls on one MjData (sensors of the state before the last one)."""
    import mujoco

    m, q0, v0, c0, acts = setup
    engine = make_engine("mujoco", m, substeps=10)
    q = np.asarray(q0, np.float64)
    out = engine._run(q, np.zeros((B, m.nv)), np.zeros((B, m.na)), np.zeros((B, m.nv)), np.zeros(B),
                      np.asarray(acts[0], np.float64), nstep=10)
    for i in range(B):
        d = mujoco.MjData(m)
        d.qpos[:], d.ctrl[:] = q[i], np.asarray(acts[0][i], np.float64)
        for _ in range(10):
            mujoco.mj_step(m, d)
        np.testing.assert_allclose(out[0][i], d.qpos, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(out[5][i], d.sensordata, rtol=1e-5, atol=1e-5 * (1 + np.abs(d.sensordata).max()))
        assert np.abs(d.sensordata).max() > 0  # a real reading, not the zeros of disabled sensors
