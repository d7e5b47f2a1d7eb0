"""Swing-foot trajectory: minimum-jerk in the ground plane, a smooth bump of apex height in z.

Horizontal: ``p(s) = p_0 + (p_T - p_0) m(s)``, ``m(s) = 10 s^3 - 15 s^4 + 6 s^5`` (zero velocity and
acceleration at lift-off and touchdown), ``s = t / T``. The target ``p_T`` is the planner's
foothold, replanned every tick; it is frozen over the last ``freeze_fraction`` of the swing so a
late correction cannot whip the foot (``dm/ds`` is largest mid-swing, zero at the ends).
Vertical: ``z(s) = z_0 + h 64 s^3 (1 - s)^3`` reaches ``h`` at ``s = 1/2`` with zero velocity at
both ends; stock apex 0.035 m (shared/bruce-facts.md). A small ``touchdown_depth_m`` below the
ground at ``s = 1`` makes the foot land firmly instead of hovering when the step is late.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class SwingConfig:
    apex_m: float = 0.035            # stock swing apex
    touchdown_depth_m: float = 0.004  # ASSUMED
    freeze_fraction: float = 0.15    # ASSUMED


def min_jerk(s: float) -> tuple[float, float, float]:
    """``m, dm/ds, d2m/ds2`` of the minimum-jerk blend on ``[0, 1]`` (clamped outside)."""
    s = float(np.clip(s, 0.0, 1.0))
    return (10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4, 60 * s - 180 * s**2 + 120 * s**3)


def bump(s: float) -> tuple[float, float, float]:
    """``64 s^3 (1-s)^3`` and its s-derivatives (peak 1 at s = 1/2, zero slope at 0 and 1)."""
    if not 0.0 <= s <= 1.0:
        return 0.0, 0.0, 0.0
    f = 64 * s**3 * (1 - s) ** 3
    df = 64 * (3 * s**2 * (1 - s) ** 3 - 3 * s**3 * (1 - s) ** 2)
    d2 = 64 * (6 * s * (1 - s) ** 3 - 18 * s**2 * (1 - s) ** 2 + 6 * s**3 * (1 - s))
    return f, df, d2


def swing_reference(cfg: SwingConfig, p0: np.ndarray, target: np.ndarray, ground_z: float, t: float,
                    duration: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration of the sole at ``t`` of a swing of ``duration``."""
    T = max(duration, 1e-3)
    s = t / T
    m, dm, d2m = min_jerk(s)
    dxy = np.asarray(target, float)[:2] - np.asarray(p0, float)[:2]
    pos = np.empty(3)
    vel = np.empty(3)
    acc = np.empty(3)
    pos[:2] = p0[:2] + dxy * m
    vel[:2] = dxy * dm / T
    acc[:2] = dxy * d2m / T**2
    f, df, d2f = bump(min(s, 1.0))
    sink, dsink, d2sink = min_jerk(s)
    z0 = p0[2]
    zT = ground_z - cfg.touchdown_depth_m
    pos[2] = z0 + (zT - z0) * sink + cfg.apex_m * f
    vel[2] = ((zT - z0) * dsink + cfg.apex_m * df) / T
    acc[2] = ((zT - z0) * d2sink + cfg.apex_m * d2f) / T**2
    if s >= 1.0:  # late: keep pressing gently down until contact is detected
        pos[2], vel[2], acc[2] = zT, -0.05, 0.0
    return pos, vel, acc


def quintic_step(p: np.ndarray, v: np.ndarray, a: np.ndarray, target: np.ndarray, t_left: float,
                 dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance a reference state ``(p, v, a)`` by ``dt`` along the quintic that reaches ``target`` at
    rest after ``t_left``. Replanned every tick, it follows a moving target without jumps (a target
    change only bends the remaining curve); past ``t_left`` it sits on the target."""
    p, v, a, target = (np.asarray(x, float) for x in (p, v, a, target))
    if t_left <= dt:
        return target.copy(), np.zeros_like(p), np.zeros_like(p)
    T = t_left
    # coefficients of x(s) = c0 + c1 s + ... + c5 s^5, boundary (p, v, a) -> (target, 0, 0)
    c0, c1, c2 = p, v, a / 2
    d = target - c0 - c1 * T - c2 * T**2
    dv = -c1 - 2 * c2 * T
    da = -2 * c2
    c3 = (10 * d - 4 * dv * T + da * T**2 / 2) / T**3
    c4 = (-15 * d + 7 * dv * T - da * T**2) / T**4
    c5 = (6 * d - 3 * dv * T + da * T**2 / 2) / T**5
    s = dt
    pos = c0 + c1 * s + c2 * s**2 + c3 * s**3 + c4 * s**4 + c5 * s**5
    vel = c1 + 2 * c2 * s + 3 * c3 * s**2 + 4 * c4 * s**3 + 5 * c5 * s**4
    acc = 2 * c2 + 6 * c3 * s + 12 * c4 * s**2 + 20 * c5 * s**3
    return pos, vel, acc
