"""Engine parity through the whole environment, MuJoCo C vs MJX: one action sequence over 1 s,
and the evaluation's surfaces (a per-environment floor) on both engines. Both tests share one
compiled batched step per engine (``LocomotionEnv.batched``, batch of 2)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from bruce_rl.env.config import paper_stage
from bruce_rl.env.locomotion import LocomotionEnv
from bruce_rl.evaluation import surfaces
from bruce_rl.model import build

# both tests share the compiled MJX step: one xdist worker runs them
pytestmark = pytest.mark.xdist_group("mjx-env")

B, STEPS = 2, 50  # 50 control steps of 20 ms


@pytest.fixture(scope="module")
def envs():
    bm = build()
    return {name: LocomotionEnv(bm, paper_stage("stand"), engine=name) for name in ("mujoco", "mjx")}


def test_same_actions_give_close_trajectories_on_mujoco_and_mjx(envs):
    actions = jnp.asarray(0.1 * np.sin(np.linspace(0, 4 * np.pi, STEPS))[:, None, None]
                          * np.random.default_rng(0).uniform(-1, 1, (1, B, 16)), jnp.float32)
    base, tilt = {}, {}
    for name, env in envs.items():
        reset, step = env.batched
        s = reset(jax.random.split(jax.random.PRNGKey(0), B))   # same draws: same randomisation
        pos, grav = [], []
        for a in actions:
            s = step(s, a)
            assert not bool(s.done.any()), f"{name}: an episode ended"
            pos.append(np.asarray(s.privileged[:, :3]))            # base velocity (m/s) ...
            grav.append(np.asarray(s.privileged[:, 6:9]))           # ... and true gravity direction
        base[name], tilt[name] = np.array(pos), np.array(grav)
    v_gap = np.abs(base["mujoco"] - base["mjx"]).max()
    g_gap = np.abs(tilt["mujoco"] - tilt["mjx"]).max()
    print(f"engine gap over 1 s: base velocity {v_gap:.2e} m/s, gravity direction {g_gap:.2e}")
    assert v_gap < 0.05 and g_gap < 0.02
    # a gap is accepted only against motion well beyond it: the actions move and tilt the robot
    v_range = np.abs(base["mujoco"]).max()
    g_range = np.abs(tilt["mujoco"] - tilt["mujoco"][:1]).max()
    print(f"motion over 1 s: base velocity up to {v_range:.2e} m/s, gravity direction change {g_range:.2e}")
    assert v_range > 20 * v_gap and g_range > 20 * g_gap


def _settled_height_plain_mujoco(bm, surface, seconds: float) -> float:
    """The nominal robot holding its pose on ``surface`` in a plain MjData loop (no environment)."""
    m = bm.model.__copy__()
    surfaces.apply(m, surface)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    d.ctrl[:] = bm.q_nom
    for _ in range(int(round(seconds / m.opt.timestep))):
        mujoco.mj_step(m, d)
    return float(d.sensor("base_pos").data[2])


def test_surfaces_reach_the_contact_on_both_engines(envs):
    """Environment 0 stands on the training floor, environment 1 on foam: the foam lets the feet
    sink (its contact is softer and wider), on MuJoCo C and on MJX alike, by what a plain MuJoCo
    loop with the surface set on the model gives. Half a second: the foam's 4.7 mm are reached
    within 0.3 s (plain MuJoCo: 4.6 / 4.7 / 4.6 mm at 0.3 / 0.5 / 1 s), and MJX's steps on the
    CPU are this test's cost."""
    seconds = 0.5
    heights = {}
    for name, env in envs.items():
        _, step = env.batched
        nominal = env.nominal_randomization()
        foam = env.with_floor(nominal, surfaces.FOAM.friction, surfaces.FOAM.solref, surfaces.FOAM.solimp)
        robots = jax.tree_util.tree_map(lambda *x: jnp.stack(x), nominal, foam)
        s = jax.vmap(env.start)(jax.random.split(jax.random.PRNGKey(0), B), robots, jnp.zeros((B, 3)))
        for _ in range(int(round(seconds / env.cfg.control_dt_s))):
            s = step(s, jnp.zeros((B, env.action_size)))
        assert not bool(s.done.any()), name
        heights[name] = np.asarray(jax.vmap(lambda sd: env.sensor(sd, "base_pos")[2])(s.physics.sensordata))
    bm = envs["mujoco"].bm
    plain = np.array([_settled_height_plain_mujoco(bm, sf, seconds) for sf in (surfaces.TRAINING, surfaces.FOAM)])
    print(f"base height after {seconds} s, training floor / foam: plain {plain}, "
          + ", ".join(f"{k} {v}" for k, v in heights.items()))
    assert plain[0] - plain[1] > 0.003                       # foam sinks by millimetres (docs: 4.7 mm)
    for name, h in heights.items():
        np.testing.assert_allclose(h, plain, atol=5e-4, err_msg=name)
