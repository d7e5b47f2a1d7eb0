"""The left-right mirror (env/symmetry.py) against the robot's own kinematics and sensors, and the
mirror loss (training/ppo.py) as a loss: zero only for a mirror-symmetric policy, and descended."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import optax
import pytest

from bruce_rl.env import symmetry
from bruce_rl.env.observation import Layout
from bruce_rl.model import ACTUATORS, build

P = np.diag([1.0, -1.0, 1.0])   # the reflection y -> -y


@pytest.fixture(scope="module")
def robot():
    """The closed-chain robot after 0.3 s under random motor targets (a consistent, asymmetric state)."""
    bm = build()
    m = bm.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    rng = np.random.default_rng(0)
    d.ctrl[:] = bm.q_nom + rng.uniform(-0.3, 0.3, m.nu)
    for _ in range(150):
        mujoco.mj_step(m, d)
    return bm, d


def _mirrored(m, d) -> mujoco.MjData:
    """The state reflected through the sagittal plane, joint by joint: each joint takes its partner's
    angle and rate at the same sign (what the builder's mirrored axes are claimed to make true); the
    free joint's position and linear velocity are reflected, its orientation and body-frame rate too."""
    out = mujoco.MjData(m)
    for j in range(m.njnt):
        name = m.joint(j).name
        a, va = m.jnt_qposadr[j], m.jnt_dofadr[j]
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
            out.qpos[a:a + 3] = P @ d.qpos[a:a + 3]
            w, x, y, z = d.qpos[a + 3:a + 7]
            out.qpos[a + 3:a + 7] = (w, -x, y, -z)
            out.qvel[va:va + 3] = P @ d.qvel[va:va + 3]
            out.qvel[va + 3:va + 6] = -(P @ d.qvel[va + 3:va + 6])
        else:
            k = m.joint(symmetry.partner(name)).id
            out.qpos[a] = d.qpos[m.jnt_qposadr[k]]
            out.qvel[va] = d.qvel[m.jnt_dofadr[k]]
    out.ctrl[:] = d.ctrl[symmetry.motor_permutation(ACTUATORS)]
    mujoco.mj_forward(m, out)
    return out


def test_the_mirrored_joint_angles_are_the_mirrored_robot(robot):
    """Every body of the mirrored state sits at the reflection of its partner, and every closed
    chain is as closed as its partner was: a sign error on any joint (a motor's included) would
    move a body or open a loop."""
    bm, d = robot
    m = bm.model
    mujoco.mj_forward(m, d)
    e = _mirrored(m, d)
    moved = max(np.linalg.norm(e.xpos[m.body(symmetry.partner(m.body(b).name)).id] - P @ d.xpos[b])
                for b in range(1, m.nbody))
    assert moved < 1e-9
    assert np.abs(d.xpos[:, 1]).max() > 0.05           # the state is not trivially on the plane
    resid = lambda data: {m.equality(data.efc_id[i]).name: abs(data.efc_pos[i])   # noqa: E731
                          for i in range(data.nefc) if data.efc_type[i] == mujoco.mjtConstraint.mjCNSTR_EQUALITY}
    rd, re = resid(d), resid(e)
    assert rd and set(rd) == set(re)
    for name in rd:
        assert abs(re[symmetry.partner(name)] - rd[name]) < 1e-9, name
    # the nominal pose is symmetric (the mirror of q - q_nom is q' - q_nom)
    perm = symmetry.motor_permutation(ACTUATORS)
    np.testing.assert_array_equal(bm.q_nom[perm], bm.q_nom)


@pytest.mark.parametrize("layout", [Layout("xyz", True), Layout("yaw", False), Layout("xyz", True, 2)],
                         ids=["xyz+clock", "paper", "xyz+clock+products"])
def test_the_observation_of_the_mirrored_robot_is_the_mirrored_observation(robot, layout):
    """Observation frames built from the simulator's sensors for a state and for its mirror (the
    command reflected, the clock half a cycle on, a held clock held) agree with ``Mirror``."""
    bm, d = robot
    m = bm.model
    mujoco.mj_forward(m, d)
    e = _mirrored(m, d)
    sensor = lambda data, name: data.sensordata[m.sensor(name).adr[0]:][:m.sensor(name).dim[0]]  # noqa: E731
    motors = lambda data: np.array([sensor(data, f"{a}_pos")[0] for a in ACTUATORS])           # noqa: E731
    mirror = symmetry.Mirror(layout, history=2, actuators=ACTUATORS)
    last = np.linspace(-0.5, 0.7, 16)
    # (a command below the clock's threshold holds the clock too)
    for command, phase, phase_m in [((0.2, 0.05, 0.3), 1.0, 1.0 + np.pi), ((0.0, 0.0, 0.0), np.pi, np.pi),
                                    ((0.03, 0.01, -0.02), np.pi, np.pi)]:
        frame = lambda data, c, a, ph: layout.frame(sensor(data, "imu_gyro"), sensor(data, "imu_quat"),  # noqa: E731
                                                    np.asarray(c), motors(data), bm.q_nom, a, np, ph)
        c_m = (command[0], -command[1], -command[2])
        o = np.concatenate([frame(d, command, last, phase), frame(d, command, 0 * last, phase)])
        o_m = np.concatenate([frame(e, c_m, last[mirror.perm], phase_m), frame(e, c_m, 0 * last, phase_m)])
        np.testing.assert_allclose(mirror.observation(o), o_m, atol=1e-9)
        np.testing.assert_allclose(mirror.observation(mirror.observation(o)), o, atol=1e-12)


def adam_minimise(loss, params, learning_rate: float, steps: int):
    """``params`` after ``steps`` Adam steps on the scalar ``loss(params)``."""
    opt = optax.adam(learning_rate)

    @jax.jit
    def step(p, s):
        updates, s = opt.update(jax.grad(loss)(p), s)
        return optax.apply_updates(p, updates), s

    p, s = params, opt.init(params)
    for _ in range(steps):
        p, s = step(p, s)
    return p


def test_the_mirror_loss_is_its_formula_and_training_on_it_makes_the_policy_symmetric():
    from bruce_rl.training.config import PPOConfig
    from bruce_rl.training.ppo import fresh_policy_tree, make_networks, symmetry_loss

    layout = Layout("xyz", True)
    mirror = symmetry.Mirror(layout, history=3, actuators=ACTUATORS)
    net = make_networks(PPOConfig(policy_hidden=(32, 32), value_hidden=(8,)), 3 * layout.size, 4, 16)
    tree = fresh_policy_tree(net, 3 * layout.size, 4)   # its normaliser: mean 0, std 1
    norm = tree["normalizer"]
    # every layer scaled up: a random policy far from symmetric (mean actions of order 1)
    params = jax.tree_util.tree_map(lambda x: 2.5 * x, tree["policy"])
    obs = jax.random.normal(jax.random.PRNGKey(1), (256, 3 * layout.size))
    loss = jax.jit(lambda p: symmetry_loss(net, p, norm, obs, mirror))

    def mean(o, p):
        return net.policy_network.apply(norm, p, {"state": o})[0]

    first = float(loss(params))
    by_hand = np.mean((np.asarray(mean(obs, params)) - np.asarray(mean(mirror.observation(obs, jnp), params))[:, mirror.perm]) ** 2)
    assert first > 1e-4 and first == pytest.approx(float(by_hand), rel=1e-5)
    p = adam_minimise(loss, params, 1e-3, 300)
    assert float(loss(p)) < 0.05 * first
    # ... and on observations it never saw
    fresh = jax.random.normal(jax.random.PRNGKey(2), (256, 3 * layout.size))
    assert float(symmetry_loss(net, p, norm, fresh, mirror)) < 0.2 * float(symmetry_loss(net, params, norm, fresh, mirror))
