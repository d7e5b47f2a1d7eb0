"""The kicks of a stage (``config.Disturbances``): which, when, and how each is drawn.

A kick changes the base's planar velocity by a speed uniform in its kind's range in a direction
uniform in [0, 2 pi), after every control step that is a multiple of its interval. The environment
draws them with ``jax.random`` (``LocomotionEnv._kick``), the evaluation's randomised runs with
numpy as explicit pushes (``scenarios.training_kicks``): both through ``kinds``, ``due`` and
``velocity``, each with its own generator behind ``uniform(lo, hi)``.

No JAX at import (``xp`` is numpy or ``jax.numpy``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from bruce_rl.env.config import Disturbances


class Kick(NamedTuple):
    enabled: bool
    interval_steps: int
    speed_mps: tuple[float, float]


def kinds(dist: Disturbances) -> tuple[Kick, Kick]:
    """The large and the small kicks, in that order (each draws from its own random stream)."""
    return (Kick(dist.kicks, dist.kick_interval_steps, dist.kick_speed_mps),
            Kick(dist.small_kicks, dist.small_kick_interval_steps, dist.small_kick_speed_mps))


def due(kick: Kick, step):
    """Whether a kick of this kind follows control step ``step`` (1-based)."""
    return step % kick.interval_steps == 0


def velocity(kick: Kick, uniform: Callable, xp):
    """``[dvx, dvy]`` of one kick (world frame): its speed, then its direction, from ``uniform(lo, hi)``."""
    speed = uniform(*kick.speed_mps)
    angle = uniform(0.0, 2 * xp.pi)
    return speed * xp.stack([xp.cos(angle), xp.sin(angle)])
