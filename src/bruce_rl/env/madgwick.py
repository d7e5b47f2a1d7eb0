"""Madgwick's gradient-descent orientation filter (IMU form: gyro + accelerometer), paper §IV-B.

On the robot the policy's projected gravity ``g_proj = R^T (0, 0, -1)`` comes from this estimate,
not from a ground-truth orientation (S. Madgwick, "An efficient orientation filter for inertial
and inertial/magnetic sensor arrays", 2010, eqs. 25, 33, 41-44).

Conventions are MuJoCo's, so the estimate can be fed to ``observation.projected_gravity`` as the
simulator's ``framequat`` is: ``q = (w, x, y, z)`` turns IMU-frame vectors into world vectors
(``v_world = q v_imu q*``), world z up; the accelerometer measures specific force (``+9.81`` along
the IMU's up axis at rest), the gyro the IMU's angular velocity in its own frame. Without a
magnetometer yaw is not observed (it integrates the gyro and drifts); projected gravity does not
depend on yaw.

Pure Python floats: at 500 Hz one update costs a few microseconds, less than numpy's call overhead.
"""

from __future__ import annotations

import math

import numpy as np

from bruce_rl.env.observation import quat_from_gravity


def quat_from_accelerometer(acc) -> np.ndarray:
    """The orientation with zero yaw whose gravity matches a reading at rest: the filter's start,
    so there is no convergence transient (the environment's own start, ``quat_from_gravity``)."""
    return quat_from_gravity(np.asarray(acc, np.float64), xp=np)


class Madgwick:
    """``update(gyro, acc, dt)`` per IMU sample; ``quat`` is the current estimate (wxyz)."""

    def __init__(self, beta: float, quat=(1.0, 0.0, 0.0, 0.0)):
        if beta < 0:
            raise ValueError(f"Madgwick beta must be >= 0, got {beta}")
        self.beta = float(beta)
        self.q = [float(v) for v in quat]

    @property
    def quat(self) -> np.ndarray:
        return np.array(self.q)

    def reset(self, acc) -> None:
        self.q = [float(v) for v in quat_from_accelerometer(acc)]

    def update(self, gyro, acc, dt: float) -> np.ndarray:
        gx, gy, gz = (float(v) for v in gyro)
        ax, ay, az = (float(v) for v in acc)
        w, x, y, z = self.q
        # rate of change from the gyro: q_dot = 1/2 q (0, omega)   (eq. 11)
        dw = 0.5 * (-x * gx - y * gy - z * gz)
        dx = 0.5 * (w * gx + y * gz - z * gy)
        dy = 0.5 * (w * gy - x * gz + z * gx)
        dz = 0.5 * (w * gz + x * gy - y * gx)
        norm_a = math.sqrt(ax * ax + ay * ay + az * az)
        if norm_a > 1e-9:  # a free-falling IMU reads zero: integrate the gyro alone
            ax, ay, az = ax / norm_a, ay / norm_a, az / norm_a
            # objective f = R^T (0,0,1) - a (eq. 25 with the earth's field along +z) ...
            f1 = 2.0 * (x * z - w * y) - ax
            f2 = 2.0 * (w * x + y * z) - ay
            f3 = 1.0 - 2.0 * (x * x + y * y) - az
            # ... and its gradient J^T f (eqs. 26, 34)
            sw = -2.0 * y * f1 + 2.0 * x * f2
            sx = 2.0 * z * f1 + 2.0 * w * f2 - 4.0 * x * f3
            sy = -2.0 * w * f1 + 2.0 * z * f2 - 4.0 * y * f3
            sz = 2.0 * x * f1 + 2.0 * y * f2
            norm_s = math.sqrt(sw * sw + sx * sx + sy * sy + sz * sz)
            if norm_s > 1e-12:  # one normalised gradient step of size beta (eqs. 42-44)
                k = self.beta / norm_s
                dw, dx, dy, dz = dw - k * sw, dx - k * sx, dy - k * sy, dz - k * sz
        w, x, y, z = w + dw * dt, x + dx * dt, y + dy * dt, z + dz * dt
        n = math.sqrt(w * w + x * x + y * y + z * z)
        self.q = [w / n, x / n, y / n, z / n]
        return self.quat
