"""The locomotion environment on the MuJoCo C engine: shapes, randomisation, determinism, resets."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bruce_rl.env.config import EnvConfig
from bruce_rl.env.locomotion import LocomotionEnv
from bruce_rl.model import build

B = 6


@pytest.fixture(scope="module")
def env():
    return LocomotionEnv(build(), EnvConfig())


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def _rollout(fns, seed, n=30):
    reset, step = fns
    s = reset(jax.random.split(jax.random.PRNGKey(seed), B))
    out = []
    for _ in range(n):
        s = step(s, jnp.zeros((B, 16)))
        out.append(np.asarray(s.physics.qpos))
    return s, np.array(out)


def test_shapes_and_rewards(env, fns):
    s, q = _rollout(fns, 0)
    assert s.obs.shape == (B, env.observation_size) == (B, 5 * 39)
    assert np.all(np.isfinite(np.asarray(s.reward)))
    for k, v in s.metrics.items():
        assert np.all(np.isfinite(np.asarray(v))), k
    # penalties are penalties: every penalty term's contribution is <= 0
    for term in ("lin_vel_z", "ang_vel_xy", "orientation", "torques", "action_rate", "foot_slip", "stand_still"):
        assert float(np.asarray(s.metrics[f"reward/{term}"]).max()) <= 0.0, term
    # the paper's tracking (reward_shape.tracking_filter_s 0): the velocity the sensors read now
    sd = np.asarray(s.physics.sensordata).T
    now = np.concatenate([env.sensor(sd, "imu_linvel")[:2], env.sensor(sd, "imu_gyro")[2:]]).T
    np.testing.assert_allclose(np.asarray(s.tracked), now, atol=1e-6)
    err = np.sum((np.asarray(s.command)[:, :2] - now[:, :2]) ** 2, axis=1)
    sigma, scale = env.cfg.reward_shape.tracking_sigma, env.cfg.reward_scales.tracking_lin_vel
    np.testing.assert_allclose(np.asarray(s.metrics["reward/tracking_lin_vel"]), scale * np.exp(-err / (2 * sigma**2)),
                               rtol=1e-5)


def test_same_seed_same_trajectory_and_new_seed_differs(fns):
    _, q1 = _rollout(fns, 3, n=10)
    _, q2 = _rollout(fns, 3, n=10)
    _, q3 = _rollout(fns, 4, n=10)
    np.testing.assert_array_equal(q1, q2)
    assert np.abs(q1 - q3).max() > 1e-4


def test_randomization_in_range_and_resampled_per_episode(env):
    cfg = env.cfg.randomization
    draws = [env.randomize(jax.random.PRNGKey(i)) for i in range(20)]
    scale = np.array([np.asarray(d.body_mass) / np.asarray(env.body_mass0).clip(1e-12) for d in draws])
    real = np.asarray(env.body_mass0) > 0
    assert scale[:, real].min() >= cfg.mass_scale[0] - 1e-6 and scale[:, real].max() <= cfg.mass_scale[1] + 1e-6
    # the offset in units of the legs' kp 65: legs +-20 exactly, arms (kp 21.1) +-20 x 21.1 / 65
    kp_off = np.array([(np.asarray(d.kp) - np.asarray(env.kp0)) * 65.0 / np.asarray(env.kp0) for d in draws])
    assert kp_off.min() >= cfg.kp_offset[0] - 1e-3 and kp_off.max() <= cfg.kp_offset[1] + 1e-3
    legs = np.asarray(env.kp0) == 65.0
    assert np.abs(np.array([np.asarray(d.kp) - 65.0 for d in draws])[:, legs]).max() > 15.0  # the range is used
    com = np.array([np.asarray(d.base_com) - np.asarray(env.base_com0) for d in draws])
    assert np.abs(com).max() <= cfg.com_offset_m + 1e-7
    delays = {int(d.action_delay) for d in draws}
    assert delays <= {0, 1, 2} and len(delays) > 1
    assert len({float(d.body_mass[1]) for d in draws}) == 20  # a new draw every episode


def test_a_diverged_env_is_reset_and_counted(env, fns):
    reset, step = fns
    s = reset(jax.random.split(jax.random.PRNGKey(1), B))
    s = step(s, jnp.zeros((B, 16)))
    phys = s.physics
    bad = type(phys)(phys.qpos, phys.qvel.at[2].set(jnp.nan), phys.act, phys.qacc_warmstart, phys.time,
                     phys.sensordata, phys.diverged)
    s = step(type(s)(**{**s.__dict__, "physics": bad}), jnp.zeros((B, 16)))
    done = np.asarray(s.done)
    assert done[2] and not done[[0, 1, 3, 4, 5]].any()
    assert np.asarray(s.metrics["diverged"]).tolist() == [0, 0, 1, 0, 0, 0]
    assert np.all(np.isfinite(np.asarray(s.physics.qpos)))
    assert int(np.asarray(s.step)[2]) == 0  # a fresh episode


def test_bench_env_reports_both_rates():
    from bruce_rl.benchmarks import env as env_bench

    r = env_bench.run(envs=4, steps=5, repeats=1, progress=lambda _: None)
    assert r["env_control_steps_per_s"] > 0 and r["bare_control_steps_per_s"] > 0
    assert 0 < r["ratio"] < 5


def test_curriculum_stages():
    from bruce_rl.env.config import STAGES, stage

    cfgs = {s: stage(s) for s in STAGES}
    assert not cfgs["stand"].disturbances.kicks and not cfgs["stand"].disturbances.small_kicks
    # ours: the kicks stage has the large kicks too, at a third of the paper's rate
    assert cfgs["kicks"].disturbances.small_kicks and cfgs["kicks"].disturbances.kicks
    assert cfgs["kicks"].disturbances.kick_interval_steps == 150 and cfgs["terrain"].disturbances.kick_interval_steps == 50
    assert cfgs["terrain"].disturbances.kicks and cfgs["terrain"].terrain == cfgs["walk"].terrain == "rough"
    assert cfgs["stand"].commands.zero_probability == 1.0 and cfgs["walk"].commands.zero_probability < 1.0
    # stepping in place is ordered in every stage; no stage's policy can do without the clock
    assert all(c.commands.step_probability > 0 for c in cfgs.values())
    assert all(c.gait_clock and c.gait.push_hold_s > 0 and c.reward_scales.swing_load > 0 for c in cfgs.values())
    with pytest.raises(ValueError, match="unknown stage"):
        stage("run")


def test_a_randomisation_scale_draws_the_robot_that_share_of_the_way_from_the_nominal_one(env):
    """The randomisation curriculum's robots: at 0 the nominal robot without action delay, at 0.5
    every continuous draw halfway between the nominal value and the full draw of the same key, the
    backlash and the delay from the lower half of their ranges; at 0 the observation carries no noise."""
    nominal = {"body_mass": env.body_mass0, "kp": env.kp0, "base_com": env.base_com0, "foot_pos": env.foot_pos0,
               "imu_tilt": np.zeros(3), "imu_offset": np.zeros(3), "timeconst_scale": 1.0, "backlash_deg": 0.0}
    for i in range(4):
        key = jax.random.PRNGKey(100 + i)
        full, half, zero = (env.randomize(key, s) for s in (1.0, 0.5, 0.0))
        assert int(zero.action_delay) == 0
        assert float(zero.noise_scale) == 0.0 and float(half.noise_scale) == 0.5 and float(full.noise_scale) == 1.0
        for name, value in nominal.items():
            np.testing.assert_allclose(np.asarray(getattr(zero, name)), value, atol=1e-7, err_msg=name)
            if name != "backlash_deg":
                np.testing.assert_allclose(np.asarray(getattr(half, name)),
                                           (np.asarray(value) + np.asarray(getattr(full, name))) / 2,
                                           rtol=1e-6, atol=1e-7, err_msg=name)
        np.testing.assert_array_equal(np.asarray(zero.eq_solimp), np.asarray(env.solimp_table[0]))
    hi = env.cfg.randomization.backlash_deg[1]
    half_play = [float(env.randomize(jax.random.PRNGKey(i), 0.5).backlash_deg) for i in range(40)]
    assert max(half_play) <= 0.5 * hi + 1e-6 and len(set(half_play)) > 2
    # Uniform{0, 1, 2} steps at 1, its lower half {0, 1} at 0.5
    assert {int(env.randomize(jax.random.PRNGKey(i), 0.5).action_delay) for i in range(40)} == {0, 1}
    # no observation noise at 0: two nominal robots at rest read exactly alike, at 1 they do not
    cmd = jnp.zeros(3)
    obs = {s: [np.asarray(env.start(jax.random.PRNGKey(7 + j), env.randomize(jax.random.PRNGKey(j), s), cmd).obs)
               for j in range(2)] for s in (0.0, 1.0)}
    np.testing.assert_array_equal(obs[0.0][0], obs[0.0][1])
    assert np.abs(obs[1.0][0] - obs[1.0][1]).max() > 1e-3
    # a new episode keeps the scale it was reset with
    assert float(env.reset(jax.random.PRNGKey(0), randomization_scale=0.3).randomization_scale) == np.float32(0.3)


def test_backlash_and_constraint_stiffness_are_randomized(env):
    draws = [env.randomize(jax.random.PRNGKey(i)) for i in range(12)]
    widths = {round(float(d.eq_solimp[0, 2]), 6) for d in draws}
    assert len(widths) > 2  # different deadbands across episodes
    assert env.solimp_table.shape == (11, env.model.neq, 5)
    rigid = np.asarray(env.solimp_table[0])
    assert np.allclose(rigid[:, 0], rigid[:, 1])  # 0 deg: no deadband (d0 = d_width)
    tc = np.array([float(d.eq_solref[0, 0]) for d in draws]) / float(env.fields0.eq_solref[0, 0])
    lo, hi = env.cfg.randomization.constraint_timeconst_scale
    assert tc.min() >= lo - 1e-6 and tc.max() <= hi + 1e-6


def test_a_rods_drawn_deadband_has_the_built_models_constraint_parameters():
    """A drawn backlash is the robot built with that backlash: solimp and solref both (a rod's
    deadband is damped more than a rigid constraint), the time constant scaled by the draw."""
    import dataclasses

    from bruce_rl.model import BuildOptions

    cfg = EnvConfig()
    rod_env = LocomotionEnv.from_config(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, four_bar="rod",
                                                                                          five_bar="rod")))
    draw = next(d for d in (rod_env.randomize(jax.random.PRNGKey(i)) for i in range(20))
                if float(d.backlash_deg) > 0.0)
    deg = float(draw.backlash_deg)
    model = build(BuildOptions(four_bar="rod", five_bar="rod",
                               backlash_deg=dict.fromkeys(("differential", "five_bar", "four_bar"), deg))).model
    expected = model.eq_solref.copy()
    expected[:, 0] *= float(draw.timeconst_scale)
    np.testing.assert_allclose(np.asarray(draw.eq_solref), expected, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(draw.eq_solimp), model.eq_solimp, rtol=1e-5)
    assert np.asarray(draw.eq_solref)[:, 1].max() > 1.0  # the linkages' overdamped deadbands


def test_bench_balance_capture_point_feedback_stabilises_with_its_sign_and_topples_against_it():
    """The reference ankle feedback acts on the true capture point: the right sign keeps the robot
    up, the opposite sign (leaning into every deviation) throws it over."""
    from bruce_rl.benchmarks import balance

    r = balance.run(stage="stand", episodes=4, seconds=2.0, noise=(), gains=(5.0, -100.0), fit_frames=(1, 2),
                    fit_seconds=1.0, progress=lambda _: None)
    surv = {row["controller"]: row["survival"] for row in r["rows"]}
    assert surv["zero"] == 1.0 and surv["capture-point(5)"] == 1.0
    assert surv["capture-point(-100)"] == 0.0
    r2 = {row["controller"]: row["r2"] for row in r["rows"] if "r2" in row}
    # least squares on the same samples: two frames hold every regressor of one, so fit at least as well
    assert r2["linear fit(2)"] >= r2["linear fit(1)"] - 1e-9 and r2["linear fit(1)"] > 0.0


def test_balance_state_is_the_com_and_the_feet_midpoint(env):
    import mujoco

    m, d = env.model, mujoco.MjData(env.model)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    d.qvel[:] = np.random.default_rng(1).normal(0.0, 0.2, m.nv)
    mujoco.mj_forward(m, d)
    com, vel, height, support = (np.asarray(x) for x in env.balance_state(jnp.asarray(d.sensordata)))
    base = m.body("base_link").id
    np.testing.assert_allclose(com, d.subtree_com[base][:2], atol=1e-6)
    feet = np.array([d.site(f"foot_{s}").xpos for s in "rl"])
    np.testing.assert_allclose(support, feet[:, :2].mean(0), atol=1e-6)
    assert height == pytest.approx(d.subtree_com[base][2] - feet[:, 2].mean(), abs=1e-6)
    # CoM velocity: the bodies' mass-weighted linear velocities (mj_objectVelocity at their CoMs)
    v = np.zeros(3)
    for b in range(1, m.nbody):
        res = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b, res, 0)  # at the body's CoM
        v += m.body_mass[b] * res[3:]
    np.testing.assert_allclose(vel, (v / m.body_mass[1:].sum())[:2], atol=1e-5)
