"""``bruce-rl bench balance``: how hard a stage's disturbances are, and what limits a policy there.

Survival of simple controllers under one stage's full disturbances (randomisation, latency,
noise, kicks), in MuJoCo C, every controller on the same episodes (same seeds):

* ``zero``: the zero action, the servos holding the nominal pose;
* ``zero+noise(s)``: the same with i.i.d. Gaussian actions of std ``s`` (action units), what the
  training policy's exploration adds at ``ppo.init_noise_std = s``;
* ``capture-point(k)``: ankle feedback ``a = k (xi_x - p_x)`` on the instantaneous capture point
  ``xi = p_com + v_com / omega_0`` from the simulator's true CoM state. Not deployable (no real
  sensor gives it) and not tuned beyond a gain sweep: a reference for what an ankle strategy
  reaches when the state is known, against the policy, which sees only the paper's observation;
* ``policy``: a trained policy (``--policy DIR``), deterministic.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np


def run(stage: str = "kicks", episodes: int = 64, seconds: float = 10.0, noise: tuple[float, ...] = (0.01, 0.03),
        gains: tuple[float, ...] = (5.0, 10.0, 20.0), policy_dir: str | None = None, seed: int = 0,
        progress: Callable[[str], None] = print) -> dict:
    import jax
    import jax.numpy as jnp

    from bruce_rl.env.config import stage as stage_config
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.model import ACTUATORS, BuildOptions, build

    base = stage_config(stage)
    steps = int(round(seconds / base.control_dt_s))
    cfg = dataclasses.replace(base, episode_steps=steps + 1)  # no timeout inside the window
    env = LocomotionEnv(build(BuildOptions(terrain=cfg.terrain)), cfg, engine="mujoco")
    reset, step = env.batched
    ankles = jnp.asarray([ACTUATORS.index(f"ankle_motor_{s}") for s in "rl"])
    zeros = jnp.zeros((episodes, env.action_size))

    def capture_point(k):
        def act(state, key):
            com, vel, height, support = jax.vmap(env.balance_state)(state.physics.sensordata)
            xi = com[:, 0] + vel[:, 0] / jnp.sqrt(9.81 / height)
            return zeros.at[:, ankles].set((k * (xi - support[:, 0]))[:, None])
        return act

    controllers: dict[str, Callable] = {"zero": lambda state, key: zeros}
    for s in noise:
        controllers[f"zero+noise({s:g})"] = lambda state, key, s=s: s * jax.random.normal(key, zeros.shape)
    for k in gains:
        controllers[f"capture-point({k:g})"] = capture_point(k)
    if policy_dir is not None:
        from bruce_rl.training.checkpoint import load_policy
        from bruce_rl.training.ppo import deterministic_policy

        network, params, meta = load_policy(policy_dir)
        if meta["observation_size"] != env.observation_size:
            raise ValueError(f"{policy_dir} takes observations of size {meta['observation_size']}, this stage's "
                             f"environment gives {env.observation_size}: evaluate it on the configuration it was trained on")
        pol = deterministic_policy(network, params)
        controllers["policy"] = lambda state, key: pol(state.obs)

    progress(f"stage {stage}: {episodes} episodes x {seconds:g} s per controller, MuJoCo C")
    rows = []
    for name, ctl in controllers.items():
        act = jax.jit(ctl)
        state = reset(jax.random.split(jax.random.PRNGKey(seed), episodes))
        key = jax.random.PRNGKey(seed + 1)
        fell_at = np.full(episodes, -1)
        t0 = time.time()
        for i in range(steps):
            key, k = jax.random.split(key)
            state = step(state, act(state, k))
            fell = np.asarray(state.metrics["fell"]) > 0
            fell_at[(fell_at < 0) & fell] = i + 1
        ok = fell_at < 0
        row = {"controller": name, "survival": float(ok.mean()), "falls": int((~ok).sum()),
               "mean_time_to_fall_s": float(fell_at[~ok].mean() * cfg.control_dt_s) if (~ok).any() else None,
               "wall_s": time.time() - t0}
        rows.append(row)
        ttf = "-" if row["mean_time_to_fall_s"] is None else f"{row['mean_time_to_fall_s']:.1f} s"
        progress(f"  {name:<22} survival {row['survival']:6.1%}   mean time to fall {ttf:>7}   ({row['wall_s']:.0f} s wall)")
    return {"stage": stage, "episodes": episodes, "seconds": seconds, "seed": seed, "rows": rows}
