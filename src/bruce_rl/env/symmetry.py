"""BRUCE's left-right mirror on the policy's observation and action, for a symmetry loss.

A walking gait is the same on both feet; PPO learns each foot's half apart unless told. The
mirror loss of Yu, Turk & Liu (SIGGRAPH 2018, "Learning symmetric and low-energy locomotion"),
``|mu(o) - M_a mu(M_o o)|^2``, asks the policy's mean action at an observation to be the mirror
of its mean at the mirrored observation (training/ppo.py adds it with ``ppo.symmetry_weight``;
the paper has none).

The mirror is the reflection ``y -> -y`` through the sagittal plane:

* motors: each ``*_r`` with its ``*_l`` at the same sign. The builder gives every left joint the
  mirrored axis of its right partner, so equal angles are mirrored motions (tests/test_symmetry.py
  checks this on the closed model's kinematics and constraints, and that ``q_nom`` is symmetric);
* the IMU's angular rates (a pseudovector): ``(-x, y, -z)``; projected gravity: ``(x, -y, z)``;
* the command ``(vx, vy, yaw rate)``: ``(vx, -vy, -yaw rate)``;
* the gait clock of the first foot: the mirrored robot's first foot is the other one, half a cycle
  on, so ``(sin, cos) -> (-sin, -cos)``; the held clock (``gait.shown``: pi, both feet standing)
  stays as it is;
* the command x clock products (``Layout.clock_command``): those of the mirrored command and clock.

No JAX at import: ``xp`` is numpy or ``jax.numpy``.
"""

from __future__ import annotations

import numpy as np

from bruce_rl.env.observation import GYRO, Layout, clock_command

#: sign of each IMU rate's mirror (x, y, z): a pseudovector's reflection through the x-z plane
_RATE_SIGN = np.array([-1.0, 1.0, -1.0])


def partner(name: str) -> str:
    """The name of the other side's element: ``hip_yaw_r`` <-> ``hip_yaw_l``; central names stay."""
    if name.endswith("_r"):
        return name[:-2] + "_l"
    if name.endswith("_l"):
        return name[:-2] + "_r"
    return name


def motor_permutation(actuators: tuple[str, ...]) -> np.ndarray:
    """``perm`` with ``mirrored[i] = x[perm[i]]`` over the actuators, each side's motor by name."""
    index = {a: i for i, a in enumerate(actuators)}
    missing = [a for a in actuators if partner(a) not in index]
    if missing:
        raise ValueError(f"no mirror partner for actuators {missing}: every *_r motor needs its *_l")
    return np.array([index[partner(a)] for a in actuators])


class Mirror:
    """The mirror of one observation layout (``history`` frames, newest first) and of the actions."""

    def __init__(self, layout: Layout, history: int, actuators: tuple[str, ...]):
        self.layout, self.history = layout, history
        self.perm = motor_permutation(actuators)
        sign, index = [], []
        start = 0
        for name, n in layout.entries:
            own = np.arange(start, start + n)
            if name in ("q_minus_q_nom", "last_action"):
                if n != len(actuators):
                    raise ValueError(f"observation entry {name} has {n} values for {len(actuators)} actuators")
                index.append(own[self.perm])
                sign.append(np.ones(n))
            else:
                index.append(own)
                sign.append({"yaw_rate": _RATE_SIGN[list(GYRO["yaw"][1])], "gyro": _RATE_SIGN,
                             "projected_gravity": np.array([1.0, -1.0, 1.0]),
                             "command": np.array([1.0, -1.0, -1.0]),
                             "gait_clock": np.ones(2), "clock_command": np.ones(n)}[name])
            start += n
        self._index = np.concatenate(index)
        self._sign = np.concatenate(sign).astype(np.float32)
        self._clock = layout.offset("gait_clock") if layout.clock else None
        self._command = layout.offset("command")

    def observation(self, obs, xp=np):
        """The mirrored observation ``[..., history * size]`` (the layout's frames, newest first)."""
        size = self.layout.size
        frames = obs.reshape(obs.shape[:-1] + (self.history, size))
        out = frames[..., self._index] * self._sign
        if self._clock is not None:
            c = self._clock
            s, co = frames[..., c], frames[..., c + 1]
            held = (xp.abs(s) < 1e-5) & (co < -1.0 + 1e-6)    # gait.shown: pi while no gait is ordered
            k = xp.where(held, 1.0, -1.0)
            out = xp.concatenate([out[..., :c], (s * k)[..., None], (co * k)[..., None], out[..., c + 2:]], axis=-1)
            if self.layout.clock_command:
                # the products of the mirrored command and the mirrored clock's phase
                phase = xp.arctan2(out[..., c], out[..., c + 1])
                products = clock_command(out[..., self._command:self._command + 3], phase, self.layout.clock_command, xp)
                out = xp.concatenate([out[..., :c + 2], products, out[..., c + 2 + products.shape[-1]:]], axis=-1)
        return out.reshape(obs.shape)

    def action(self, action):
        """The mirrored action ``[..., nu (+ 1)]``: motor targets or their offsets, and a gait
        trigger after them (``gait.trigger_hold_s``), which has no side, unchanged."""
        n = len(self.perm)
        return action[..., np.concatenate([self.perm, np.arange(n, action.shape[-1])])]
