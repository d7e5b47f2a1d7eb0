"""``bruce-rl play``: run a policy in the environment and watch it (viewer) or film it (MP4).

Headless machines render offscreen through EGL or OSMesa (``MUJOCO_GL=egl``, which the CLI sets
when there is no display, before MuJoCo is imported); the video is written with imageio's bundled
ffmpeg, atomically.
"""

from __future__ import annotations

import os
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

    from bruce_rl.env.config import EnvConfig
    from bruce_rl.env.config import stage as stage_config
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.model import BuildOptions, build

    act = None
    if str(policy) not in POLICIES:
        path = Path(policy)
        if not (path / "policy.json").is_file() and not path.with_suffix(".json").is_file():
            raise UserError(f"--policy must be one of {', '.join(POLICIES)} or a trained policy folder "
                            f"(with policy.json), got {policy!r}")
        from bruce_rl.training.checkpoint import load_policy
        from bruce_rl.training.config import from_dict
        from bruce_rl.training.ppo import deterministic_policy

        network, params, meta = load_policy(path)
        act = jax.jit(deterministic_policy(network, params))
        cfg = from_dict(EnvConfig, meta["env"])
        if stage is not None:
            cfg = with_stage_disturbances(cfg, stage)
        stage = stage or meta["stage"]
    else:
        stage = stage or "stand"
        cfg = stage_config(stage)
    if env is None:
        env = LocomotionEnv(build(BuildOptions(terrain=cfg.terrain)), cfg, engine=engine)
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


def write_video(model, qpos: np.ndarray, path: str | Path, fps: int = 50, width: int = 640, height: int = 480) -> Path:
    """Render ``qpos[t]`` from the tracking camera into an MP4, written atomically."""
    import imageio.v2 as imageio
    import mujoco

    path = Path(path)
    if path.suffix.lower() != ".mp4":
        raise UserError(f"the video must be an .mp4 file, got {path}")
    if not path.parent.exists():
        raise UserError(f"folder {path.parent} does not exist")
    data = mujoco.MjData(model)
    tmp = path.with_name(f".{path.name}.tmp.mp4")
    try:
        with mujoco.Renderer(model, height, width) as renderer, imageio.get_writer(
                tmp, fps=fps, codec="libx264", quality=7, macro_block_size=8) as writer:
            for q in qpos:
                data.qpos[:] = q
                mujoco.mj_forward(model, data)
                renderer.update_scene(data, camera="track")
                writer.append_data(renderer.render())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
