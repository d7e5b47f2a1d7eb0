"""Planar geometry shared by the linkage modules.

All linkages here are planar. A point of the mechanism plane is ``(u, v)``; angles are measured
counter-clockwise from the +u axis, so ``R(theta)`` is the usual SO(2) rotation of the paper's
eqs. (2)-(3). :func:`plane_to_body` and :func:`body_to_plane` fix how that plane sits in a MuJoCo
body frame whose hinge axes point along +y: with ``(u, v) = (z, x)`` a positive rotation about +y
is a counter-clockwise rotation of the plane, so joint angles and plane angles add up directly.
"""

from __future__ import annotations

import numpy as np

#: Configurations whose singularity measure (|sin| of the angle between two links) falls below
#: this value are reported as singular: 0.05 is 2.9 degrees from collinear.
SINGULARITY_THRESHOLD = 0.05


def unit(theta: float | np.ndarray) -> np.ndarray:
    """Unit vector ``R(theta) [1, 0]^T`` (last axis holds ``(u, v)``)."""
    theta = np.asarray(theta, dtype=float)
    return np.stack([np.cos(theta), np.sin(theta)], axis=-1)


def angle_of(vec: np.ndarray) -> np.ndarray:
    """Plane angle of a vector ``(u, v)`` in ``(-pi, pi]``."""
    vec = np.asarray(vec, dtype=float)
    return np.arctan2(vec[..., 1], vec[..., 0])


def wrap(angle: float | np.ndarray) -> np.ndarray:
    """Wrap an angle to ``(-pi, pi]``."""
    return np.pi - np.mod(np.pi - np.asarray(angle, dtype=float), 2.0 * np.pi)


def circle_intersections(c1: np.ndarray, r1: float, c2: np.ndarray, r2: float) -> np.ndarray | None:
    """Both intersections of two circles, as an array ``[2, 2]`` (branch +1 first, then -1).

    Branch ``+1`` lies to the left of the line ``c1 -> c2`` (counter-clockwise side). Returns
    ``None`` when the circles do not meet: the linkage cannot be assembled there.
    """
    c1 = np.asarray(c1, dtype=float)
    c2 = np.asarray(c2, dtype=float)
    d_vec = c2 - c1
    d = float(np.hypot(*d_vec))
    if d < 1e-12 or d > r1 + r2 + 1e-12 or d < abs(r1 - r2) - 1e-12:
        return None
    a = (r1 * r1 - r2 * r2 + d * d) / (2.0 * d)
    h = float(np.sqrt(max(r1 * r1 - a * a, 0.0)))
    e = d_vec / d
    n = np.array([-e[1], e[0]])
    base = c1 + a * e
    return np.stack([base + h * n, base - h * n])


def branch_index(branch: int) -> int:
    if branch not in (1, -1):
        raise ValueError(f"branch must be +1 or -1, got {branch!r}")
    return 0 if branch == 1 else 1


def plane_to_body(p_uv: np.ndarray, y: float = 0.0) -> np.ndarray:
    """Point of the mechanism plane -> body frame ``(x, y, z)`` with ``(u, v) = (z, x)``."""
    p_uv = np.asarray(p_uv, dtype=float)
    return np.array([p_uv[1], y, p_uv[0]])


def body_to_plane(p_xyz: np.ndarray) -> np.ndarray:
    """Body-frame point ``(x, y, z)`` -> mechanism plane ``(u, v) = (z, x)``."""
    p_xyz = np.asarray(p_xyz, dtype=float)
    return np.array([p_xyz[2], p_xyz[0]])


def sin_between(theta_a: float, theta_b: float) -> float:
    """``|sin|`` of the angle between two link directions: 0 when they are collinear."""
    return float(abs(np.sin(theta_a - theta_b)))
