"""Pictures of a model's trajectory (``qpos`` at each frame): an MP4 from the tracking camera, or a
replay in the MuJoCo viewer.

Only MuJoCo and imageio: policies, the environment and the model-based baseline all film through
here. MuJoCo is imported inside the functions so that a caller can still choose the OpenGL backend
(``MUJOCO_GL=egl`` on a headless machine, which the CLI sets) before it is loaded; the video is
written with imageio's bundled ffmpeg, atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bruce_rl.files import UserError, atomic_path


def write_video(model, qpos: np.ndarray, path: str | Path, fps: int = 50, width: int = 640, height: int = 480) -> Path:
    """Render ``qpos[t]`` from the tracking camera into an MP4, written atomically."""
    import imageio.v2 as imageio
    import mujoco

    path = Path(path)
    if path.suffix.lower() != ".mp4":
        raise UserError(f"the video must be an .mp4 file, got {path}")
    data = mujoco.MjData(model)
    with atomic_path(path) as tmp, mujoco.Renderer(model, height, width) as renderer, imageio.get_writer(
            tmp, fps=fps, codec="libx264", quality=7, macro_block_size=8) as writer:
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera="track")
            writer.append_data(renderer.render())
    return path


def view(model, qpos: np.ndarray, frame_s: float = 0.02) -> None:
    """Replay ``qpos[t]`` in the MuJoCo viewer (needs a display), one frame every ``frame_s``."""
    import time

    import mujoco
    import mujoco.viewer

    data = mujoco.MjData(model)
    with mujoco.viewer.launch_passive(model, data) as viewer:
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            viewer.sync()
            time.sleep(frame_s)
