"""``bruce-rl play`` films a policy headless (EGL) into an MP4, in a fresh process (MUJOCO_GL)."""

from __future__ import annotations

import os
import subprocess
import sys


def test_play_writes_an_mp4_headless(tmp_path):
    out = tmp_path / "zero.mp4"
    env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
    proc = subprocess.run([sys.executable, "-m", "bruce_rl.cli.main", "play", "--policy", "zero", "--seconds", "0.4",
                           "-o", str(out)], capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert out.stat().st_size > 1000
    import imageio.v2 as imageio

    reader = imageio.get_reader(out)
    assert reader.count_frames() == 20  # 0.4 s at 50 Hz
    frame = reader.get_data(10)
    assert frame.shape == (480, 640, 3) and frame.std() > 5  # a rendered scene, not a blank image
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically


def test_play_refuses_an_unknown_policy(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bruce_rl.cli.main", "play", "--policy", "ppo.ckpt", "-o",
                           str(tmp_path / "x.mp4")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2 and "--policy must be one of" in proc.stderr
    assert not (tmp_path / "x.mp4").exists()
