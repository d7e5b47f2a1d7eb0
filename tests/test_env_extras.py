"""Environment details checked against independent references: the terrain against MuJoCo's own
ray casts, the displaced IMU against a MuJoCo accelerometer placed there, the observed gravity
against the deployment runtime's Madgwick filter, the observation filter against scipy, episode
bookkeeping by hand."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy import signal

from bruce_rl.env.config import EnvConfig, Filters, stage, paper_stage
from bruce_rl.env.locomotion import PRIVILEGED_SIZE, LocomotionEnv
from bruce_rl.model import BuildOptions, build


@pytest.fixture(scope="module")
def rough():
    bm = build(BuildOptions(terrain="rough"))
    return LocomotionEnv(bm, stage("terrain"))


def test_terrain_is_redrawn_per_episode_within_range(rough):
    lo, hi = rough.cfg.randomization.terrain_height_m
    top = rough.hfield_size[2]
    pos = np.array([np.asarray(rough.randomize(jax.random.PRNGKey(i)).terrain_pos) for i in range(30)])
    height = pos[:, 2] + top                      # bumps rise this far above the floor
    assert np.all((height >= lo - 1e-7) & (height <= hi + 1e-7))
    assert np.all(np.abs(pos[:, :2]) <= rough.cfg.randomization.terrain_shift_m)
    assert len(np.unique(np.round(pos, 6), axis=0)) == 30


def test_terrain_height_matches_mujoco_ray_casts(rough):
    m = rough.model
    d = mujoco.MjData(m)
    body_pos = m.body_pos.copy()
    try:
        for seed in (7, 8):
            rnd = rough.randomize(jax.random.PRNGKey(seed))
            m.body_pos[rough.terrain_body] = np.asarray(rnd.terrain_pos)
            mujoco.mj_forward(m, d)
            xy = np.random.default_rng(seed).uniform(0.3, 1.5, (40, 2))  # clear of the robot
            ours = np.asarray(rough.terrain_height(rnd.terrain_pos, jnp.asarray(xy, jnp.float32)))
            geomid = np.zeros(1, np.int32)
            for (x, y), z in zip(xy, ours):
                dist = mujoco.mj_ray(m, d, np.array([x, y, 1.0]), np.array([0, 0, -1.0]), None, 1, -1, geomid)
                assert geomid[0] in (m.geom("floor").id, m.geom("terrain").id)
                assert 1.0 - dist == pytest.approx(z, abs=1e-3)  # MuJoCo's triangles vs our bilinear, 5 cm grid
    finally:
        m.body_pos[:] = body_pos


def test_reset_on_rough_terrain_starts_on_the_ground_not_inside_it(rough):
    m = rough.model
    d = mujoco.MjData(m)
    body_pos = m.body_pos.copy()
    feet = [m.geom("foot_r").id, m.geom("foot_l").id]
    try:
        for i in range(5):
            s = rough.reset(jax.random.PRNGKey(100 + i))
            m.body_pos[rough.terrain_body] = np.asarray(s.randomized.terrain_pos)
            d.qpos[:] = np.asarray(s.physics.qpos)
            mujoco.mj_forward(m, d)
            pen = [d.contact.dist[j] for j in range(d.ncon) if set(feet) & set(d.contact.geom[j])]
            assert min(pen, default=0.0) > -1.5e-3                              # not inside a bump
            sole = min(d.geom_xpos[g][2] - m.geom_size[g][0] for g in feet)
            ground = float(rough.terrain_height(s.randomized.terrain_pos, jnp.asarray(d.geom_xpos[feet][:, :2])).max())
            assert sole - ground < 0.02                                         # and not high above it
    finally:
        m.body_pos[:] = body_pos


def test_displaced_imu_reads_what_a_mujoco_accelerometer_there_reads():
    bm = build()
    env = LocomotionEnv(bm, EnvConfig())
    r = np.array([0.006, -0.004, 0.005])
    spec = bm.spec.copy()
    imu = spec.site("imu")
    body = spec.body("base_link")
    site = body.add_site(name="imu_moved", pos=list(np.asarray(imu.pos) + r), quat=list(imu.quat))
    del site
    spec.add_sensor(name="acc_moved", type=mujoco.mjtSensor.mjSENS_ACCELEROMETER,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="imu_moved")
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    d.qvel[3:6] = [1.5, -2.0, 3.0]            # a fast spin of the base makes the lever arm matter
    d.qvel[6:] = np.random.default_rng(1).normal(0, 0.5, m.nv - 6)
    mujoco.mj_forward(m, d)
    rnd = dataclasses.replace(env.randomize(jax.random.PRNGKey(0)), imu_offset=jnp.asarray(r, jnp.float32),
                              imu_tilt=jnp.zeros(3))
    _, acc, _ = env.imu(jnp.asarray(d.sensordata[:env.model.nsensordata], jnp.float32), rnd)
    expected = d.sensor("acc_moved").data
    centred = d.sensor("imu_acc").data
    assert np.linalg.norm(expected - centred) > 0.05                     # the displacement is visible ...
    np.testing.assert_allclose(np.asarray(acc), expected, atol=2e-3 * np.linalg.norm(expected))  # ... and exact


def _gravity_slice(env):
    """Where the projected gravity sits in a frame (by the layout's names)."""
    start = 0
    for name, n in env.layout.entries:
        if name == "projected_gravity":
            return slice(start, start + 3)
        start += n
    raise AssertionError("no projected gravity in the frame")


def _sensor(m, sd, name):
    i = m.sensor(name).id
    return np.asarray(sd[m.sensor_adr[i]:m.sensor_adr[i] + m.sensor_dim[i]], np.float64)


def test_madgwick_step_and_start_are_the_runtimes_filter():
    """``observation.madgwick_correct`` is ``env.madgwick.Madgwick.update`` without the gyro, and
    ``quat_from_gravity`` its reset, in numpy and (float32) JAX."""
    from bruce_rl.env.madgwick import Madgwick, quat_from_accelerometer
    from bruce_rl.env import observation

    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        acc = rng.normal(size=3) * 5.0
        f = Madgwick(0.05, q)
        f.update([0.0, 0.0, 0.0], acc, 0.002)
        np.testing.assert_allclose(observation.madgwick_correct(q, acc, 0.05, 0.002, xp=np), f.quat, atol=1e-12)
        np.testing.assert_allclose(np.asarray(observation.madgwick_correct(jnp.asarray(q, jnp.float32),
                                                                           jnp.asarray(acc, jnp.float32), 0.05, 0.002)),
                                   f.quat, atol=1e-6)
        np.testing.assert_allclose(observation.quat_from_gravity(acc, xp=np), quat_from_accelerometer(acc), atol=1e-12)
    # free fall (a zero reading) leaves the estimate alone, as the runtime's filter does
    np.testing.assert_array_equal(observation.madgwick_correct(q, np.zeros(3), 0.05, 0.002, xp=np), q)


def test_displaced_accelerometer_biases_the_observed_gravity_as_the_filter_does():
    """Regression: the IMU displacement was drawn and computed, then unused (the projected gravity came
    from the true orientation). Now the policy's gravity is the Madgwick filter's, fed the displaced
    accelerometer: two robots moving identically, one IMU 7 cm off the site, observe gravities that
    differ by what the deployment runtime's filter (``env/madgwick.py``) makes of the rigid-body
    readings ``a + alpha x r + omega x (omega x r)`` (scipy rotations, numpy), and with no
    displacement the same filter's. ``gravity_estimate="exact"`` keeps the true orientation."""
    from scipy.spatial.transform import Rotation

    from bruce_rl.env.madgwick import Madgwick

    base = dataclasses.replace(paper_stage("stand"), gravity_estimate="madgwick")
    cfg = dataclasses.replace(base, disturbances=dataclasses.replace(base.disturbances, obs_noise=0.0),
                              latency=dataclasses.replace(base.latency, obs_delay_std_s=0.0))
    bm = build()
    m = bm.model
    offsets = np.array([[0.0, 0.0, 0.0], [0.05, -0.04, 0.03]])
    steps = 15
    actions = [jnp.full((2, 16), 0.2 * np.sin(2 * np.pi * t / 10), jnp.float32) for t in range(steps)]
    env = LocomotionEnv(bm, cfg)
    grav = _gravity_slice(env)
    key = jax.random.PRNGKey(4)
    s = jax.vmap(env.reset)(jnp.stack([key, key]))
    s = dataclasses.replace(s, randomized=dataclasses.replace(s.randomized, imu_offset=jnp.asarray(offsets, jnp.float32)))
    step = jax.jit(jax.vmap(env.step))
    sd, obs = [np.asarray(s.physics.sensordata[0], np.float64)], []
    for a in actions:
        s = step(s, a)
        assert np.asarray(s.step).tolist() == [len(obs) + 1] * 2                # no episode ended
        np.testing.assert_array_equal(np.asarray(s.physics.qpos[0]), np.asarray(s.physics.qpos[1]))  # same motion
        sd.append(np.asarray(s.physics.sensordata[0], np.float64))
        obs.append(np.asarray(s.obs[:, grav], np.float64))
    got = np.array(obs)                                                         # [step, robot, 3]
    rnd = jax.tree_util.tree_map(lambda x: x[1], s.randomized)                  # the displaced robot's draw
    tilt = Rotation.from_rotvec(np.asarray(rnd.imu_tilt, np.float64))

    def imu(x, r):
        site = Rotation.from_quat(_sensor(m, x, "imu_quat"), scalar_first=True)
        w, alpha = _sensor(m, x, "imu_gyro"), site.inv().apply(_sensor(m, x, "imu_angacc"))
        acc = _sensor(m, x, "imu_acc") + np.cross(alpha, r) + np.cross(w, np.cross(w, r))
        return site * tilt, tilt.inv().apply(acc)

    down = np.array([0.0, 0.0, -1.0])
    expected = []
    for r in offsets:
        true, _ = imu(sd[0], r)
        f = Madgwick(cfg.madgwick_beta)
        f.reset(true.inv().apply(-down))                   # the filter starts at rest, from gravity
        error = Rotation.from_quat(f.quat, scalar_first=True) * true.inv()
        g = []
        for x in sd[1:]:
            true, acc = imu(x, r)
            # the filter's estimate follows the true rotation, then takes its accelerometer steps
            f = Madgwick(cfg.madgwick_beta, (error * true).as_quat(scalar_first=True))
            for _ in range(cfg.substeps):
                f.update([0.0, 0.0, 0.0], acc, m.opt.timestep)
            est = Rotation.from_quat(f.quat, scalar_first=True)
            error = est * true.inv()
            g.append(est.inv().apply(down))
        expected.append(g)
    expected = np.transpose(np.array(expected), (1, 0, 2))    # [step, robot, 3]
    np.testing.assert_allclose(got, expected, atol=3e-4)
    shift = got[:, 1] - got[:, 0]
    assert np.abs(shift).max() > 2e-3                                       # the displacement acts ...
    np.testing.assert_allclose(shift, expected[:, 1] - expected[:, 0], atol=3e-4)   # ... by the filter's amount
    # "exact": the frame's gravity is the true orientation's, wherever the accelerometer is
    exact = LocomotionEnv(bm, dataclasses.replace(cfg, gravity_estimate="exact"))
    error = exact.imu_estimate_reset(jnp.asarray(sd[0], jnp.float32), rnd)
    for x in sd[1:]:
        quat, error = exact.imu_estimate(jnp.asarray(x, jnp.float32), rnd, error)
        frame = exact._frame(jnp.asarray(x, jnp.float32), rnd, jnp.zeros(3), jnp.zeros(16), key, jnp.zeros(2), quat)
        np.testing.assert_allclose(np.asarray(frame[grav]), imu(x, np.zeros(3))[0].inv().apply(down), atol=2e-5)
    with pytest.raises(ValueError, match="gravity_estimate"):
        EnvConfig(gravity_estimate="true")


def test_once_per_control_step_filter_follows_the_runtimes_500_hz_filter():
    """The environment has its sensors once per control step, the robot's filter runs at 500 Hz on
    every IMU sample. Over 3 s of shoves, with the deployment runtime's filter fed every physics
    step's gyro and a MuJoCo accelerometer placed at the displaced IMU as the reference, the
    environment's estimate stays much closer to it than either is to the true gravity."""
    from bruce_rl.env.madgwick import Madgwick
    from bruce_rl.env import observation

    bm = build()
    env = LocomotionEnv(bm, EnvConfig(gravity_estimate="madgwick"))
    r = np.array([0.006, -0.006, 0.006])                       # the paper's largest displacement
    spec = bm.spec.copy()
    imu_site = spec.site("imu")
    spec.body("base_link").add_site(name="imu_moved", pos=list(np.asarray(imu_site.pos) + r), quat=list(imu_site.quat))
    spec.add_sensor(name="acc_moved", type=mujoco.mjtSensor.mjSENS_ACCELEROMETER,
                    objtype=mujoco.mjtObj.mjOBJ_SITE, objname="imu_moved")
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    for _ in range(500):                                       # settle: both filters start at rest
        mujoco.mj_step(m, d)
    rnd = dataclasses.replace(env.randomize(jax.random.PRNGKey(0)), imu_offset=jnp.asarray(r, jnp.float32),
                              imu_tilt=jnp.zeros(3))
    n = env.model.nsensordata
    estimate = jax.jit(env.imu_estimate)
    error = env.imu_estimate_reset(jnp.asarray(d.sensordata[:n], jnp.float32), rnd)
    reference = Madgwick(env.cfg.madgwick_beta)
    reference.reset(d.sensor("acc_moved").data)
    rng = np.random.default_rng(0)
    gap, off = [], []
    for k in range(150):
        if k % 25 == 0:
            d.qvel[0:2] += rng.uniform(-0.08, 0.08, 2)          # a shove
        if k % 5 == 0:
            d.ctrl[:] = m.key_ctrl[0] + rng.normal(0, 0.02, m.nu)
        for _ in range(env.cfg.substeps):
            mujoco.mj_step(m, d)
            reference.update(d.sensor("imu_gyro").data, d.sensor("acc_moved").data, m.opt.timestep)
        quat, error = estimate(jnp.asarray(d.sensordata[:n], jnp.float32), rnd, error)
        ref = observation.projected_gravity(reference.quat, xp=np)
        gap.append(np.linalg.norm(np.asarray(observation.projected_gravity(quat)) - ref))
        off.append(np.linalg.norm(ref - observation.projected_gravity(d.sensor("imu_quat").data, xp=np)))
    assert d.sensor("base_pos").data[2] > 0.3                  # it stayed up
    gap, off = np.array(gap), np.array(off)
    print(f"500 Hz filter vs truth: mean {off.mean():.4f}, max {off.max():.4f}; environment's vs 500 Hz: "
          f"mean {gap.mean():.4f}, max {gap.max():.4f}")
    assert off.mean() > 0.004                                  # the filter does leave the truth ...
    assert gap.mean() < 0.35 * off.mean() and gap.max() < 0.4 * off.max()   # ... and ours follows it


def test_all_rates_gyro_frame_holds_the_tilted_imus_three_rates():
    """``env.gyro=xyz``: the frame starts with MuJoCo's gyro reading turned into the tilted IMU's
    frame (scipy's rotation as the expectation), the paper's layout with its z rate alone."""
    from scipy.spatial.transform import Rotation

    bm = build()
    quiet = dataclasses.replace(EnvConfig().disturbances, obs_noise=0.0)
    env = LocomotionEnv(bm, dataclasses.replace(EnvConfig(), gyro="xyz", disturbances=quiet))
    paper = LocomotionEnv(bm, dataclasses.replace(EnvConfig(), disturbances=quiet))
    assert env.observation_size == 5 * 41 and paper.observation_size == 5 * 39
    d = mujoco.MjData(bm.model)
    mujoco.mj_resetDataKeyframe(bm.model, d, bm.model.key("home").id)
    d.joint("floating_base").qvel[3:6] = [0.4, -0.7, 0.2]   # the base turning about all three axes
    mujoco.mj_forward(bm.model, d)
    tilt = np.array([0.05, -0.03, 0.02])
    rnd = dataclasses.replace(env.randomize(jax.random.PRNGKey(0)), imu_tilt=jnp.asarray(tilt, jnp.float32))
    sd = jnp.asarray(d.sensordata, jnp.float32)
    expected = Rotation.from_rotvec(tilt).inv().apply(d.sensor("imu_gyro").data)
    assert np.abs(d.sensor("imu_gyro").data).min() > 0.1
    args = (sd, rnd, jnp.zeros(3), jnp.zeros(16), jax.random.PRNGKey(1), jnp.zeros(2))
    np.testing.assert_allclose(np.asarray(env._frame(*args)[:3]), expected, atol=1e-5)
    np.testing.assert_allclose(np.asarray(paper._frame(*args)[:1]), expected[2:], atol=1e-5)


def test_gait_clock_is_observed_exactly_despite_noise_and_delay():
    """``env.gait_clock``: after k control steps the frame holds (sin, cos) of 2 pi f dt k, the phase
    the feet-phase reward follows, untouched by the observation noise and the delay."""
    cfg = dataclasses.replace(EnvConfig(), gait_clock=True, gyro="xyz",
                              latency=dataclasses.replace(EnvConfig().latency, obs_delay_std_s=0.02))
    env = LocomotionEnv(build(), cfg)
    assert env.observation_size == 5 * 43
    state = dataclasses.replace(env.reset(jax.random.PRNGKey(3)), command=jnp.array([0.15, 0.0, 0.0]))
    step = jax.jit(env.step)
    for k in range(1, 8):
        state = step(state, jnp.zeros(16))
        w = 2 * np.pi * cfg.reward_shape.gait_frequency_hz * cfg.control_dt_s * k
        np.testing.assert_allclose(np.asarray(state.obs[9:11]), [np.sin(w), np.cos(w)], atol=1e-5)
        np.testing.assert_allclose(np.asarray(state.obs[43 + 9:43 + 11]), [np.sin(w - 2 * np.pi * 1.9 * 0.02),
                                                                           np.cos(w - 2 * np.pi * 1.9 * 0.02)], atol=1e-5)
    # the sensor part is noisy and delayed: the observed joints are not the simulator's
    exact = np.asarray(env._motor_positions(state.physics.sensordata) - env.q_nom)
    assert np.abs(np.asarray(state.obs[11:27]) - exact).max() > 1e-3
    # standing (a command below the rewards' epsilon) the clock shows phase pi, both feet in stance
    state = step(dataclasses.replace(state, command=jnp.array([0.03, 0.0, 0.0])), jnp.zeros(16))
    np.testing.assert_allclose(np.asarray(state.obs[9:11]), [0.0, -1.0], atol=1e-6)
    # ordered to step in place, at zero velocity, the clock runs on where it is
    state = step(dataclasses.replace(state, command=jnp.zeros(3), step_order=jnp.array(True)), jnp.zeros(16))
    w2 = w + 2 * (2 * np.pi * 1.9 * 0.02)     # two steps on: the phase ran while the clock showed pi
    np.testing.assert_allclose(np.asarray(state.obs[9:11]), [np.sin(w2), np.cos(w2)], atol=1e-5)


def test_observation_filter_is_scipy_butterworth_on_the_sensor_part_only():
    cfg = dataclasses.replace(EnvConfig(), filters=Filters(obs_cutoff_hz=5.0))
    env = LocomotionEnv(build(), cfg)
    rng = np.random.default_rng(0)
    raw = rng.normal(size=(60, env.layout.size)).astype(np.float32)
    state = env.obs_lpf.init(raw[0])
    prev = jnp.asarray(raw[0])
    out = []
    for x in raw:
        state, prev = env._filter_frame(state, prev, jnp.asarray(x))
        out.append(np.asarray(prev))
    out = np.array(out)
    b, a = signal.butter(2, 5.0, fs=50.0)
    zi = signal.lfilter_zi(b, a)[:, None] * raw[0]
    expected, _ = signal.lfilter(b, a, raw, axis=0, zi=zi)
    mask = env.sensor_mask.astype(bool)
    np.testing.assert_allclose(out[:, mask], expected[:, mask], atol=1e-5)
    np.testing.assert_array_equal(out[:, ~mask], raw[:, ~mask])          # command and last action pass


def test_time_limit_truncates_and_a_fall_terminates():
    cfg = dataclasses.replace(paper_stage("stand"), episode_steps=3)
    env = LocomotionEnv(build(), cfg)
    step = jax.jit(env.step)
    s = env.reset(jax.random.PRNGKey(0))
    assert s.privileged.shape == (PRIVILEGED_SIZE,)
    np.testing.assert_allclose(np.asarray(s.privileged[6:9]), [0, 0, -1], atol=1e-3)  # true gravity, upright
    for i in range(3):
        s = step(s, jnp.zeros(16))
    assert bool(s.done) and bool(s.truncated)
    assert float(s.metrics["episode_length"]) == 3 and float(s.metrics["fell"]) == 0
    assert int(s.step) == 0                                               # a new episode has begun
    # a fall: the base tipped over beyond max_tilt
    s = env.reset(jax.random.PRNGKey(1))
    q = s.physics.qpos.at[3:7].set(jnp.array([np.cos(0.7), np.sin(0.7), 0.0, 0.0]))  # 1.4 rad roll
    s = dataclasses.replace(s, physics=dataclasses.replace(s.physics, qpos=q))
    s = step(s, jnp.zeros(16))
    assert bool(s.done) and not bool(s.truncated) and float(s.metrics["fell"]) == 1


def test_com_sensors_are_the_mass_weighted_mean_of_the_bodies():
    """The capture-point reward reads ``com_pos``/``com_linvel``: check them against the bodies'
    mass-weighted positions and a finite difference of the same over one step."""
    bm = build()
    m, d = bm.model, mujoco.MjData(bm.model)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    d.qvel[:] = np.random.default_rng(0).normal(0.0, 0.3, m.nv)
    mujoco.mj_forward(m, d)

    def com(data):
        w = m.body_mass[1:]  # every body below the world (the robot has one tree, rooted at the base)
        return (w[:, None] * data.xipos[1:]).sum(0) / w.sum()

    adr = {n: m.sensor_adr[m.sensor(n).id] for n in ("com_pos", "com_linvel")}
    np.testing.assert_allclose(d.sensordata[adr["com_pos"]:adr["com_pos"] + 3], com(d), atol=1e-9)
    p0, v0 = com(d), d.sensordata[adr["com_linvel"]:adr["com_linvel"] + 3].copy()
    h = 1e-6
    d2 = mujoco.MjData(m)
    d2.qpos[:] = d.qpos
    mujoco.mj_integratePos(m, d2.qpos, d.qvel, h)
    mujoco.mj_kinematics(m, d2)
    np.testing.assert_allclose((com(d2) - p0) / h, v0, atol=1e-4)


def test_a_kick_adds_the_same_velocity_to_every_body():
    """A kick is a change of the free joint's linear velocity: the whole robot translates faster by
    ``dv`` (every body's linear velocity, hence the CoM's, changes by exactly that)."""
    cfg = stage("kicks")
    env = LocomotionEnv(build(), cfg)
    state = env.reset(jax.random.PRNGKey(0))
    one = jnp.ones(())
    kicked, big = env._kick(state.physics, cfg.disturbances.small_kick_interval_steps, jax.random.PRNGKey(1),
                            jax.random.PRNGKey(2), one)
    assert not bool(big)         # a small kick only
    m = env.model
    vel = []
    for phys in (state.physics, kicked):
        d = mujoco.MjData(m)
        d.qpos[:], d.qvel[:] = np.asarray(phys.qpos), np.asarray(phys.qvel)
        mujoco.mj_forward(m, d)
        vel.append(d.sensordata[m.sensor_adr[m.sensor("com_linvel").id]:][:3].copy())
    dv = vel[1] - vel[0]
    lo, hi = cfg.disturbances.small_kick_speed_mps
    assert lo - 1e-6 <= np.linalg.norm(dv[:2]) <= hi + 1e-6 and abs(dv[2]) < 1e-9
    # off the kick interval nothing happens
    same, big = env._kick(state.physics, 3, jax.random.PRNGKey(1), jax.random.PRNGKey(2), one)
    np.testing.assert_array_equal(np.asarray(same.qvel), np.asarray(state.physics.qvel))
    assert not bool(big)
    # a large kick alone (a step that is a multiple of its interval, not of the small kicks')
    at = cfg.disturbances.kick_interval_steps
    assert at % cfg.disturbances.small_kick_interval_steps == 0
    at_large = dataclasses.replace(cfg.disturbances, small_kicks=False)
    env_large = LocomotionEnv(env.bm, dataclasses.replace(cfg, disturbances=at_large))
    planar = []
    for scale in (1.0, 0.5, 0.0):
        k, big = env_large._kick(state.physics, at, jax.random.PRNGKey(1), jax.random.PRNGKey(2), jnp.asarray(scale))
        planar.append(np.asarray(k.qvel - state.physics.qvel)[env.base_dadr:env.base_dadr + 2])
        assert bool(big) == (scale > 0)
    lo, hi = cfg.disturbances.kick_speed_mps
    assert lo - 1e-6 <= np.linalg.norm(planar[0]) <= hi + 1e-6
    # the push curriculum's scale: half the speed, same direction; 0, no kick at all
    np.testing.assert_allclose(planar[1], 0.5 * planar[0], rtol=1e-6)
    np.testing.assert_array_equal(planar[2], 0.0)


def test_a_new_episode_keeps_the_curriculums_scales_and_draws_its_command_at_the_command_scale():
    moving = dataclasses.replace(stage("kicks").commands, zero_probability=0.0)
    env = LocomotionEnv(build(), dataclasses.replace(stage("kicks"), commands=moving))
    s = dataclasses.replace(env.reset(jax.random.PRNGKey(0)), kick_scale=jnp.asarray(0.3), assist_scale=jnp.asarray(0.6),
                            command_scale=jnp.asarray(0.0))
    last = dataclasses.replace(s, step=jnp.asarray(env.cfg.episode_steps - 1, jnp.int32))
    after = jax.jit(env.step)(last, jnp.zeros(env.action_size))
    assert bool(after.truncated) and int(after.step) == 0        # the time limit started a new episode
    assert float(after.kick_scale) == pytest.approx(0.3) and float(after.assist_scale) == pytest.approx(0.6)
    assert float(after.command_scale) == 0.0
    # the step's at-rest tracking: exp(-|v_cmd|^2 / (2 sigma^2)) of the command it ran under, by hand
    cmd, sigma = np.asarray(last.command)[:2], env.cfg.reward_shape.tracking_sigma
    assert float(after.metrics["command/at_rest_tracking"]) == pytest.approx(np.exp(-(cmd @ cmd) / (2 * sigma**2)), rel=1e-5)
    # scale 0: the start box (forward only, commands.start_*), not the stage's ranges
    vx, vy, yaw = np.asarray(after.command)
    assert 0.15 <= vx <= 0.25 and vy == 0.0 and yaw == 0.0


def test_kick_levels_rise_with_each_kick_survived_and_drop_with_a_fall():
    """The push curriculum per environment: +up when a large kick comes due, -down at a fall,
    within [0, 1]; the time limit keeps the level; the probe's and a trained policy's robot has none."""
    from bruce_rl.training.run import unassisted

    d = dataclasses.replace(stage("kicks").disturbances, kick_interval_steps=5, small_kicks=False,
                            kick_level_up=0.1, kick_level_down=0.3)
    env = LocomotionEnv(build(), dataclasses.replace(stage("kicks"), disturbances=d, episode_steps=12))
    step = jax.jit(env.step)
    zero = jnp.zeros(env.action_size)
    s = dataclasses.replace(env.reset(jax.random.PRNGKey(0)), kick_scale=jnp.asarray(0.0))
    levels = []
    for _ in range(12):
        s = step(s, zero)
        levels.append(float(s.kick_scale))
    # kicks due after steps 5 and 10 (at 0 and 0.1 x their speed: the robot stays up); the time limit at 12
    assert levels == pytest.approx([0.0] * 4 + [0.1] * 5 + [0.2] * 3) and bool(s.truncated)
    near_top = dataclasses.replace(s, kick_scale=jnp.asarray(0.95), step=jnp.asarray(4, jnp.int32))
    assert float(step(near_top, zero).kick_scale) == pytest.approx(1.0)          # capped at full speed
    # a fall (the base rolled 1.4 rad) lowers it by 0.3 for the next episode
    s = dataclasses.replace(env.reset(jax.random.PRNGKey(1)), kick_scale=jnp.asarray(1.0))
    q = s.physics.qpos.at[3:7].set(jnp.array([np.cos(0.7), np.sin(0.7), 0.0, 0.0]))
    s = step(dataclasses.replace(s, physics=dataclasses.replace(s.physics, qpos=q)), zero)
    assert bool(s.done) and not bool(s.truncated) and float(s.kick_scale) == pytest.approx(0.7)
    low = dataclasses.replace(s, kick_scale=jnp.asarray(0.2), physics=dataclasses.replace(s.physics, qpos=q))
    assert float(step(low, zero).kick_scale) == 0.0                              # and not below 0
    assert not unassisted(env).cfg.disturbances.kick_levels
    with pytest.raises(ValueError, match="both be > 0"):
        dataclasses.replace(d, kick_level_down=0.0)


def test_command_ranges_move_linearly_from_the_start_box_to_the_stage_ranges():
    from bruce_rl.env.config import Commands

    c = Commands(vx_mps=(-0.1, 0.2), vy_mps=(-0.1, 0.1), yaw_rate=(-0.5, 0.5), start_vx_mps=(0.15, 0.25))
    assert c.ranges(1.0) == ([-0.1, -0.1, -0.5], [0.2, 0.1, 0.5])
    assert c.ranges(0.0) == ([0.15, 0.0, 0.0], [0.25, 0.0, 0.0])
    lo, hi = c.ranges(0.5)
    np.testing.assert_allclose(lo, [0.025, -0.05, -0.25])       # halfway, by hand
    np.testing.assert_allclose(hi, [0.225, 0.05, 0.25])
    with pytest.raises(ValueError, match="start_vx_mps"):
        Commands(start_vx_mps=(0.3, 0.2))


def test_the_trigger_teacher_is_a_share_of_episodes_and_never_outside_training():
    """``gait.trigger_teacher``: the share of episodes drawn with the teacher; a trained policy's
    robot and the end-of-stage evaluation have none."""
    from bruce_rl.config_io import to_dict
    from bruce_rl.env.gait import Gait
    from bruce_rl.policy.trained import TrainedPolicy
    from bruce_rl.training.run import unassisted

    base = stage("kicks")
    cfg = dataclasses.replace(base, gait=dataclasses.replace(base.gait, trigger_hold_s=0.1, trigger_teacher=0.5))
    env = LocomotionEnv.from_config(cfg)
    drawn = jax.vmap(lambda k: env.randomize(k, 1.0).trigger_teacher)(jax.random.split(jax.random.PRNGKey(3), 400))
    assert 0.4 < float(np.mean(drawn)) < 0.6 and not bool(env.nominal_randomization().trigger_teacher)
    assert unassisted(env).cfg.gait.trigger_teacher == 0.0
    policy = TrainedPolicy(None, None, (), {"env": to_dict(cfg)})
    assert policy.env_config.gait.trigger_teacher == 0.0 and policy.env_config.gait.trigger_hold_s == 0.1
    with pytest.raises(ValueError, match="trigger_teacher"):
        Gait(trigger_teacher=1.0, push_hold_s=0.6)
    with pytest.raises(ValueError, match="share of the episodes"):
        Gait(trigger_teacher=1.5, push_hold_s=0.6, trigger_hold_s=0.6)


def test_a_large_kick_allows_steps_for_push_hold_s_and_an_order_asks_for_them():
    """``gait.py``: at zero command with no order, the stand-still penalty (and the capture point)
    acts until a large kick; then it is off (the air-time reward on) for ``push_hold_s``; an order
    to step in place turns on the feet-phase and swing-load terms instead. The gait trigger
    (``trigger_hold_s`` 0.1 s: 5 control steps, the action's 17th entry) runs the clock without
    an order; it pays the feet-phase term only while a push allows steps, and in an episode of
    the trigger's teacher the push allowance pulls it."""
    from bruce_rl.env.gait import Gait

    base = stage("kicks")
    cfg = dataclasses.replace(base, disturbances=dataclasses.replace(base.disturbances, small_kicks=False),
                              gait=dataclasses.replace(base.gait, trigger_hold_s=0.1))
    env = LocomotionEnv.from_config(cfg)
    assert env.action_size == 17
    step = jax.jit(env.step)
    s0 = dataclasses.replace(env.reset(jax.random.PRNGKey(0)), command=jnp.zeros(3), step_order=jnp.array(False))
    a = jnp.r_[0.05 * jnp.ones(16), -1.0]    # off the nominal pose: stand_still has something to penalise; no trigger
    clock = env.layout.offset("gait_clock")

    def clock_shown(s):
        return not np.allclose(np.asarray(s.history[0, clock:clock + 2]), [0.0, -1.0], atol=1e-6)

    s, shown = s0, []
    for k in range(8):
        s = step(s, a.at[16].set(1.0 if k == 1 else -1.0))
        shown.append((clock_shown(s), float(s.metrics["gait/triggered"])))
        if k == 1:    # triggered, not pushed: the stand-still penalty stays, no feet-phase pay
            assert float(s.metrics["reward/stand_still"]) < 0 and float(s.metrics["reward/feet_phase"]) == 0.0
    assert shown == [(False, 0.0)] + [(True, 1.0)] * 5 + [(False, 0.0)] * 2
    with pytest.raises(ValueError, match="gait_clock"):
        dataclasses.replace(cfg, gait_clock=False)
    with pytest.raises(ValueError, match="trigger_hold_s"):
        Gait(trigger_hold_s=-0.1)
    quiet = step(s0, a)
    assert float(quiet.metrics["reward/stand_still"]) < 0 and float(quiet.push_timer) == 0.0
    assert float(quiet.metrics["reward/feet_phase"]) == 0.0 and float(quiet.metrics["reward/swing_load"]) == 0.0
    kicked = step(dataclasses.replace(s0, step=jnp.asarray(cfg.disturbances.kick_interval_steps - 1)), a)
    assert float(kicked.push_timer) == pytest.approx(cfg.gait.push_hold_s)
    assert float(kicked.metrics["reward/stand_still"]) == 0.0 and float(kicked.metrics["gait/pushed"]) == 1.0
    assert float(kicked.metrics["reward/feet_phase"]) == 0.0     # pushed, the clock not running
    pushed_triggered = step(dataclasses.replace(s0, step=jnp.asarray(cfg.disturbances.kick_interval_steps - 1)),
                            a.at[16].set(1.0))
    assert float(pushed_triggered.metrics["reward/feet_phase"]) > 0.0
    assert float(pushed_triggered.metrics["reward/swing_load"]) < 0.0
    later = step(kicked, a)
    assert float(later.push_timer) == pytest.approx(cfg.gait.push_hold_s - cfg.control_dt_s)
    # gait.trigger_teacher: an episode it draws has its clock run from the step after a large kick for
    # the push allowance (+ trigger_hold_s) whatever the action's entry says, and never without a push
    taught = dataclasses.replace(s0, randomized=dataclasses.replace(s0.randomized, trigger_teacher=jnp.array(True)))
    assert float(step(taught, a.at[16].set(1.0)).metrics["gait/triggered"]) == 0.0
    s = step(dataclasses.replace(taught, step=jnp.asarray(cfg.disturbances.kick_interval_steps - 1)), a)
    run = []
    for _ in range(round((cfg.gait.push_hold_s + 0.1) / cfg.control_dt_s) + 5):
        s = step(s, a)
        run.append(float(s.metrics["gait/triggered"]))
    assert all(t == 1.0 for t in run[:round(cfg.gait.push_hold_s / cfg.control_dt_s) + 4]) and run[-4:] == [0.0] * 4
    ordered = step(dataclasses.replace(s0, step_order=jnp.array(True)), a)
    assert float(ordered.metrics["reward/stand_still"]) == 0.0 and float(ordered.metrics["gait/ordered"]) == 1.0
    assert float(ordered.metrics["reward/feet_phase"]) > 0.0 and float(ordered.metrics["reward/swing_load"]) < 0.0
    # the capture point (CoM over the feet's midpoint) pays only while standing
    assert float(quiet.metrics["reward/capture_point"]) > 0.0
    assert float(kicked.metrics["reward/capture_point"]) == float(ordered.metrics["reward/capture_point"]) == 0.0



def test_random_floors_are_drawn_in_range_in_their_share_and_leave_the_papers_draws_alone(rough):
    """The terrain stage puts half its episodes on a random foot-floor contact; every drawn
    parameter lies in its configured range, the share is binomial, and turning floors off (the
    paper) leaves every other draw of the same key unchanged."""
    r = rough.cfg.randomization
    assert r.floor_probability == 0.5
    n = 512
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    rnd = jax.vmap(rough.randomize)(keys)
    custom = np.asarray(rnd.floor_custom)
    assert abs(custom.mean() - 0.5) < 4 * np.sqrt(0.25 / n)
    f, sr, si = (np.asarray(x)[custom] for x in (rnd.floor_friction, rnd.floor_solref, rnd.floor_solimp))
    for values, (lo, hi) in ((f[:, 0], r.floor_friction), (f[:, 1], r.floor_torsional), (f[:, 2], r.floor_rolling),
                             (sr[:, 0], r.floor_timeconst_s), (sr[:, 1], r.floor_dampratio),
                             (si[:, 0], r.floor_d0), (si[:, 2], r.floor_width_m)):
        assert values.min() >= lo - 1e-7 and values.max() <= hi + 1e-7
        assert values.max() - values.min() > 0.8 * (hi - lo)      # the whole range is used
    np.testing.assert_allclose(si[:, [1, 3, 4]], np.tile([0.95, 0.5, 2.0], (len(si), 1)))
    paper = LocomotionEnv(rough.bm, dataclasses.replace(
        rough.cfg, randomization=dataclasses.replace(r, floor_probability=0.0)))
    plain = jax.vmap(paper.randomize)(keys)
    assert not np.asarray(plain.floor_custom).any()
    for name in ("body_mass", "kp", "base_com", "foot_pos", "eq_solimp", "terrain_pos", "imu_offset"):
        np.testing.assert_array_equal(np.asarray(getattr(plain, name)), np.asarray(getattr(rnd, name)), err_msg=name)


def test_floor_randomisation_refuses_a_contact_mujoco_would_stiffen():
    from bruce_rl.env.config import Randomization

    with pytest.raises(ValueError, match="0.004"):
        Randomization(floor_timeconst_s=(0.002, 0.05))
    with pytest.raises(ValueError, match="floor_probability"):
        Randomization(floor_probability=1.5)


# ---------------------------------------------------------------------- start states (env.start_states)
def test_episodes_start_from_the_recovery_states_file(tmp_path):
    from bruce_rl.env.locomotion import robot
    from bruce_rl.files import UserError

    cfg = stage("kicks")
    bm = robot(cfg)
    m = bm.model
    # one hand-made state: the keyframe moving forward at 0.3 m/s, the left hip pitched by its motors
    qpos = m.key_qpos[m.key("home").id].copy()
    qvel = np.zeros(m.nv)
    qvel[m.joint("floating_base").dofadr[0]] = 0.3
    ctrl = bm.q_nom.copy()
    ctrl[m.actuator("knee_motor_l").id] += 0.2
    path = tmp_path / "starts.npz"
    np.savez(path, qpos=qpos[None], qvel=qvel[None], ctrl=ctrl[None], since_push_s=np.array([0.2]))
    env = LocomotionEnv.from_config(dataclasses.replace(cfg, start_states=str(path), start_state_probability=1.0))
    s = env.reset(jax.random.PRNGKey(3))
    np.testing.assert_allclose(np.asarray(s.physics.qvel), qvel, atol=1e-6)
    np.testing.assert_allclose(np.asarray(s.last_target), ctrl, atol=1e-6)
    # the first action is the one whose targets are the oracle's: q_nom + scale * a
    a = np.zeros(m.nu)
    a[m.actuator("knee_motor_l").id] = 0.2 / cfg.action_scale
    np.testing.assert_allclose(np.asarray(s.last_action), a, atol=1e-6)
    assert float(s.push_timer) == pytest.approx(cfg.gait.push_hold_s - 0.2)
    # its sensors are the state's: the IMU's velocimeter reads the 0.3 m/s
    assert float(env.base_velocity(s.physics.sensordata)[0]) == pytest.approx(0.3, abs=1e-3)
    # probability 0 (the paper): the keyframe at rest, whatever the file
    env0 = LocomotionEnv.from_config(cfg)
    s0 = env0.reset(jax.random.PRNGKey(3))
    assert float(np.abs(np.asarray(s0.physics.qvel)).max()) == 0.0 and float(s0.push_timer) == 0.0
    # a file of another model, or none, is refused with the fix
    np.savez(path, qpos=qpos[None, :-1], qvel=qvel[None], ctrl=ctrl[None], since_push_s=np.array([0.2]))
    with pytest.raises(UserError, match="another model"):
        LocomotionEnv.from_config(dataclasses.replace(cfg, start_states=str(path), start_state_probability=0.5))
    with pytest.raises(UserError, match="recovery-starts"):
        LocomotionEnv.from_config(dataclasses.replace(cfg, start_states=str(tmp_path / "none.npz"),
                                                      start_state_probability=0.5))
