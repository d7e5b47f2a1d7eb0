"""Engines: MuJoCo C under jit/vmap (pure, deterministic), divergence per env (MJX parity through the
whole environment: tests/test_env_parity.py)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bruce_rl.engines import make_engine
from bruce_rl.model import build
from bruce_rl.model.builder import BuildOptions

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


def test_the_ffi_step_is_the_host_step_and_its_program_is_cacheable(setup):
    """Through XLA FFI (``engines/ffi.py``), jitted and vmapped: exactly what the host function
    gives for the same inputs, and a program with no host callback (which JAX would not cache)
    but the engine's named custom call."""
    m, q0, v0, c0, acts = setup
    engine = make_engine("mujoco", m, substeps=10)
    s = jax.vmap(engine.init)(q0, v0, c0)
    step = jax.jit(jax.vmap(engine.step))
    got = step(s, acts[0])
    want = engine._run(s.qpos, s.qvel, s.act, s.qacc_warmstart, s.time, acts[0], nstep=10)
    for a, b in zip(dataclasses.astuple(got), want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    text = step.lower(s, acts[0]).as_text()
    assert "callback" not in text and f"{engine._target}_10" in text
    # a second engine of the same model names the same target; another model, another
    other = build(BuildOptions(mechanisms=frozenset())).model   # the serial robot
    assert make_engine("mujoco", m, 10)._target == engine._target != make_engine("mujoco", other, 10)._target


def test_an_ffi_target_computes_in_place_and_raises_its_functions_error():
    from bruce_rl.engines import ffi

    def double(args, rets):
        rets[0][...] = 2.0 * args[0]
        rets[1][...] = args[0] > 1.0

    ffi.register("bruce_rl_test_double", double)
    shapes = lambda x: (jax.ShapeDtypeStruct(x.shape, jnp.float32), jax.ShapeDtypeStruct(x.shape, jnp.bool_))
    x = jnp.arange(6, dtype=jnp.float32).reshape(2, 3)
    y, big = jax.jit(jax.vmap(lambda r: ffi.call("bruce_rl_test_double", shapes(r), r)))(x)
    np.testing.assert_array_equal(np.asarray(y), 2.0 * np.asarray(x))
    np.testing.assert_array_equal(np.asarray(big), np.asarray(x) > 1.0)

    def broken(args, rets):
        raise ValueError("the host side failed")

    ffi.register("bruce_rl_test_broken", broken)
    with pytest.raises(Exception, match="the host side failed"):
        jax.block_until_ready(jax.jit(lambda r: ffi.call("bruce_rl_test_broken", shapes(r), r))(x))


def test_a_call_without_fields_runs_the_nominal_model_after_randomised_ones(setup):
    """Regression: the batch kept the per-simulation fields of the last call with fields, so a later
    ``init`` or ``step(..., fields=None)`` ran that randomised robot instead of the nominal one."""
    import dataclasses

    from bruce_rl.engines import ModelFields

    m, q0, v0, c0, acts = setup
    nominal = ModelFields.nominal(m)
    odd = dataclasses.replace(nominal, body_mass=nominal.body_mass * 1.5, kp=nominal.kp * 0.5,
                              body_ipos=nominal.body_ipos + 0.01, eq_solref=nominal.eq_solref.at[:, 0].multiply(1.5))
    batched = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (B, *x.shape)), odd)
    engine = make_engine("mujoco", m, substeps=10)
    s = jax.vmap(engine.init)(q0, v0, c0)
    randomised = jax.vmap(engine.step)(s, acts[0], batched)
    after_init = jax.vmap(engine.init)(q0, v0, c0)
    after_step = jax.vmap(engine.step)(after_init, acts[0])
    fresh = make_engine("mujoco", m, substeps=10)
    want_init = jax.vmap(fresh.init)(q0, v0, c0)
    want_step = jax.vmap(fresh.step)(want_init, acts[0])
    for got, want in ((after_init, want_init), (after_step, want_step)):
        np.testing.assert_array_equal(np.asarray(got.qpos), np.asarray(want.qpos))
        np.testing.assert_array_equal(np.asarray(got.sensordata), np.asarray(want.sensordata))
    # the randomised step did run another robot (so the comparison above can fail)
    assert np.abs(np.asarray(randomised.qpos) - np.asarray(want_step.qpos)).max() > 1e-4


def test_warp_sizes_hold_what_mujoco_builds():
    """``warp_sizes``: contacts for all worlds, constraint rows of one world. The expectation is MuJoCo
    C's constraint builder over a fall: the rows of everything but contacts it made, plus the
    world's contacts at its rows per contact, fit in ``njmax``; the contacts it made, in a world's share."""
    import mujoco

    from bruce_rl.engines.base import WARP_CONTACTS_PER_WORLD, WARP_CONTACTS_PER_WORLD_HFIELD, warp_sizes
    from bruce_rl.model import BuildOptions

    contact = (mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL, mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC,
               mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS)
    for terrain, per_world in (("flat", WARP_CONTACTS_PER_WORLD), ("rough", WARP_CONTACTS_PER_WORLD_HFIELD)):
        m = build(BuildOptions(terrain=terrain)).model
        sizes = warp_sizes(m, 256)
        assert sizes["naconmax"] == 256 * per_world and warp_sizes(m, 1)["naconmax"] == per_world
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
        rng = np.random.default_rng(0)
        d.qvel[0] = 1.5                                        # a fall: the body's geoms touch the ground too
        most, need = 0, 0
        for t in range(600):
            if t % 10 == 0:
                d.ctrl[:] = m.key_ctrl[0] + rng.normal(0, 0.3, m.nu)
            mujoco.mj_step(m, d)
            rows = np.isin(d.efc_type[:d.nefc], contact)
            if d.ncon:
                need = max(need, int((~rows).sum()) + rows.sum() // d.ncon * per_world)
            most = max(most, d.ncon)
        assert 0 < most <= per_world and 0 < need <= sizes["njmax"], (terrain, most, need, sizes)


def test_per_batch_hands_the_batch_size_to_the_function():
    """MuJoCo Warp's data is made inside the vmapped step: ``_per_batch`` gives it the batch size
    (alone, under vmap with unbatched arguments, and inside jit + scan)."""
    from bruce_rl.engines.base import _per_batch

    f = _per_batch(lambda nworld, x, y: x + y + 1000.0 * nworld)
    assert float(f(jnp.ones(()), jnp.ones(()))) == 1002.0
    np.testing.assert_array_equal(np.asarray(jax.vmap(f, in_axes=(0, None))(jnp.zeros(5), jnp.ones(()))), 5001.0)

    def scanned(xs):
        return jax.lax.scan(lambda c, x: (c, jax.vmap(f)(x, x)), 0.0, xs)[1]

    np.testing.assert_array_equal(np.asarray(jax.jit(scanned)(jnp.zeros((2, 7)))), 7000.0)


def test_importing_the_engines_prints_no_warp_noise_and_warp_fails_cleanly():
    """mujoco-mjx prints "Failed to import warp" when warp-lang is missing (the normal case): none of
    it reaches the screen, through the engines or Brax (which imports mjx); ``--engine warp`` gets one
    clear ``UserError``."""
    import importlib.util
    import subprocess
    import sys

    code = """
import logging
logging.basicConfig(level=logging.DEBUG)
import bruce_rl.engines.base  # the import that silences mjx (before Brax)
import bruce_rl.engines as engines
import brax.training.acting
from bruce_rl.files import UserError
from bruce_rl.model import build
from bruce_rl.model.builder import BuildOptions
m = build().model
engines.make_engine("mjx", m, 1)
try:
    engines.make_engine("warp", m, 1)
except UserError as e:
    print("USERERROR", e)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    text = out.stdout + out.stderr
    assert "Failed to import" not in text, text
    if importlib.util.find_spec("warp") is None:
        lines = [line for line in out.stdout.splitlines() if line.startswith("USERERROR")]
        assert len(lines) == 1 and "warp-lang" in lines[0] and "No module named 'warp'" in lines[0], out.stdout
