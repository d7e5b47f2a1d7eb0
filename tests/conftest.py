"""Tests run headless: MuJoCo renders offscreen through EGL (set before anything imports mujoco)."""

import os

if not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

# JAX's persistent compilation cache, shared by both xdist workers and every subprocess a test
# starts (they inherit the variables): a program compiled by one test is loaded by the next that
# builds the same one (MJX's step in the parity, benchmark and training tests; the MuJoCo C
# engine's, whose physics is an FFI target: engines/ffi.py). A developer's reruns reuse it;
# CI starts from an empty one. filelock serialises the workers' writes (the size cap enables it).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(os.path.dirname(os.path.dirname(__file__)), ".pytest_cache", "jax"))
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(4 << 30))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402  (after MUJOCO_GL and the cache)

# The suite compiles far more than it runs (tiny batches, short horizons), and XLA's optimisation
# passes cost more compile time than they save here: with them off, tests/test_training.py's two
# runs took 45 s and 50 s instead of 84 s and 78 s. Numerics are unchanged (the same operations,
# fewer fusions); the project's own commands keep the optimisations.
jax.config.update("jax_disable_most_optimizations", True)
