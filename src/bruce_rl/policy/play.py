"""``bruce-rl play``: run a policy (zero, random or a trained one) in the environment and return its
trajectory, for the viewer or an MP4 (bruce_rl/render.py)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from bruce_rl.files import UserError

POLICIES = ("zero", "random")


def rollout_qpos(policy: str | Path, seconds: float, stage: str | None = None, engine: str = "mujoco",
                 seed: int = 0, progress: Callable[[str], None] = print, env=None) -> tuple[np.ndarray, dict]:
    """qpos of one environment at every control step, and a summary (steps, falls, reward).

    ``policy``: ``zero`` (servos hold the nominal pose), ``random``, or a trained policy folder
    (``policy.json`` + ``policy.msgpack``; its stage is the default ``stage``). ``env``: an
    environment to use instead of building one (its configuration then wins).
    """
    import jax
    import jax.numpy as jnp

    from bruce_rl.env.config import stage as stage_config
    from bruce_rl.env.locomotion import LocomotionEnv

    act = None
    if str(policy) not in POLICIES:
        path = Path(policy)
        if not (path / "policy.json").is_file() and not path.with_suffix(".json").is_file():
            raise UserError(f"--policy must be one of {', '.join(POLICIES)} or a trained policy folder "
                            f"(with policy.json), got {policy!r}")
        from bruce_rl.policy import load

        trained = load(path)
        act, cfg = trained.act, trained.env_config
        if stage is not None:
            cfg = with_stage_disturbances(cfg, stage)
        stage = stage or trained.meta["stage"]
    else:
        stage = stage or "stand"
        cfg = stage_config(stage)
    if env is None:
        env = LocomotionEnv.from_config(cfg, engine=engine)
    cfg = env.cfg
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    key = jax.random.PRNGKey(seed)
    state = reset(key[None])
    steps = int(round(seconds / cfg.control_dt_s))
    frames, falls, total = [], 0, 0.0
    for i in range(steps):
        key, k = jax.random.split(key)
        if act is not None:
            action = act(state.obs)
        elif policy == "zero":
            action = jnp.zeros((1, env.action_size))
        else:
            action = jax.random.uniform(k, (1, env.action_size), minval=-1.0, maxval=1.0)
        state = step(state, action)
        falls += int(state.metrics["fell"][0] > 0)
        total += float(state.reward[0])
        frames.append(np.asarray(state.physics.qpos[0], dtype=np.float64))
        if (i + 1) % 50 == 0:
            progress(f"  {i + 1}/{steps} control steps")
    return np.array(frames), {"steps": steps, "falls": falls, "return": total, "stage": stage,
                              "policy": str(policy), "model": env.model}


def with_stage_disturbances(cfg, stage: str):
    """``cfg`` (a policy's environment) under another stage's disturbances and floor: which kicks
    are on, and the terrain. Everything else (observation, actions, commands, rewards, noise,
    randomisation, the kicks' sizes) stays the policy's own."""
    import dataclasses

    from bruce_rl.env.config import stage as stage_config

    other = stage_config(stage)
    kicks = dataclasses.replace(cfg.disturbances, kicks=other.disturbances.kicks,
                                small_kicks=other.disturbances.small_kicks)
    return dataclasses.replace(cfg, disturbances=kicks, terrain=other.terrain)
