"""The policy observation of eq. (obs), one builder for training, evaluation and deployment.

    o_t = [ψ̇_IMU, g_proj, C_t, q_t - q_nom, a_{t-1}],     O_t = [o_t, o_{t-1}, ..., o_{t-H+1}]

with ``g_proj = R_IMU^{-1} (0, 0, -1)`` (eq. projected_g). Every function takes the array module
``xp`` (``jax.numpy`` in the environment, ``numpy`` in the deployment runtime, which runs without
JAX), so both compute exactly the same thing.
"""

from __future__ import annotations

import numpy as np

#: Layout of one observation frame: name -> size.
LAYOUT = (("yaw_rate", 1), ("projected_gravity", 3), ("command", 3), ("q_minus_q_nom", 16), ("last_action", 16))
FRAME_SIZE = sum(n for _, n in LAYOUT)
#: 1 on the entries a sensor measures (noise and filters act there), 0 on the command and last action.
SENSOR_MASK = np.concatenate([np.ones(4), np.zeros(3), np.ones(16), np.zeros(16)]).astype(np.float32)


def _xp(xp):
    """``xp`` or, by default, ``jax.numpy`` (imported only then: the deployment runtime has no JAX)."""
    if xp is not None:
        return xp
    import jax.numpy as jnp

    return jnp


def projected_gravity(quat_wxyz, xp=None):
    """Gravity direction in the IMU frame, ``R^T (0, 0, -1) = -(third row of R)``, from a unit quaternion."""
    xp = _xp(xp)
    w, x, y, z = quat_wxyz[..., 0], quat_wxyz[..., 1], quat_wxyz[..., 2], quat_wxyz[..., 3]
    return -xp.stack([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)], axis=-1)


def frame(gyro, quat_wxyz, command, q_motor, q_nom, last_action, xp=None):
    """One observation frame ``o_t`` (``[FRAME_SIZE]``)."""
    xp = _xp(xp)
    return xp.concatenate([gyro[..., 2:3], projected_gravity(quat_wxyz, xp), command, q_motor - q_nom, last_action],
                          axis=-1)


def push_history(history, new_frame, xp=None):
    """``[H, FRAME_SIZE]`` history with ``new_frame`` first: the stacked ``O_t``, newest first."""
    xp = _xp(xp)
    return xp.concatenate([new_frame[None], history[:-1]], axis=0)
