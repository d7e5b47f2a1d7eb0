"""Reward terms, filters and latency buffers against hand-computed values and scipy."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal

from bruce_rl.env import filters, gait, latency, rewards


# ---------------------------------------------------------------------- rewards, by hand
def test_tracking_terms():
    # |(0.3, 0) - (0.1, 0.1)|^2 = 0.04 + 0.01 = 0.05; sigma 0.25 -> exp(-0.05 / 0.125) = exp(-0.4)
    assert float(rewards.tracking_lin_vel(jnp.array([0.3, 0.0]), jnp.array([0.1, 0.1]), 0.25)) == pytest.approx(
        math.exp(-0.4))
    assert float(rewards.tracking_ang_vel(jnp.array(0.5), jnp.array(0.2), 0.3)) == pytest.approx(
        math.exp(-0.09 / 0.18))
    assert float(rewards.tracking_lin_vel(jnp.array([0.2, -0.1]), jnp.array([0.2, -0.1]), 0.1)) == 1.0


@pytest.mark.parametrize("tau", [0.0, 0.25, 0.5])
def test_tracked_velocity_low_pass_matches_scipy_lfilter(tau):
    # the sway of a stepping gait: 0.15 m/s sideways at 0.95 Hz (half the 1.9 Hz step rate) on 0.1 m/s
    dt, t = 0.02, np.arange(300) * 0.02
    v = np.stack([0.1 + 0 * t, 0.15 * np.sin(2 * np.pi * 0.95 * t)], axis=1)
    y, out = jnp.zeros(2), []
    for x in v:
        y = rewards.low_pass(y, jnp.asarray(x), dt, tau)
        out.append(np.asarray(y))
    a = dt / (tau + dt)
    np.testing.assert_allclose(np.array(out), signal.lfilter([a], [1.0, -(1.0 - a)], v, axis=0), atol=1e-6)
    if tau == 0.5:   # the sway's amplitude falls to 1 / |1 + i w tau| of itself (about a third)
        amp = np.abs(np.array(out)[150:, 1]).max()
        assert amp == pytest.approx(0.15 / abs(1 + 1j * 2 * np.pi * 0.95 * tau), rel=0.1)


def test_motion_and_posture_penalties():
    assert float(rewards.lin_vel_z(jnp.array(0.3))) == pytest.approx(-0.09)
    assert float(rewards.ang_vel_xy(jnp.array([0.1, -0.2]))) == pytest.approx(-0.05)
    # upright: projected gravity (0, 0, -1) -> 0; tilted 30 deg about x: (0, sin 30, -cos 30)
    assert float(rewards.orientation(jnp.array([0.0, 0.0, -1.0]))) == 0.0
    assert float(rewards.orientation(jnp.array([0.0, 0.5, -math.sqrt(3) / 2]))) == pytest.approx(-0.25)


def test_control_penalties():
    tau = jnp.array([3.0, -4.0])
    assert float(rewards.torques(tau)) == pytest.approx(-(5.0 + 7.0))
    assert float(rewards.action_rate(jnp.array([0.1, 0.2]), jnp.array([0.0, 0.4]))) == pytest.approx(-0.05)
    assert float(rewards.action_magnitude(jnp.array([0.1, -0.3]))) == pytest.approx(-0.1)


def test_feet_air_time_rewards_touchdown_only_when_gated():
    air = jnp.array([0.35, 0.1])
    first = jnp.array([1.0, 0.0])
    assert float(rewards.feet_air_time(air, first, jnp.array(True), 0.2)) == pytest.approx(0.15)
    assert float(rewards.feet_air_time(air, first, jnp.array(False), 0.2)) == 0.0


def test_the_gait_gates_are_the_papers_without_orders_or_pushes():
    """[R]'s gate ``|c| > eps``: gait.ordered is exactly it when no stepping in place is ordered."""
    eps = 0.05
    for c, moving in (((0.2, 0.0, 0.0), True), ((0.04, 0.04, 0.0), True), ((0.03, 0.03, 0.0), False), ((0.0, 0.0, 0.04), False), ((0, 0, 0), False)):
        assert bool(gait.ordered(jnp.array(c), jnp.array(False), eps, jnp)) == moving
        assert bool(gait.ordered(jnp.array(c), jnp.array(True), eps, jnp))      # ordered to step in place
    # the push allowance: hold after a large kick, then count down one control step at a time
    g = gait.Gait(push_hold_s=0.6)
    t = gait.push_timer(jnp.array(0.0), jnp.array(True), g, 0.02, jnp)
    assert float(t) == pytest.approx(0.6)
    assert float(gait.push_timer(t, jnp.array(False), g, 0.02, jnp)) == pytest.approx(0.58)
    assert float(gait.push_timer(jnp.array(0.01), jnp.array(False), g, 0.02, jnp)) == 0.0
    # the clock shows pi (both feet in stance) unless the gait is ordered
    assert float(gait.shown(jnp.array(1.0), jnp.array(False), jnp)) == pytest.approx(math.pi)
    assert float(gait.shown(jnp.array(1.0), jnp.array(True), jnp)) == 1.0
    assert float(gait.advance(jnp.array(6.2), 1.9, 0.02, jnp)) == pytest.approx(6.2 + 2 * math.pi * 0.038 - 2 * math.pi,
                                                                                 rel=1e-5)


def test_swing_load_is_the_weight_share_on_the_swinging_foot():
    # phase pi/2: the right foot swings (sin > 0), the left (phase + pi) stands; 20 N of 50 N on the right
    phase = jnp.array([math.pi / 2, 3 * math.pi / 2])
    force = jnp.array([20.0, 30.0])
    assert float(rewards.swing_load(force, phase, jnp.array(True), jnp.array(50.0))) == pytest.approx(-0.4)
    assert float(rewards.swing_load(force, phase, jnp.array(False), jnp.array(50.0))) == 0.0
    # half a cycle later the left swings
    assert float(rewards.swing_load(force, phase + math.pi, jnp.array(True), jnp.array(50.0))) == pytest.approx(-0.6)


def test_foot_slip_counts_feet_in_contact():
    v = jnp.array([[3.0, 4.0, 0.0], [1.0, 0.0, 0.0]])
    w = jnp.array([[0.0, 0.0, 2.0], [0.0, 0.0, 0.0]])
    assert float(rewards.foot_slip(v, w, jnp.array([1.0, 0.0]))) == pytest.approx(-7.0)


def test_feet_phase_and_swing_target():
    target = rewards.phase_swing_height(jnp.array([math.pi / 2, 3 * math.pi / 2]), 0.035)
    np.testing.assert_allclose(np.asarray(target), [0.035, 0.0], atol=1e-7)
    z = jnp.array([0.025, 0.0])
    # |(0.025 - 0.035, 0)|^2 = 1e-4, sigma 0.01 -> exp(-1e-4 / 2e-4) = exp(-0.5)
    assert float(rewards.feet_phase(z, target, jnp.array(True), 0.01)) == pytest.approx(math.exp(-0.5), rel=1e-5)
    assert float(rewards.feet_phase(z, target, jnp.array(False), 0.01)) == 0.0


def test_stand_still_and_termination():
    q, q0 = jnp.array([0.1, -0.2]), jnp.zeros(2)
    assert float(rewards.stand_still(q, q0, jnp.array(True))) == pytest.approx(-0.3)
    assert float(rewards.stand_still(q, q0, jnp.array(False))) == 0.0
    assert float(rewards.termination(jnp.array(True), jnp.array(10), 1000)) == -1.0
    assert float(rewards.termination(jnp.array(True), jnp.array(1000), 1000)) == 0.0  # time limit, not a fall
    assert float(rewards.termination(jnp.array(False), jnp.array(10), 1000)) == 0.0


def test_capture_point_is_the_lip_capture_point():
    # CoM 0.01 m ahead of the support centre, moving back at 0.1 m/s, 0.3 m high:
    # xi = 0.01 - 0.1 / sqrt(9.81 / 0.3) = 0.01 - 0.017487 = -0.007487 m
    xi = 0.01 - 0.1 / math.sqrt(9.81 / 0.3)
    r = rewards.capture_point(jnp.array([0.01, 0.0]), jnp.array([-0.1, 0.0]), jnp.array(0.3), jnp.zeros(2), 0.02)
    assert float(r) == pytest.approx(math.exp(-xi**2 / (2 * 0.02**2)), rel=1e-5)
    # at rest over the support centre: 1, wherever the feet are
    assert float(rewards.capture_point(jnp.array([0.3, -0.2]), jnp.zeros(2), jnp.array(0.3),
                                       jnp.array([0.3, -0.2]), 0.02)) == pytest.approx(1.0)


def test_capture_point_pays_after_a_push_only_with_its_own_sigma():
    """``reward_shape.capture_point_pushed_sigma_m``: 0 (the default) leaves the term off while a
    push allows steps; > 0 pays it then with that sigma; standing keeps sigma 0.02, an order none."""
    from bruce_rl.env.config import RewardScales, RewardShape

    z, n = jnp.zeros, 16
    # pushed to 0.3 m/s over the feet's midpoint, CoM 0.355 m high: xi = 0.3 / sqrt(9.81 / 0.355) = 0.0571 m
    x = rewards.Inputs(command=z(3), tracked=z(3), base_linvel=z(3), base_angvel=z(3), gravity=jnp.array([0.0, 0.0, -1.0]),
                       motor_forces=z(n), q_motor=z(n), q_nom=z(n), action=z(n), last_action=z(n), contact=jnp.ones(2),
                       first_contact=z(2), air_time=z(2), foot_linvel=z((2, 3)), foot_angvel=z((2, 3)), foot_z=z(2),
                       phase=z(2), ordered=jnp.array(False), pushed=jnp.array(True), foot_force=jnp.full(2, 25.0),
                       weight=jnp.array(50.0), failed=jnp.array(False), step=jnp.array(5),
                       balance=(z(2), jnp.array([0.3, 0.0]), jnp.array(0.355), z(2)))
    xi2 = (0.3 / math.sqrt(9.81 / 0.355)) ** 2

    def term(shape, **change):
        return float(rewards.compute(x._replace(**change), RewardScales(capture_point=2.0), shape, 1000)["capture_point"])

    wide = RewardShape(capture_point_pushed_sigma_m=0.05)
    assert term(RewardShape()) == 0.0
    assert term(wide) == pytest.approx(2.0 * math.exp(-xi2 / (2 * 0.05**2)), rel=1e-5)   # 2 x 0.521
    assert term(wide, pushed=jnp.array(False)) == pytest.approx(2.0 * math.exp(-xi2 / (2 * 0.02**2)), rel=1e-5)
    assert term(wide, ordered=jnp.array(True)) == 0.0
    with pytest.raises(ValueError, match="capture_point_pushed_sigma_m"):
        RewardShape(capture_point_pushed_sigma_m=-0.01)


def test_foot_placement_pays_a_touchdown_by_its_distance_to_the_capture_point_target():
    """Hand-computed: the target is the capture point plus the foot's standing offset turned to the
    heading; a touchdown there pays 1, one sigma off exp(-1/2); no touchdown or no gate, nothing."""
    # heading +y (a quarter turn): the offset (0.01, -0.076) of the right foot turns to (0.076, 0.01)
    targets = rewards.placement_targets(jnp.array([1.0, 2.0]), jnp.array([0.0, 1.0]),
                                        jnp.array([[0.01, -0.076], [0.01, 0.076]]))
    assert targets.ravel().tolist() == pytest.approx([1.076, 2.01, 0.924, 2.01], abs=1e-6)
    feet = targets + jnp.array([[0.0, 0.0], [0.03, 0.04]])       # the left foot 0.05 m off
    touch = jnp.array([1.0, 1.0])
    r = rewards.foot_placement(feet, touch, targets, jnp.array(True), 0.05)
    assert float(r) == pytest.approx(1.0 + math.exp(-0.5), rel=1e-5)
    assert float(rewards.foot_placement(feet, jnp.array([0.0, 1.0]), targets, jnp.array(True), 0.05)) == \
        pytest.approx(math.exp(-0.5), rel=1e-5)
    assert float(rewards.foot_placement(feet, touch, targets, jnp.array(False), 0.05)) == 0.0
    from bruce_rl.env.config import RewardShape

    with pytest.raises(ValueError, match="foot_placement_sigma_m"):
        RewardShape(foot_placement_sigma_m=0.0)


def test_sixteen_terms_the_tables_thirteen_capture_point_swing_load_and_foot_placement():
    assert len(rewards.TERMS) == 16 and all(hasattr(rewards, t) for t in rewards.TERMS)


# ---------------------------------------------------------------------- filters vs scipy
@pytest.mark.parametrize("cutoff,rate", [(4.0, 50.0), (10.0, 50.0), (20.0, 500.0)])
def test_butterworth_matches_scipy_lfilter(cutoff, rate):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 3))
    f = filters.Butterworth.design(cutoff, rate)
    b, a = signal.butter(2, cutoff, fs=rate)
    np.testing.assert_allclose(f.b, b)
    np.testing.assert_allclose(f.a, a)
    expect = signal.lfilter(b, a, x, axis=0)
    state = jnp.zeros((2, 3))
    step = jax.jit(f.step)
    out = []
    for xi in x:
        state, y = step(state, jnp.asarray(xi, dtype=jnp.float32))
        out.append(np.asarray(y))
    np.testing.assert_allclose(np.array(out), expect, atol=2e-5)  # float32 recursion vs float64 scipy


def test_butterworth_init_is_at_rest_on_a_constant():
    f = filters.Butterworth.design(5.0, 50.0)
    state = f.init(jnp.array([0.7, -0.2]))
    for _ in range(20):
        state, y = f.step(state, jnp.array([0.7, -0.2]))
        np.testing.assert_allclose(np.asarray(y), [0.7, -0.2], atol=1e-6)


def test_butterworth_refuses_a_cutoff_above_nyquist():
    with pytest.raises(ValueError, match="Nyquist"):
        filters.Butterworth.design(30.0, 50.0)


def test_deadband_play_operator():
    y = jnp.array(0.0)
    seq, out = [0.01, 0.03, 0.1, 0.08, 0.04, -0.1], []
    for x in seq:
        y = filters.deadband(y, jnp.array(x), 0.02)
        out.append(float(y))
    # hand-computed: hold, hold(0.03-0=0.03>0.02 -> 0.01), 0.08, hold, 0.06, -0.08
    np.testing.assert_allclose(out, [0.0, 0.01, 0.08, 0.08, 0.06, -0.08], atol=1e-7)


# ---------------------------------------------------------------------- latency
@pytest.mark.parametrize("delay", [0, 1, 2])
def test_action_delay_is_exact(delay):
    buf = latency.action_buffer_init(jnp.zeros(2), max_delay=2)
    applied = []
    for t in range(6):
        buf, a = latency.action_buffer_push(buf, jnp.array([t, -t], dtype=jnp.float32), jnp.array(delay))
        applied.append(float(a[0]))
    expect = [max(t - delay, 0) if t >= delay else 0.0 for t in range(6)]
    assert applied == expect


def test_observation_delay_interpolates_between_steps():
    now, prev = jnp.array([1.0]), jnp.array([0.0])
    assert float(latency.delayed_observation(now, prev, jnp.array(0.0), 0.02)[0]) == 1.0
    assert float(latency.delayed_observation(now, prev, jnp.array(0.005), 0.02)[0]) == pytest.approx(0.75)
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    delays = np.asarray(jax.vmap(lambda k: latency.sample_observation_delay(k, 0.010, 0.020))(keys))
    assert delays.min() >= 0.0 and delays.max() <= 0.020
    # |N(0, 10 ms)|: mean 10 ms * sqrt(2 / pi) = 7.98 ms (the clip at 20 ms removes ~5 %)
    assert 0.0070 < delays.mean() < 0.0082
    ints = np.asarray(jax.vmap(lambda k: latency.sample_action_delay(k, 2))(keys))
    assert set(np.unique(ints)) == {0, 1, 2}
    # a randomisation curriculum's share: the delay's std halved (mean 3.99 ms), no action delay at 0
    half = np.asarray(jax.vmap(lambda k: latency.sample_observation_delay(k, 0.010, 0.020, 0.5))(keys))
    assert 0.0037 < half.mean() < 0.0042
    assert set(np.unique(np.asarray(jax.vmap(lambda k: latency.sample_action_delay(k, 2, 0.0))(keys)))) == {0}


# ---------------------------------------------------------------------- observation
def test_projected_gravity_conventions():
    from bruce_rl.env import observation

    np.testing.assert_allclose(np.asarray(observation.projected_gravity(jnp.array([1.0, 0, 0, 0]))), [0, 0, -1])
    th = 0.3  # body rolled by +th about x: gravity in the body frame is (0, -sin th, -cos th)
    q = jnp.array([math.cos(th / 2), math.sin(th / 2), 0.0, 0.0])
    np.testing.assert_allclose(np.asarray(observation.projected_gravity(q)), [0, -math.sin(th), -math.cos(th)],
                               atol=1e-6)
    # the numpy path gives the same numbers (the deployment runtime has no JAX)
    np.testing.assert_allclose(observation.projected_gravity(np.asarray(q), xp=np), observation.projected_gravity(q),
                               atol=1e-7)


def test_frame_layout_and_history():
    from bruce_rl.env import observation

    args = (jnp.array([0.1, 0.2, 0.3]), jnp.array([1.0, 0, 0, 0]), jnp.array([0.2, 0.0, 0.1]), jnp.ones(16),
            jnp.zeros(16), jnp.full(16, 0.5))
    paper = observation.Layout()
    f = paper.frame(*args)
    assert f.shape == (paper.size,) == (39,)   # eq. (obs): 1 + 3 + 3 + 16 + 16
    assert float(f[0]) == pytest.approx(0.3)  # yaw rate = gyro z
    np.testing.assert_array_equal(paper.sensor_mask, np.r_[np.ones(4), np.zeros(3), np.ones(16), np.zeros(16)])
    # all three rates: roll, pitch, yaw first, the rest of the frame unchanged
    xyz = observation.Layout("xyz")
    g = xyz.frame(*args)
    assert g.shape == (xyz.size,) == (41,)
    np.testing.assert_allclose(np.asarray(g[:3]), [0.1, 0.2, 0.3], atol=1e-7)
    np.testing.assert_array_equal(np.asarray(g[3:]), np.asarray(f[1:]))
    np.testing.assert_array_equal(xyz.sensor_mask, np.r_[np.ones(6), np.zeros(3), np.ones(16), np.zeros(16)])
    assert observation.Layout.from_entries([list(e) for e in xyz.entries]) == xyz
    assert observation.Layout.from_entries([["yaw_rate", 3]]) is None
    with pytest.raises(ValueError, match="yaw or xyz"):
        observation.Layout("xy")
    # the gait clock: (sin, cos) of the phase right after the command, not a sensor (mask 0)
    clock = observation.Layout("xyz", clock=True)
    c = clock.frame(*args, phase=jnp.asarray(math.pi / 6))
    assert c.shape == (clock.size,) == (43,)
    np.testing.assert_allclose(np.asarray(c[9:11]), [0.5, math.sqrt(3) / 2], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(c[:9]), np.asarray(g[:9]))
    np.testing.assert_array_equal(np.asarray(c[11:]), np.asarray(g[9:]))
    np.testing.assert_array_equal(clock.sensor_mask, np.r_[np.ones(6), np.zeros(5), np.ones(16), np.zeros(16)])
    # every layout: 2 gyro choices x (no clock; clock with 0-4 harmonics of the command x clock products)
    assert observation.Layout.from_entries(clock.entries) == clock and len(set(observation.Layout.every())) == 12
    # the command x clock products after the clock, command-major: c_i cos(k pi/6), c_i sin(k pi/6), k = 1, 2
    prod = observation.Layout("xyz", clock=True, clock_command=2)
    p = np.asarray(prod.frame(*args, phase=jnp.asarray(math.pi / 6)))
    h3 = math.sqrt(3) / 2
    np.testing.assert_allclose(p[11:23], [0.2 * h3, 0.1, 0.1, 0.2 * h3, 0, 0, 0, 0, 0.1 * h3, 0.05, 0.05, 0.1 * h3],
                               atol=1e-6)
    np.testing.assert_array_equal(p[23:], np.asarray(c[11:]))
    assert prod.size == 55 and not prod.sensor_mask[11:23].any()
    np.testing.assert_array_equal(prod.columns("clock_command", 2), np.r_[np.arange(11, 23), np.arange(66, 78)])
    assert observation.Layout.from_entries(prod.entries) == prod
    with pytest.raises(ValueError, match="only with the gait clock"):
        observation.Layout("xyz", clock=False, clock_command=1)
    with pytest.raises(ValueError, match="gait phase"):
        clock.frame(*args)
    h = jnp.zeros((3, 39))
    h = observation.push_history(h, f)
    h = observation.push_history(h, 2 * f)
    np.testing.assert_allclose(np.asarray(h[0]), 2 * np.asarray(f))
    np.testing.assert_allclose(np.asarray(h[1]), np.asarray(f))
    assert float(jnp.abs(h[2]).sum()) == 0.0
