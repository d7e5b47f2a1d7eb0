"""The policy observation of eq. (obs), one builder for training, evaluation and deployment.

    o_t = [ψ̇_IMU, g_proj, C_t, q_t - q_nom, a_{t-1}],     O_t = [o_t, o_{t-1}, ..., o_{t-H+1}]

with ``g_proj = R_IMU^{-1} (0, 0, -1)`` (eq. projected_g). ``Layout("xyz")`` puts all three gyro
rates where the paper has the yaw rate alone (BRUCE's IMU measures them; the roll and pitch rates
carry the body's sway, which balancing needs: docs/training.md). ``Layout(clock=True)`` adds the
gait clock ``(sin φ, cos φ)`` after the command (not in the paper: the feet-phase reward of [R]
follows a clock the paper's policy cannot see; the runtime keeps the same clock), at φ = π while
the clock does not run (``gait.py`` says when it does); ``clock_command=K`` adds the command times
the clock's first K harmonics (``clock_command``; not in the paper either). Every function takes the array
module ``xp`` (``jax.numpy`` in the environment, ``numpy`` in the deployment runtime, which runs
without JAX), so both compute exactly the same thing.

On the robot ``g_proj`` comes from the Madgwick filter's orientation (§IV-B), in training with
``gravity_estimate="madgwick"``: ``madgwick_correct`` is the filter's accelerometer step (``env/madgwick.py``
takes it together with the gyro's), ``quat_from_gravity`` its start.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: gyro setting -> (name of the frame's first entry, gyro axes it holds; IMU frame, z up)
GYRO = {"yaw": ("yaw_rate", (2,)), "xyz": ("gyro", (0, 1, 2))}


@dataclasses.dataclass(frozen=True)
class Layout:
    """One observation frame: which gyro rates it starts with, then eq. (obs)'s other entries,
    with the gait clock after the command where ``clock``."""

    gyro: str = "yaw"   # yaw: the paper's ψ̇ | xyz: the IMU's three rates
    clock: bool = False  # (sin, cos) of the gait phase of the first foot (the second is half a cycle on)
    # harmonics K of the command x clock products (``clock_command``; needs the clock): each command
    # entry times cos kφ and sin kφ, k = 1..K
    clock_command: int = 0

    def __post_init__(self) -> None:
        if self.gyro not in GYRO:
            raise ValueError(f"observation gyro must be {' or '.join(GYRO)}, got {self.gyro!r}")
        if self.clock_command < 0 or (self.clock_command and not self.clock):
            raise ValueError(f"observation clock_command ({self.clock_command}) must be >= 0, and > 0 only with "
                             "the gait clock")

    @property
    def entries(self) -> tuple[tuple[str, int], ...]:
        name, axes = GYRO[self.gyro]
        clock = (("gait_clock", 2),) if self.clock else ()
        products = (("clock_command", 3 * 2 * self.clock_command),) if self.clock_command else ()
        return ((name, len(axes)), ("projected_gravity", 3), ("command", 3), *clock, *products,
                ("q_minus_q_nom", 16), ("last_action", 16))

    def offset(self, name: str) -> int:
        """Where entry ``name`` starts in a frame."""
        names = [n for n, _ in self.entries]
        if name not in names:
            raise KeyError(f"observation layout has no entry {name!r}")
        return sum(n for _, n in self.entries[:names.index(name)])

    def columns(self, name: str, history: int) -> np.ndarray:
        """The indices of entry ``name`` in an observation of ``history`` frames."""
        start, k = self.offset(name), dict(self.entries)[name]
        return np.concatenate([np.arange(start, start + k) + h * self.size for h in range(history)])

    @property
    def size(self) -> int:
        return sum(n for _, n in self.entries)

    @property
    def sensor_mask(self) -> np.ndarray:
        """1 on the entries a sensor measures (noise and filters act there), 0 on the command, the
        clock and the last action."""
        measured = {"command": 0.0, "gait_clock": 0.0, "clock_command": 0.0, "last_action": 0.0}
        return np.concatenate([np.full(n, measured.get(name, 1.0)) for name, n in self.entries]).astype(np.float32)

    @classmethod
    def from_entries(cls, entries) -> "Layout | None":
        """The layout whose entries these are (as a policy's metadata lists them), or None."""
        entries = tuple((str(n), int(s)) for n, s in entries)
        return next((layout for layout in cls.every() if layout.entries == entries), None)

    @classmethod
    def every(cls) -> "tuple[Layout, ...]":
        """All the layouts this code builds."""
        return tuple(cls(g, c, k) for g in GYRO for c in (False, True) for k in ((0, 1, 2, 3, 4) if c else (0,)))

    def frame(self, gyro, quat_wxyz, command, q_motor, q_nom, last_action, xp=None, phase=None):
        """One observation frame ``o_t`` (``[size]``); ``phase`` (rad, the first foot's) where ``clock``."""
        xp = array_module(xp)
        axes = GYRO[self.gyro][1]
        if self.clock and phase is None:
            raise ValueError("this observation layout has the gait clock: pass the gait phase")
        clock = [xp.stack([xp.sin(phase), xp.cos(phase)], axis=-1)] if self.clock else []
        if self.clock_command:
            clock.append(clock_command(command, phase, self.clock_command, xp))
        return xp.concatenate([gyro[..., axes[0]:axes[-1] + 1], projected_gravity(quat_wxyz, xp), command,
                               *clock, q_motor - q_nom, last_action], axis=-1)


def clock_command(command, phase, harmonics: int, xp=None):
    """``[c_i cos kφ, c_i sin kφ]`` for each command entry ``c_i`` (vx, vy, yaw rate) and k = 1..K,
    command-major: a policy's motor offsets that are a Fourier series of the phase scaled by the
    command (a longer stride at a larger vx) are then linear in its input, where from the command
    and the clock alone a network must first learn their product."""
    xp = array_module(xp)
    k = xp.arange(1, harmonics + 1, dtype=xp.float32 if xp is not np else np.float64)
    angles = xp.asarray(phase)[..., None] * k
    basis = xp.stack([xp.cos(angles), xp.sin(angles)], axis=-1).reshape(angles.shape[:-1] + (2 * harmonics,))
    return (command[..., :, None] * basis[..., None, :]).reshape(command.shape[:-1] + (3 * 2 * harmonics,))


def array_module(xp):
    """``xp`` or, by default, ``jax.numpy`` (imported only then: the deployment runtime has no JAX)."""
    if xp is not None:
        return xp
    import jax.numpy as jnp

    return jnp


def projected_gravity(quat_wxyz, xp=None):
    """Gravity direction in the IMU frame, ``R^T (0, 0, -1) = -(third row of R)``, from a unit quaternion."""
    xp = array_module(xp)
    w, x, y, z = quat_wxyz[..., 0], quat_wxyz[..., 1], quat_wxyz[..., 2], quat_wxyz[..., 3]
    return -xp.stack([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)], axis=-1)


def heading(quat_wxyz, xp=None):
    """The unit vector of the frame's x axis projected on the floor's plane (world x, y): its heading."""
    xp = array_module(xp)
    w, x, y, z = quat_wxyz[..., 0], quat_wxyz[..., 1], quat_wxyz[..., 2], quat_wxyz[..., 3]
    forward = xp.stack([1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z)], axis=-1)
    return forward / xp.maximum(xp.linalg.norm(forward, axis=-1, keepdims=True), 1e-6)


def quat_from_gravity(up, xp=None):
    """The zero-yaw orientation (wxyz, IMU -> world) whose up axis in the IMU frame is ``up``: the
    Madgwick filter's start from an accelerometer at rest (``env.madgwick.quat_from_accelerometer``)."""
    xp = array_module(xp)
    ax, ay, az = up[..., 0], up[..., 1], up[..., 2]
    roll = xp.arctan2(ay, az)
    pitch = xp.arctan2(-ax, xp.sqrt(ay * ay + az * az))
    cr, sr, cp, sp = xp.cos(roll / 2), xp.sin(roll / 2), xp.cos(pitch / 2), xp.sin(pitch / 2)
    return xp.stack([cp * cr, cp * sr, sp * cr, -sp * sr], axis=-1)   # q_y(pitch) q_x(roll)


def madgwick_correct(quat, acc, beta, dt, xp=None):
    """One accelerometer step of Madgwick's filter (IMU form; Madgwick 2010, eqs. 25-26, 33-34,
    42-44): the estimate ``quat`` (wxyz, IMU -> world) moves by ``beta dt`` along the normalised
    gradient of ``|R^T (0,0,1) - acc / |acc||^2``, then is renormalised. ``env.madgwick.Madgwick.update``
    adds the gyro's rate before the same step; a zero reading (free fall) or a zero gradient
    leaves ``quat`` as it is."""
    xp = array_module(xp)
    w, x, y, z = quat[..., 0], quat[..., 1], quat[..., 2], quat[..., 3]
    norm_a = xp.sqrt(xp.sum(acc * acc, axis=-1))
    a = acc / xp.maximum(norm_a, 1e-9)[..., None]
    f1 = 2.0 * (x * z - w * y) - a[..., 0]
    f2 = 2.0 * (w * x + y * z) - a[..., 1]
    f3 = 1.0 - 2.0 * (x * x + y * y) - a[..., 2]
    s = xp.stack([-2.0 * y * f1 + 2.0 * x * f2, 2.0 * z * f1 + 2.0 * w * f2 - 4.0 * x * f3,
                  -2.0 * w * f1 + 2.0 * z * f2 - 4.0 * y * f3, 2.0 * x * f1 + 2.0 * y * f2], axis=-1)
    norm_s = xp.sqrt(xp.sum(s * s, axis=-1))
    k = xp.where((norm_a > 1e-9) & (norm_s > 1e-12), beta / xp.maximum(norm_s, 1e-12), 0.0)
    q = quat - (k * dt)[..., None] * s
    return q / xp.sqrt(xp.sum(q * q, axis=-1))[..., None]


def push_history(history, new_frame, xp=None):
    """``[H, size]`` history with ``new_frame`` first: the stacked ``O_t``, newest first."""
    xp = array_module(xp)
    return xp.concatenate([new_frame[None], history[:-1]], axis=0)
