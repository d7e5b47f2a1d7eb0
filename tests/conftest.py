"""Tests run headless: MuJoCo renders offscreen through EGL (set before anything imports mujoco)."""

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402  (after MUJOCO_GL)

# The suite compiles far more than it runs (tiny batches, short horizons), and XLA's optimisation
# passes cost more compile time than they save here: with them off, tests/test_training.py's two
# runs took 45 s and 50 s instead of 84 s and 78 s. Numerics are unchanged (the same operations,
# fewer fusions); the project's own commands keep the optimisations.
jax.config.update("jax_disable_most_optimizations", True)
