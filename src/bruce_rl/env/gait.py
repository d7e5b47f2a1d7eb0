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
* **triggered** gait (``Gait.trigger_hold_s`` > 0): the policy's action has one entry more than
  the motors, its **gait trigger**; a positive trigger runs the clock (shows the phase) for
  ``trigger_hold_s``, so the policy can call up, when it feels a push, the stepping in place it
  learnt on order. Triggered and pushed, the feet-phase and swing-load terms pay as when ordered;
  triggered without a push changes no reward (the stand-still penalty still applies).
  ``Gait.trigger_teacher`` (training only): in this share of the episodes the environment pulls
  the trigger itself, exactly while the push allowance runs, whatever the action's entry; the
  policy's motors then learn to use the stepping on a push there, while in the other episodes its
  trigger learns to detect one on its own (``ppo.trigger_supervision``).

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
    # s the clock runs after the policy's trigger fires (the runs in docs/training.md: 0.6, about
    # one gait cycle at 1.9 Hz); 0 = no trigger, the paper's action (the motors only)
    trigger_hold_s: float = 0.0
    # ours, training only (0 wherever a trained policy runs): the share of episodes whose trigger
    # the push allowance pulls (push_timer > 0) instead of the action's entry
    trigger_teacher: float = 0.0

    def __post_init__(self) -> None:
        if not self.push_hold_s >= 0:
            raise ValueError(f"gait.push_hold_s must be >= 0, got {self.push_hold_s}")
        if not self.trigger_hold_s >= 0:
            raise ValueError(f"gait.trigger_hold_s must be >= 0 (0: no gait trigger), got {self.trigger_hold_s}")
        if not 0.0 <= self.trigger_teacher <= 1.0:
            raise ValueError(f"gait.trigger_teacher is a share of the episodes, in [0, 1]; got {self.trigger_teacher}")
        if self.trigger_teacher > 0 and not (self.trigger_hold_s > 0 and self.push_hold_s > 0):
            raise ValueError("gait.trigger_teacher pulls the gait trigger while the push allowance runs: it needs "
                             f"gait.trigger_hold_s > 0 and gait.push_hold_s > 0, got {self.trigger_hold_s}, {self.push_hold_s}")

    @property
    def trigger(self) -> bool:
        """Whether the action carries a gait trigger after the motors' entries."""
        return self.trigger_hold_s > 0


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


def trigger_timer(timer, trigger, gait: Gait, dt: float, xp):
    """Seconds the policy's own gait still runs after a control step: ``trigger_hold_s`` while the
    action's trigger entry is positive, else counting down to 0."""
    left = timer - dt
    return xp.where(trigger > 0, gait.trigger_hold_s, xp.where(left > 1e-6, left, 0.0))   # no float remainder
