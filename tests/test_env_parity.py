"""Engine parity through the whole environment: one action sequence, 1 s, MuJoCo C vs MJX."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from bruce_rl.env.config import stage
from bruce_rl.env.locomotion import LocomotionEnv
from bruce_rl.model import build

B, STEPS = 2, 50  # 50 control steps of 20 ms


def test_same_actions_give_close_trajectories_on_mujoco_and_mjx():
    bm = build()
    actions = jnp.asarray(0.1 * np.sin(np.linspace(0, 4 * np.pi, STEPS))[:, None, None]
                          * np.random.default_rng(0).uniform(-1, 1, (1, B, 16)), jnp.float32)
    base, tilt = {}, {}
    for name in ("mujoco", "mjx"):
        env = LocomotionEnv(bm, stage("stand"), engine=name)
        reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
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
