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
    s = min(max(float(s), 0.0), 1.0)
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
    """Position, velocity and acceleration of the sole at ``t`` of a swing of ``duration``.

    In Python floats (3 axes: numpy's per-call cost would exceed the arithmetic), arrays at the end."""
    T = max(duration, 1e-3)
    s = t / T
    m, dm, d2m = min_jerk(s)     # also the vertical sink's blend
    (x0, y0, z0), (xT, yT) = p0.tolist(), target[:2].tolist()
    dx, dy = xT - x0, yT - y0
    f, df, d2f = bump(min(s, 1.0))
    zT = ground_z - cfg.touchdown_depth_m
    pos = [x0 + dx * m, y0 + dy * m, z0 + (zT - z0) * m + cfg.apex_m * f]
    vel = [dx * dm / T, dy * dm / T, ((zT - z0) * dm + cfg.apex_m * df) / T]
    acc = [dx * d2m / T**2, dy * d2m / T**2, ((zT - z0) * d2m + cfg.apex_m * d2f) / T**2]
    if s >= 1.0:  # late: keep pressing gently down until contact is detected
        pos[2], vel[2], acc[2] = zT, -0.05, 0.0
    return np.array(pos), np.array(vel), np.array(acc)


def _quintic_1d(p: float, v: float, a: float, target: float, T: float, s: float) -> tuple[float, float, float]:
    """One axis of :func:`quintic_step`: the quintic from ``(p, v, a)`` to ``(target, 0, 0)`` over
    ``T``, evaluated at ``s``."""
    # coefficients of x(s) = c0 + c1 s + ... + c5 s^5, boundary (p, v, a) -> (target, 0, 0)
    c0, c1, c2 = p, v, a / 2
    d = target - c0 - c1 * T - c2 * T**2
    dv = -c1 - 2 * c2 * T
    da = -2 * c2
    c3 = (10 * d - 4 * dv * T + da * T**2 / 2) / T**3
    c4 = (-15 * d + 7 * dv * T - da * T**2) / T**4
    c5 = (6 * d - 3 * dv * T + da * T**2 / 2) / T**5
    return (c0 + c1 * s + c2 * s**2 + c3 * s**3 + c4 * s**4 + c5 * s**5,
            c1 + 2 * c2 * s + 3 * c3 * s**2 + 4 * c4 * s**3 + 5 * c5 * s**4,
            2 * c2 + 6 * c3 * s + 12 * c4 * s**2 + 20 * c5 * s**3)


def quintic_step(p: np.ndarray, v: np.ndarray, a: np.ndarray, target: np.ndarray, t_left: float,
                 dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance a reference state ``(p, v, a)`` by ``dt`` along the quintic that reaches ``target`` at
    rest after ``t_left``. Replanned every tick, it follows a moving target without jumps (a target
    change only bends the remaining curve); past ``t_left`` it sits on the target.

    Axis by axis in Python floats (2 axes: cheaper than numpy's per-call cost)."""
    if t_left <= dt:
        target = np.asarray(target, float)
        return target.copy(), np.zeros_like(target), np.zeros_like(target)
    axes = [_quintic_1d(*x, t_left, dt) for x in zip(*(np.asarray(x, float).tolist() for x in (p, v, a, target)))]
    pos, vel, acc = zip(*axes)
    return np.array(pos), np.array(vel), np.array(acc)
