"""The per-episode robot draws that the environment and the simulated robot share.

``LocomotionEnv.randomize`` draws them with ``jax.random``, ``deploy.robot.SimRobot`` with numpy:
both through ``masses_and_gains``, each with its own generator behind ``uniform(lo, hi, shape)``.
No JAX at import.
"""

from __future__ import annotations

from collections.abc import Callable

from bruce_rl.env.config import Randomization


def masses_and_gains(r: Randomization, body_mass, kp, uniform: Callable, xp):
    """``(body_mass, kp)`` of one episode from the nominal ones: every body's mass times a scale
    uniform in ``mass_scale``, then every servo's gain offset by a draw from ``kp_offset`` (in that
    order). The offset is in the units of the legs' BEAR servos (``kp_reference``, kp 65): the arms'
    Dynamixels (kp 21) get the same relative change, not one that would leave them limp."""
    scale = uniform(*r.mass_scale, body_mass.shape)
    offset = uniform(*r.kp_offset, kp.shape)
    return body_mass * scale, xp.maximum(kp * (1.0 + offset / r.kp_reference), 1.0)
