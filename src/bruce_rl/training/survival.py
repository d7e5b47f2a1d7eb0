"""Survival of a policy over full episodes, in MuJoCo C: the training goal's measurement.

Every episode starts at once in its own environment (new randomisation each) and runs
``episode_steps`` control steps; it fails if it falls (or its simulation diverges) before the end.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from bruce_rl.env.locomotion import LocomotionEnv


def survival(env: LocomotionEnv, policy: Callable | None, episodes: int = 100, seed: int = 1234,
             progress: Callable[[str], None] | None = None, record_steps: int = 0) -> dict:
    """``policy``: batched ``obs -> action`` (None: the zero action, the servos holding the nominal pose).

    ``record_steps``: also return the first environment's qpos over that many control steps
    (``"frames"``), for a video of the same rollout.
    """
    cfg = env.cfg
    reset, step = env.batched
    act = jax.jit(policy) if policy is not None else (lambda obs: jnp.zeros((obs.shape[0], env.action_size)))
    s = reset(jax.random.split(jax.random.PRNGKey(seed), episodes))
    fell_at = np.full(episodes, -1)
    t0 = time.time()
    frames = []
    for i in range(cfg.episode_steps):
        s = step(s, act(s.obs))
        if i < record_steps:
            frames.append(np.asarray(s.physics.qpos[0], dtype=np.float64))
        fell = np.asarray(s.metrics["fell"]) > 0
        fell_at[(fell_at < 0) & fell] = i + 1
        if progress and (i + 1) % 250 == 0:
            progress(f"    eval {i + 1}/{cfg.episode_steps} steps, {np.mean(fell_at < 0):.0%} still up")
    ok = fell_at < 0
    return {"episodes": episodes, "seconds": cfg.episode_steps * cfg.control_dt_s, "survival": float(ok.mean()),
            "falls": int((~ok).sum()),
            "mean_time_to_fall_s": float(fell_at[~ok].mean() * cfg.control_dt_s) if (~ok).any() else None,
            "wall_s": time.time() - t0, **({"frames": np.array(frames)} if record_steps else {})}
