"""The walk stage's gait reference (env/gait_reference.py): the Fourier fit against a known series,
the shipped reference stepping the closed-chain robot open loop in MuJoCo C with the feet-phase
reward's convention (right foot up for φ in (0, π)), the environment adding it, ramped, to the
targets, and the deploy runtime adding the same."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from bruce_rl.env import gait_reference
from bruce_rl.env.config import EnvConfig, Filters, Latency
from bruce_rl.env.locomotion import LocomotionEnv
from bruce_rl.model import ACTUATORS, build


def series(coefficients, phase):
    """Σ_k A_k cos kφ + B_k sin kφ, term by term (independent of ``gait_reference.basis``)."""
    c = np.asarray(coefficients)
    return sum(c[2 * (k - 1)] * np.cos(k * phase) + c[2 * (k - 1) + 1] * np.sin(k * phase)
               for k in range(1, c.shape[0] // 2 + 1))


def test_fit_recovers_a_known_fourier_series_and_its_mean():
    rng = np.random.default_rng(0)
    phase = rng.uniform(0, 2 * np.pi, 300)
    q = np.stack([0.3 + 0.2 * np.cos(phase) - 0.1 * np.sin(2 * phase),
                  -0.5 + 0.05 * np.sin(phase) + 0.02 * np.cos(3 * phase)], axis=1)
    coefficients, mean = gait_reference.fit(phase, q, harmonics=3)
    np.testing.assert_allclose(mean, [0.3, -0.5], atol=1e-12)
    expected = np.zeros((6, 2))
    expected[0, 0], expected[3, 0], expected[1, 1], expected[4, 1] = 0.2, -0.1, 0.05, 0.02
    np.testing.assert_allclose(coefficients, expected, atol=1e-12)
    with pytest.raises(ValueError, match="longer run"):
        gait_reference.fit(phase[:5], q[:5], harmonics=3)


def test_shipped_reference_steps_the_closed_chain_robot_open_loop():
    """Replayed without a policy at its 1.9 Hz, ramped in over 0.5 s, on the nominal robot (all
    mechanisms closed): no fall in 6 s, and each foot is higher in its swing half of the cycle
    than in its stance half, as ``rewards.phase_swing_height`` expects."""
    ref = gait_reference.load()
    assert ref.actuators == tuple(ACTUATORS) and ref.frequency_hz == pytest.approx(1.9)
    bm = build()
    m, d = bm.model, mujoco.MjData(bm.model)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    feet = [m.geom(f"foot_{s}").id for s in "rl"]
    phases, heights = [], []
    for k in range(300):
        phase = (2 * np.pi * 1.9 * 0.02 * k) % (2 * np.pi)
        d.ctrl[:] = bm.q_nom + min(1.0, k * 0.02 / 0.5) * series(ref.coefficients, phase)
        for _ in range(10):
            mujoco.mj_step(m, d)
        assert d.qpos[2] > 0.3, f"fell at t = {d.time:.2f} s"
        if k >= 100:
            phases.append(phase)
            heights.append(d.geom_xpos[feet, 2].copy())
    phases, heights = np.array(phases), np.array(heights)
    right_swing = np.sin(phases) > 0.5
    right_stance = np.sin(phases) < -0.5
    assert heights[right_swing, 0].mean() - heights[right_stance, 0].mean() > 0.01
    assert heights[right_stance, 1].mean() - heights[right_swing, 1].mean() > 0.01


def test_env_adds_the_ramped_reference_while_the_command_moves():
    """Filters and delays off, zero action: the targets are q_nom + s_k Δq(φ_{k-1}) with s_k
    rising by dt / ramp per step while moving and falling back when the command is idle."""
    cfg = dataclasses.replace(EnvConfig(), gait_clock=True, gait_reference=True, gait_reference_ramp_s=0.1,
                              filters=Filters(action_cutoff_hz=None), latency=Latency(0.0, 0))
    env = LocomotionEnv(build(), cfg)
    ref = json.loads(gait_reference.DEFAULT_PATH.read_text())
    step = jax.jit(env.step)
    state = dataclasses.replace(env.reset(jax.random.PRNGKey(0)), command=jnp.array([0.15, 0.0, 0.0]))
    w = 2 * np.pi * 1.9 * 0.02
    for k in range(1, 9):
        state = step(state, jnp.zeros(16))
        stride = min(1.0, 0.2 * k)
        expected = np.clip(np.asarray(env.q_nom) + stride * series(ref["coefficients"], w * (k - 1)),
                           np.asarray(env.ctrl_lo), np.asarray(env.ctrl_hi))
        np.testing.assert_allclose(np.asarray(state.last_target), expected, atol=1e-5)
    idle = dataclasses.replace(state, command=jnp.zeros(3))
    state = step(idle, jnp.zeros(16))
    assert float(state.stride) == pytest.approx(0.8)
    for _ in range(4):
        state = step(dataclasses.replace(state, command=jnp.zeros(3)), jnp.zeros(16))
    np.testing.assert_allclose(np.asarray(state.last_target), np.asarray(env.q_nom), atol=1e-6)


def test_reference_needs_the_clock_and_position_actions():
    with pytest.raises(ValueError, match="gait_clock=true"):
        EnvConfig(gait_reference=True)
    with pytest.raises(ValueError, match="position"):
        EnvConfig(gait_reference=True, gait_clock=True, action_space="residual")
    cfg = dataclasses.replace(EnvConfig(), gait_clock=True, gait_reference=True,
                              reward_shape=dataclasses.replace(EnvConfig().reward_shape, gait_frequency_hz=2.2))
    with pytest.raises(ValueError, match="recorded at 1.9 Hz"):
        LocomotionEnv(build(), cfg)


def test_damaged_reference_file_is_refused(tmp_path):
    bad = tmp_path / "ref.json"
    bad.write_text(json.dumps({"format": gait_reference.FORMAT, "frequency_hz": 1.9, "harmonics": 2,
                               "actuators": ["a", "b"], "coefficients": [[0.0, 0.0]]}))
    with pytest.raises(ValueError, match="do not match"):
        gait_reference.load(bad)
    with pytest.raises(FileNotFoundError, match="record-reference"):
        gait_reference.load(tmp_path / "missing.json")


def test_record_reference_command_writes_a_loadable_fit_and_refuses_a_frequency_the_planner_cannot_step(tmp_path,
                                                                                                       capsys):
    from bruce_rl.cli.main import main

    out = tmp_path / "ref.json"
    assert main(["mpc", "--record-reference", str(out), "--seconds", "3", "--hz", "2.0"]) == 0
    ref = gait_reference.load(out)
    assert ref.frequency_hz == 2.0 and ref.source["step_time_s"] == pytest.approx(0.25)
    assert ref.source["samples"] >= 40 and ref.coefficients.shape == (8, 16)
    # the knee motors swing (tens of mrad or more), the arms' roll hardly moves
    amplitude = np.abs(ref.coefficients).max(axis=0)
    assert amplitude[ACTUATORS.index("knee_motor_r")] > 0.05 > amplitude[ACTUATORS.index("shoulder_roll_r")]
    bad = tmp_path / "bad.json"
    assert main(["mpc", "--record-reference", str(bad), "--hz", "5.0"]) == 2
    err = capsys.readouterr().err
    assert "5.0 Hz" in err and "planner" in err and not bad.exists()   # names the value and the limit
