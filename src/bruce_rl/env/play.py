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

POLICIES = ("zero", "random")


def rollout_qpos(policy: str, seconds: float, stage: str = "stand", engine: str = "mujoco", seed: int = 0,
                 progress: Callable[[str], None] = print) -> tuple[np.ndarray, dict]:
    """qpos of one environment at every control step, and a summary (steps, falls, reward)."""
    import jax
    import jax.numpy as jnp

    from bruce_rl.env.config import stage as stage_config
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.model import build

    if policy not in POLICIES:
        raise ValueError(f"--policy must be one of {', '.join(POLICIES)} (trained policies arrive with training), "
                         f"got {policy!r}")
    cfg = stage_config(stage)
    env = LocomotionEnv(build(), cfg, engine=engine)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    key = jax.random.PRNGKey(seed)
    state = reset(key[None])
    steps = int(round(seconds / cfg.control_dt_s))
    frames, falls, total = [], 0, 0.0
    for i in range(steps):
        key, k = jax.random.split(key)
        action = jnp.zeros((1, env.action_size)) if policy == "zero" else jax.random.uniform(
            k, (1, env.action_size), minval=-1.0, maxval=1.0)
        state = step(state, action)
        falls += int(state.done[0] & (state.step[0] == 0) & (i + 1 < cfg.episode_steps))
        total += float(state.reward[0])
        frames.append(np.asarray(state.physics.qpos[0], dtype=np.float64))
        if (i + 1) % 50 == 0:
            progress(f"  {i + 1}/{steps} control steps")
    return np.array(frames), {"steps": steps, "episodes_ended": falls, "return": total, "stage": stage,
                              "policy": policy, "model": env.model}


def write_video(model, qpos: np.ndarray, path: str | Path, fps: int = 50, width: int = 640, height: int = 480) -> Path:
    """Render ``qpos[t]`` from the tracking camera into an MP4, written atomically."""
    import imageio.v2 as imageio
    import mujoco

    path = Path(path)
    if path.suffix.lower() != ".mp4":
        raise ValueError(f"the video must be an .mp4 file, got {path}")
    if not path.parent.exists():
        raise ValueError(f"folder {path.parent} does not exist")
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
