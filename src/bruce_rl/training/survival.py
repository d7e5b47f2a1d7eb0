"""Survival of a policy over full episodes, in MuJoCo C: the training goal's measurement.

Every episode starts at once in its own environment (new randomisation each) and runs
``episode_steps`` control steps; it fails if it falls (or its simulation diverges) before the end.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from bruce_rl.env.locomotion import LocomotionEnv


def survival(env: LocomotionEnv, policy: Callable | None, episodes: int = 100, seed: int = 1234,
             progress: Callable[[str], None] | None = None, record_steps: int = 0, kick_scale: float = 1.0) -> dict:
    """``policy``: batched ``obs -> action`` (None: the zero action, the servos holding the nominal pose).

    ``kick_scale``: the stage's kicks (large and small) at this fraction of their speed, as the push
    curriculum scales them in training (1: the stage's kicks).

    ``record_steps``: also return the first environment's qpos over that many control steps
    (``"frames"``), for a video of the same rollout.
    """
    cfg = env.cfg
    reset, step = env.batched
    act = jax.jit(policy) if policy is not None else (lambda obs: jnp.zeros((obs.shape[0], env.action_size)))
    s = reset(jax.random.split(jax.random.PRNGKey(seed), episodes))
    if kick_scale != 1.0:
        s = dataclasses.replace(s, kick_scale=jnp.full(episodes, kick_scale, jnp.float32))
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


#: The walking commands the probe holds [vx m/s, vy m/s, yaw rate rad/s]: the evaluation's sweep
#: (forward, backward, sideways, turning) and zero (stands still).
PROBE_COMMANDS = ((0.1, 0.0, 0.0), (0.2, 0.0, 0.0), (-0.1, 0.0, 0.0), (0.0, 0.1, 0.0), (0.0, 0.0, 0.5), (0.0, 0.0, 0.0))


def command_response(env: LocomotionEnv, policy: Callable, commands=PROBE_COMMANDS, repeats: int = 2,
                     steps: int = 200, seed: int = 4321) -> list[dict]:
    """What the deterministic policy does with each of ``commands`` held fixed: ``repeats`` episodes
    each from rest (the stage's randomisation, a new robot each, no kicks) for ``steps`` control
    steps, fewer than a command's resample period; the mean base velocity over their second half,
    in the frame the tracking terms use (the IMU's velocimeter and gyro), over the episodes still up.

    ``policy``: batched ``obs -> action``, called as given (jit it: the probe runs during training).
    Training's own statistics average the stochastic policy over every command drawn (a third of
    them zero): they do not show whether the mode walks where it is told (docs/training.md).
    """
    if steps > env.cfg.commands.resample_steps:
        raise ValueError(f"probe steps ({steps}) must not exceed commands.resample_steps "
                         f"({env.cfg.commands.resample_steps}): the command would change mid-probe")
    cmd = jnp.asarray(np.repeat(np.asarray(commands, np.float32), repeats, axis=0))
    n = cmd.shape[0]
    keys = jax.random.split(jax.random.PRNGKey(seed), 2 * n)
    s = env.batched_start(keys[:n], jax.vmap(env.randomize)(keys[n:]), cmd, jnp.zeros(n, bool))
    s = dataclasses.replace(s, kick_scale=jnp.zeros(n))   # the command's response, not a push's
    _, step = env.batched
    vel, fell = [], np.zeros(n, bool)
    for i in range(steps):
        s = step(s, policy(s.obs))
        fell |= np.asarray(s.metrics["fell"]) > 0
        if i >= steps // 2:
            sd = np.asarray(s.physics.sensordata).T          # [sensor, robot]: env.sensor slices its rows
            vel.append(np.asarray(env.base_velocity(sd)).T)
    mean = np.mean(vel, axis=0).reshape(len(commands), repeats, 3)
    up = ~fell.reshape(len(commands), repeats)
    out = []
    for c, m, u in zip(commands, mean, up):
        got = m[u].mean(axis=0) if u.any() else np.full(3, np.nan)
        out.append({"command": [float(x) for x in c], "vx": float(got[0]), "vy": float(got[1]), "yaw_rate": float(got[2]),
                    "falls": int((~u).sum()), "episodes": repeats})
    return out
