"""The fall test: one rule for the environment, the simulated robot and the model-based baseline.

A robot has fallen when its base (the IMU site, sensor ``base_pos``) is below
``min_base_height_m`` or tilted past ``max_tilt_rad`` from upright: the projected gravity's z in
the IMU frame (-1 upright) above ``-cos(max_tilt_rad)``. The environment ends an episode there
(``LocomotionEnv.step``); the plain MuJoCo C loops (``SimRobot.fell``, the baseline's loops, the
evaluation's MPC runs) also count a non-finite state, the environment's ``diverged``.

No JAX at import: the deployment runtime's side (``deploy/robot.py``) uses it with numpy.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from bruce_rl.env.config import EnvConfig
from bruce_rl.env.observation import array_module, projected_gravity


class Limits(NamedTuple):
    """The two thresholds of the fall test (``EnvConfig`` has the same two fields)."""

    min_base_height_m: float
    max_tilt_rad: float

    @classmethod
    def of(cls, config) -> "Limits":
        """The limits of ``config`` (an ``EnvConfig``, a policy's included)."""
        return cls(float(config.min_base_height_m), float(config.max_tilt_rad))


#: The training environment's limits (every curriculum stage keeps them).
DEFAULT = Limits.of(EnvConfig())


def fallen(base_height, projected_gravity_z, limits, xp=None):
    """Whether the base at ``base_height`` (m) whose projected gravity has z ``projected_gravity_z``
    has fallen; ``limits``: a ``Limits`` or an ``EnvConfig``; ``xp``: numpy or ``jax.numpy`` (default)."""
    xp = array_module(xp)
    return (base_height < limits.min_base_height_m) | (projected_gravity_z > -xp.cos(limits.max_tilt_rad))


def sim_fallen(data, limits) -> bool:
    """``fallen`` for a MuJoCo C simulation (``mujoco.MjData``; its sensors read by name as the
    last step left them), or its state is no longer finite."""
    gravity_z = projected_gravity(np.asarray(data.sensor("imu_quat").data), np)[2]
    return bool(fallen(data.sensor("base_pos").data[2], gravity_z, limits, np) or not np.isfinite(data.qpos).all())
