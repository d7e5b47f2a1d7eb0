"""Physics engines behind one interface: functions of (engine state, controls) -> engine state.

Every engine steps one environment's simulation ``substeps`` times per call and is jittable and
vmappable, so the environment never knows which one runs:

* ``mujoco``: MuJoCo C through ``mujoco.batch.Batch`` (all cores), called from JAX as an XLA
  FFI target (``ffi.py``: JAX caches the programs that call it); under ``vmap`` the whole batch
  goes to C in one call.
* ``mjx``: MJX's JAX implementation; ``warp``: MuJoCo Warp through MJX (``impl="warp"``), its
  buffers sized for the batch by ``warp_sizes`` (as ``bruce-rl bench sim`` should size them).

``ENGINES`` (the names) costs nothing to import: the command line's choices come from it. The
rest lives in :mod:`bruce_rl.engines.base`, loaded on first use of one of its names here.
Importing ``bruce_rl.engines.base`` imports ``mujoco.mjx`` without the "Failed to import warp"
lines it prints where the optional warp-lang is missing (``base._import_mjx``); import it before
Brax, which imports mjx too.

The state is explicit (:class:`PhysicsState`): positions, velocities, actuator activations,
the solver's warm start and the time, plus the sensor readings as ``mj_step`` leaves them (of
the state at the start of the last substep, 2 ms before the new state). Passing the
warm start in and out makes MuJoCo C's steps pure functions of their inputs, so the same seed
gives the same trajectory.
"""

ENGINES = ("mujoco", "mjx", "warp")

__all__ = ["ENGINES", "Engine", "ModelFields", "PhysicsState", "make_engine", "warp_available", "warp_sizes"]


def __getattr__(name: str):
    # Lazy, so that ENGINES does not import JAX and MuJoCo (the CLI's start-up).
    if name in __all__:
        from bruce_rl.engines import base

        return getattr(base, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
