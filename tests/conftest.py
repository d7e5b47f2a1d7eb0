"""Tests run headless: MuJoCo renders offscreen through EGL (set before anything imports mujoco)."""

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")
