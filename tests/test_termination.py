"""One fall test (``env/termination.py``): the environment, the simulated robot and the model-based
baseline's loops judge the same states alike, at the same limits; and the shared sampling rules
(kicks, randomisation) keep their ranges."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from bruce_rl.control import closed_loop
from bruce_rl.deploy.robot import SimRobot
from bruce_rl.env import kicks, randomization, termination
from bruce_rl.env.config import Disturbances, EnvConfig, Randomization
from bruce_rl.env.locomotion import PRIVILEGED_SIZE, LocomotionEnv
from bruce_rl.evaluation.scenarios import training_kicks

DEFAULT = termination.Limits.of(EnvConfig())
# (roll of the base, rad; limits; fallen?) on the standing keyframe (base at 0.377 m)
CASES = [
    (0.0, DEFAULT, False),
    (0.0, DEFAULT._replace(min_base_height_m=0.4), True),      # too low for these limits
    (0.8, DEFAULT, False),
    (1.2, DEFAULT, True),                                       # past 1 rad
    (0.8, DEFAULT._replace(max_tilt_rad=0.7), True),
]


def _rolled(model, data, roll):
    mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
    data.qpos[3:7] = [np.cos(roll / 2), np.sin(roll / 2), 0.0, 0.0]
    mujoco.mj_forward(model, data)


def test_the_default_limits_are_the_environments():
    assert termination.DEFAULT == DEFAULT == (EnvConfig().min_base_height_m, EnvConfig().max_tilt_rad)


@pytest.mark.parametrize("roll,limits,expected", CASES)
def test_env_simrobot_and_mpc_loop_judge_a_state_alike(roll, limits, expected):
    cfg = dataclasses.replace(EnvConfig(), min_base_height_m=limits.min_base_height_m, max_tilt_rad=limits.max_tilt_rad)
    # the simulated robot
    robot = SimRobot(randomization=None, limits=limits)
    _rolled(robot.model, robot.data, roll)
    assert robot.fell() is expected
    # the environment's termination stage, on the same sensors
    env = LocomotionEnv.from_config(cfg)
    s = env.reset(jax.random.PRNGKey(0))
    physics = dataclasses.replace(s.physics, qpos=jnp.asarray(robot.data.qpos, jnp.float32),
                                  sensordata=jnp.asarray(robot.data.sensordata, jnp.float32))
    end = env._terminate(physics, jnp.asarray(1))
    assert bool(end.failed) is expected and bool(end.done) is expected
    # the model-based controller's loop: one physics step from that state
    model, data = closed_loop.make_sim()
    _rolled(model, data, roll)
    res = closed_loop.run(0.002, limits=limits, model=model, data=data, progress=False)
    assert (res.fell_at is not None) is expected


def test_the_evaluations_mpc_runs_use_the_policys_limits():
    from bruce_rl.evaluation import rollout
    from bruce_rl.evaluation.scenarios import Job

    job = Job("push", "push/none", 0, 0.06)
    up, = rollout.run_mpc([job], 1.0, EnvConfig(), progress=lambda _m: None)
    low, = rollout.run_mpc([job], 1.0, dataclasses.replace(EnvConfig(), min_base_height_m=0.4), progress=lambda _m: None)
    assert up.fell_at is None and low.fell_at == pytest.approx(0.02)


def test_a_non_finite_simulation_has_fallen():
    robot = SimRobot(randomization=None)
    assert not robot.fell()
    robot.data.qpos[7] = np.nan
    assert robot.fell()


def test_kicks_follow_their_interval_and_range():
    dist = Disturbances()
    pushes = training_kicks(dist, 2.0, 0.02, seed=0)
    large, small = kicks.kinds(dist)
    expected = [k for kick in (large, small) for k in range(1, 101) if kicks.due(kick, k)]
    assert [round(t / 0.02) for t, _, _ in pushes] == expected == list(range(50, 101, 50)) + list(range(10, 101, 10))
    speeds = np.hypot([p[1] for p in pushes], [p[2] for p in pushes])
    lo, hi = np.repeat([large.speed_mps, small.speed_mps], [2, 10], axis=0).T
    assert np.all((speeds >= lo) & (speeds <= hi))
    off = dataclasses.replace(dist, kicks=False)
    assert [round(t / 0.02) for t, _, _ in training_kicks(off, 2.0, 0.02, seed=0)] == list(range(10, 101, 10))


def test_mass_and_gain_draws_in_range_on_numpy():
    r = Randomization()
    rng = np.random.default_rng(0)
    mass0, kp0 = np.array([1.0, 2.0, 0.5]), np.array([65.0, 21.0])
    mass, kp = randomization.masses_and_gains(r, mass0, kp0, rng.uniform, np)
    assert np.all((mass >= mass0 * r.mass_scale[0]) & (mass <= mass0 * r.mass_scale[1]))
    rel = kp / kp0 - 1.0
    assert np.all(np.abs(rel) <= max(map(abs, r.kp_offset)) / r.kp_reference + 1e-12)


def test_privileged_size_from_its_parts():
    # base lin/ang vel, gravity, height; q, qvel, torque; contact, foot z, phase sin/cos; command,
    # last action; base mass, kp; base com; delay, backlash, time constant, terrain; push allowance, step
    # order; the tracked (low-passed) velocity
    assert PRIVILEGED_SIZE == 3 + 3 + 3 + 1 + 16 * 3 + 2 * 4 + 3 + 16 + 1 + 16 + 3 + 4 + 2 + 3
