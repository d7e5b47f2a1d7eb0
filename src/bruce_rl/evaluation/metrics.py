"""Measures of one trajectory, on plain numpy arrays sampled every ``dt`` (50 Hz in the suite).

They know nothing of the simulator, so the RL rollouts, the MPC loop and hand-made trajectories
(tests) all go through the same code.
"""

from __future__ import annotations

import numpy as np

#: A foot is in contact when its touch sensor reads more than this (N): the environment's threshold.
CONTACT_N = 1.0


def survived(fell_at_s: float | None) -> bool:
    """Success of every scenario: no fall (``fell_at_s`` is None) within its duration."""
    return fell_at_s is None


def debounce(contact: np.ndarray, min_samples: int = 2) -> np.ndarray:
    """``contact [T]`` (bool) with runs shorter than ``min_samples`` (either value) merged into their
    neighbours: a sole that chatters for one sample on touchdown is one touchdown, not three."""
    c = np.asarray(contact, bool).copy()
    if len(c) == 0 or min_samples <= 1:
        return c
    changed = True
    while changed:
        changed = False
        edges = np.flatnonzero(np.diff(c.astype(np.int8))) + 1
        starts = np.concatenate([[0], edges])
        ends = np.concatenate([edges, [len(c)]])
        for s, e in zip(starts, ends):
            # an inner short run takes its neighbours' value (the first and last runs are kept)
            if e - s < min_samples and s > 0 and e < len(c):
                c[s:e] = c[s - 1]
                changed = True
                break
    return c


def touchdowns(contact: np.ndarray, dt: float, min_air_s: float = 0.04) -> np.ndarray:
    """Times (s) at which a foot lands after at least ``min_air_s`` in the air."""
    c = debounce(contact, max(1, int(round(min_air_s / dt))))
    idx = np.flatnonzero(c[1:] & ~c[:-1]) + 1
    return idx * dt


def steps_taken(contact_rl: np.ndarray, dt: float, t_from: float = 0.0, min_air_s: float = 0.04) -> int:
    """Touchdowns of both feet after ``t_from`` (``contact_rl [T, 2]``): the number of steps."""
    return int(sum(np.sum(touchdowns(contact_rl[:, i], dt, min_air_s) >= t_from) for i in range(2)))


def gait_frequency(contact: np.ndarray, dt: float, min_air_s: float = 0.04) -> float | None:
    """Stepping frequency (Hz) of one foot: touchdowns per second between the first and the last
    (cycles / time they span). None with fewer than 3 touchdowns (no periodic gait to measure).

    This is the frequency of the gait phase clock (``RewardShape.gait_frequency_hz``: each foot
    completes one cycle per period), the paper's "step at 1.9 Hz".
    """
    t = touchdowns(contact, dt, min_air_s)
    if len(t) < 3:
        return None
    return float((len(t) - 1) / (t[-1] - t[0]))


def gait_frequency_both(contact_rl: np.ndarray, dt: float) -> float | None:
    f = [gait_frequency(contact_rl[:, i], dt) for i in range(2)]
    f = [x for x in f if x is not None]
    return float(np.mean(f)) if f else None


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Trailing mean over ``n`` samples (the first samples average what exists)."""
    x = np.asarray(x, float)
    if n <= 1:
        return x.copy()
    c = np.cumsum(np.concatenate([np.zeros((1,) + x.shape[1:]), x]), axis=0)
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(i - n, 0)
    w = (i - lo).reshape((-1,) + (1,) * (x.ndim - 1))
    return (c[i] - c[lo]) / w


def recovery_time(t: np.ndarray, v_xy: np.ndarray, t_push: float, threshold: float = 0.05,
                  window_s: float = 0.2, hold_s: float = 0.5) -> float | None:
    """Seconds from the push until the base's horizontal speed (``v_xy [T, 2]``, averaged over
    ``window_s``) drops below ``threshold`` for good (the paper: "the torso reached steady state
    after 5 s from the push"). None when it never settles for at least ``hold_s`` before the end.
    """
    t = np.asarray(t, float)
    dt = float(t[1] - t[0])
    speed = np.linalg.norm(moving_average(v_xy, max(1, int(round(window_s / dt)))), axis=1)
    after = t >= t_push
    above = np.flatnonzero(after & (speed >= threshold))
    if len(above) == 0:
        return 0.0
    last = above[-1]
    if t[-1] - t[last] < hold_s:
        return None
    return float(t[last + 1] - t_push)


def longest_air_time(contact: np.ndarray, dt: float, t_from: float = 0.0, min_samples: int = 2) -> float:
    """Longest interval (s) one foot stays off the ground after ``t_from``, while the other foot
    holds the robot (one-leg balance, paper: the left leg in the air for 1.07 s). ``contact [T, 2]``.
    An interval counts if it starts at or after ``t_from``; both feet off (a jump or a fall) does not count."""
    c = np.stack([debounce(contact[:, i], min_samples) for i in range(2)], axis=1)
    start = int(np.ceil(t_from / dt - 1e-9))
    best = 0
    for i in range(2):
        air = ~c[:, i] & c[:, 1 - i]
        run = 0
        for k in range(len(air)):
            if air[k]:
                run += 1
                if k - run + 1 >= start:
                    best = max(best, run)
            else:
                run = 0
    return best * dt


def peak_speed(x: np.ndarray, dt: float, window_s: float = 1.0) -> float:
    """Best forward speed over ``window_s`` (displacement of ``x [T]`` / window), the MPC's definition
    (``control.closed_loop``): a 1-s window ignores the sway within a step."""
    n = int(round(window_s / dt))
    if len(x) <= n:
        return 0.0
    return float(np.max((x[n:] - x[:-n]) / (n * dt)))


def heading_velocity(vel_world: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World xy velocity ``[T, 2]`` in the robot's heading frame (yaw ``[T]``): forward, left."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * vel_world[:, 0] + s * vel_world[:, 1], -s * vel_world[:, 0] + c * vel_world[:, 1]], axis=1)


def yaw_of(quat_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = (quat_wxyz[..., i] for i in range(4))
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def tracking(t: np.ndarray, vel_world: np.ndarray, quat: np.ndarray, command, t_from: float = 2.0) -> dict:
    """Mean measured (vx, vy) in the heading frame and yaw rate after ``t_from``, against ``command``.

    The errors are of the means (a steady tracking bias), and ``rms_lin`` is the RMS over time of the
    1-s averaged planar velocity error (a gait's sway within a step is not an error).
    """
    t = np.asarray(t, float)
    dt = float(t[1] - t[0])
    yaw = np.unwrap(yaw_of(quat))
    v = heading_velocity(vel_world, yaw)
    keep = t >= t_from
    if keep.sum() < 2:
        return {"measured": None, "error_lin": None, "error_yaw": None, "rms_lin": None}
    yaw_rate = float((yaw[keep][-1] - yaw[keep][0]) / (t[keep][-1] - t[keep][0]))
    mean = v[keep].mean(axis=0)
    cmd = np.asarray(command, float)
    smooth = moving_average(v, int(round(1.0 / dt)))[keep]
    rms = float(np.sqrt(np.mean(np.sum((smooth - cmd[:2]) ** 2, axis=1))))
    return {"measured": [float(mean[0]), float(mean[1]), yaw_rate],
            "error_lin": float(np.linalg.norm(mean - cmd[:2])), "error_yaw": float(abs(yaw_rate - cmd[2])),
            "rms_lin": rms}
