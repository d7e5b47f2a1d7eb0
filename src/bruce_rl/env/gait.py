"""The gait clock and the gates of the gait rewards: when stepping is ordered, and when it is allowed.

The paper's feet-phase and air-time terms [R] pay only while ``|c| > eps`` (a velocity command)
and its stand-still term penalises every joint motion below it, so a policy at zero command is
told to stand even when a push needs steps (a 0.38 m/s standstill push does: capture point,
docs/training.md). Two additions, each a setting whose default is the paper's:

* **ordered** gait: a velocity command above epsilon (the paper's gate), or an order to step in
  place (``Commands.step_probability``, the runtime's ``--step-in-place``). The observation's
  gait clock shows the phase while the gait is ordered, pi (both feet in stance) otherwise; the
  phase itself runs on from the episode's start.
* **pushed**: for ``Gait.push_hold_s`` after a large kick (the stage's ``kicks``, 0.2-0.45 m/s),
  the robot may step: the stand-still penalty is off and the air-time reward on. The policy is
  not told (it must feel the push); the critic is (``LocomotionEnv._privileged``).

No JAX at import: ``xp`` is numpy (the runtime) or ``jax.numpy`` (the environment).
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Gait:
    # ASSUMED: about two steps at 1.9 Hz, what the paper's robot took after its push; 0 = the
    # paper's gates (a push changes no reward)
    push_hold_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.push_hold_s >= 0:
            raise ValueError(f"gait.push_hold_s must be >= 0, got {self.push_hold_s}")


def ordered(command, step_order, epsilon: float, xp):
    """Whether the gait is ordered: the velocity command above ``epsilon``, or stepping in place."""
    return (xp.linalg.norm(command, axis=-1) > epsilon) | (step_order > 0)


def advance(phase, frequency_hz: float, dt: float, xp):
    """The phase (rad, in [0, 2 pi)) one control step of ``dt`` later."""
    return xp.mod(phase + 2 * np.pi * frequency_hz * dt, 2 * np.pi)


def shown(phase, is_ordered, xp):
    """The phase in the policy's clock entries: ``phase`` while the gait is ordered, else pi."""
    return xp.where(is_ordered, phase, np.pi)


def push_timer(timer, pushed, gait: Gait, dt: float, xp):
    """Seconds the push allowance still lasts after a control step: ``push_hold_s`` after a
    large kick (``pushed``), else counting down to 0."""
    return xp.where(pushed, gait.push_hold_s, xp.maximum(timer - dt, 0.0))
