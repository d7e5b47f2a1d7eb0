"""The paper's reward terms (Table "Reward Term Formulations", §IV-C) as free functions.

Each term takes only the arrays it needs and returns a scalar per environment (no batch axis
here: the environment is vmapped). Penalties are returned with the sign of the table (negative
or zero); ``compute`` evaluates every term on one control step's ``Inputs`` and multiplies it by
its scale from the config (the environment logs each as ``reward/<name>``). Besides the table's
eleven rows the text names two more, "penalizing vertical motion" (``lin_vel_z``) and
"high-magnitude actions" (``action_magnitude``): thirteen in all.
A fourteenth, ``capture_point``, stands for the first stages' "penalize deviations in the center of
mass and body sway" (§IV-E), whose form the paper does not give; the final-stage table has no such
term, so its default weight is 0. A fifteenth, ``swing_load`` (not in the paper, weight 0 by
default), asks for the weight to leave the foot the gait clock swings. A sixteenth,
``foot_placement`` (not in the paper, weight 0 by default), pays a touchdown near where the
capture point asks the foot to land.

The gait terms' gates (``feet_air_time``, ``feet_phase``, ``stand_still``, and ``capture_point``'s,
which pays only while standing) are the table's
``|c| > eps`` generalised by ``gait.py`` (stepping in place ordered; stepping allowed after a push):
without step orders and with ``gait.push_hold_s`` 0 they are exactly the table's. The feet-phase
and swing-load terms also pay where the policy's own gait trigger runs the clock while a push
allows steps (``gait.trigger_hold_s``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from bruce_rl.env.config import RewardScales, RewardShape


# ---------------------------------------------------------------------- tracking and motion
def tracking_lin_vel(cmd_xy: jnp.ndarray, v_local_xy: jnp.ndarray, sigma: float) -> jnp.ndarray:
    """``exp(-|v_cmd - v_local|^2 / (2 sigma^2))``: planar base velocity in the heading frame."""
    return jnp.exp(-jnp.sum((cmd_xy - v_local_xy) ** 2) / (2.0 * sigma**2))


def tracking_ang_vel(cmd_yaw_rate: jnp.ndarray, yaw_rate: jnp.ndarray, sigma: float) -> jnp.ndarray:
    """``exp(-(w_cmd - w_base)^2 / (2 sigma^2))``."""
    return jnp.exp(-((cmd_yaw_rate - yaw_rate) ** 2) / (2.0 * sigma**2))


def low_pass(previous: jnp.ndarray, now: jnp.ndarray, dt: float, time_constant: float) -> jnp.ndarray:
    """One step of the first-order low-pass ``y += dt / (tau + dt) * (x - y)`` (backward Euler of
    ``tau y' = x - y``); ``tau`` 0 passes ``now`` through."""
    return previous + dt / (time_constant + dt) * (now - previous)


def lin_vel_z(v_local_z: jnp.ndarray) -> jnp.ndarray:
    """``-v_z^2``: vertical base motion (the text's "penalizing vertical motion")."""
    return -(v_local_z**2)


def ang_vel_xy(omega_local_xy: jnp.ndarray) -> jnp.ndarray:
    """``-|omega_xy|^2``: base roll and pitch rates."""
    return -jnp.sum(omega_local_xy**2)


def orientation(gravity_local: jnp.ndarray) -> jnp.ndarray:
    """``-|rot_up_xy|^2``: the horizontal part of the projected gravity (0 when upright)."""
    return -jnp.sum(gravity_local[:2] ** 2)


# ---------------------------------------------------------------------- control and smoothness
def torques(tau: jnp.ndarray) -> jnp.ndarray:
    """``-(|tau|_2 + |tau|_1)`` on the motor torques (actuator space: the energy the motors spend)."""
    return -(jnp.sqrt(jnp.sum(tau**2)) + jnp.sum(jnp.abs(tau)))


def action_rate(action: jnp.ndarray, last_action: jnp.ndarray) -> jnp.ndarray:
    """``-|a_t - a_{t-1}|^2``."""
    return -jnp.sum((action - last_action) ** 2)


def action_magnitude(action: jnp.ndarray) -> jnp.ndarray:
    """``-|a_t|^2`` (the text's "high-magnitude actions")."""
    return -jnp.sum(action**2)


# ---------------------------------------------------------------------- gait and foot contact
def feet_air_time(air_time: jnp.ndarray, first_contact: jnp.ndarray, gate: jnp.ndarray,
                  threshold_s: float) -> jnp.ndarray:
    """``1[|c| > eps] * sum (t_air - t_thresh) * 1[first contact]``: rewarded at touchdown while
    ``gate`` (the paper's ``|c| > eps``; here the gait ordered or allowed by a push: ``gait.py``)."""
    return gate.astype(air_time.dtype) * jnp.sum((air_time - threshold_s) * first_contact)


def foot_slip(foot_linvel: jnp.ndarray, foot_angvel: jnp.ndarray, contact: jnp.ndarray) -> jnp.ndarray:
    """``-(|v_foot|_2 + |w_foot|_2) * 1[contact]`` summed over the feet (arrays ``[n_feet, 3]``)."""
    speed = jnp.linalg.norm(foot_linvel, axis=-1) + jnp.linalg.norm(foot_angvel, axis=-1)
    return -jnp.sum(speed * contact)


def feet_phase(foot_z: jnp.ndarray, target_z: jnp.ndarray, ordered: jnp.ndarray, sigma: float) -> jnp.ndarray:
    """``1[|c| > eps] * exp(-|z_foot - r_z|^2 / (2 sigma^2))``: swing height against the gait phase,
    while the gait is ``ordered`` (the paper's ``|c| > eps``, or stepping in place: ``gait.ordered``)."""
    return ordered.astype(foot_z.dtype) * jnp.exp(-jnp.sum((foot_z - target_z) ** 2) / (2.0 * sigma**2))


def swing_load(foot_force: jnp.ndarray, phase: jnp.ndarray, ordered: jnp.ndarray, weight: jnp.ndarray) -> jnp.ndarray:
    """``-1[gait ordered] * sum_f 1[f in swing] * F_f / (m g)``: the load left on a foot the clock
    swings (not in the paper). It falls as the weight shifts to the stance foot, before the swing
    foot leaves the floor, where the feet-phase reward still pays nothing."""
    swing = (jnp.sin(phase) > 0.0).astype(foot_force.dtype)
    return -ordered.astype(foot_force.dtype) * jnp.sum(swing * foot_force) / weight


def phase_swing_height(phase: jnp.ndarray, swing_height_m: float) -> jnp.ndarray:
    """Target foot height ``r_z`` for gait phases in [0, 2 pi): a smooth bump in the swing half.

    ``phase`` has one entry per foot; the first half of the cycle is swing (height rises and falls
    as ``h sin(phase)``), the second half stance (height 0).
    """
    return jnp.where(jnp.sin(phase) > 0.0, swing_height_m * jnp.sin(phase), 0.0)


# ---------------------------------------------------------------------- posture and termination
def stand_still(q: jnp.ndarray, q_default: jnp.ndarray, idle: jnp.ndarray) -> jnp.ndarray:
    """``-1[|c| < eps] * |q - q_default|_1`` (the table's magnitude, with the penalty's sign), while
    ``idle``: the paper's ``|c| < eps``; here, no gait ordered and no push allowing steps (``gait.py``)."""
    return -idle.astype(q.dtype) * jnp.sum(jnp.abs(q - q_default))


def capture_point(com_xy: jnp.ndarray, com_vel_xy: jnp.ndarray, com_height: jnp.ndarray,
                  support_xy: jnp.ndarray, sigma: float) -> jnp.ndarray:
    """``exp(-|xi - p_support|^2 / (2 sigma^2))`` with the instantaneous capture point
    ``xi = p_com + v_com / omega_0``, ``omega_0 = sqrt(g / h_com)`` (linear inverted pendulum).

    One term for both of the first stages' aims: the CoM over the feet (deviation) and no CoM
    velocity (sway). A CoM at rest over the support centre scores 1; a kick of speed v moves
    ``xi`` by ``v / omega_0`` at once, so the reward reacts before the robot has tilted.
    """
    xi = capture_point_xy(com_xy, com_vel_xy, com_height)
    return jnp.exp(-jnp.sum((xi - support_xy) ** 2) / (2.0 * sigma**2))


def capture_point_xy(com_xy: jnp.ndarray, com_vel_xy: jnp.ndarray, com_height: jnp.ndarray) -> jnp.ndarray:
    """The instantaneous capture point ``p_com + v_com / sqrt(g / h_com)`` (height floored at 5 cm)."""
    return com_xy + com_vel_xy / jnp.sqrt(9.81 / jnp.maximum(com_height, 0.05))


def foot_placement(foot_xy: jnp.ndarray, first_contact: jnp.ndarray, target_xy: jnp.ndarray, gate: jnp.ndarray,
                   sigma: float) -> jnp.ndarray:
    """``1[gate] * sum_f 1[touchdown_f] exp(-|p_f - p*_f|^2 / (2 sigma^2))`` (not in the paper): a
    touchdown near its target ``p*_f = xi + R(yaw) o_f`` (``placement_targets``) pays up to 1. At rest
    the target is the foot's own standing place; after a push it lies ``v / omega_0`` ahead of it,
    where a step stops the push (the capture point, Pratt et al. 2006)."""
    d2 = jnp.sum((foot_xy - target_xy) ** 2, axis=-1)
    return gate.astype(foot_xy.dtype) * jnp.sum(first_contact * jnp.exp(-d2 / (2.0 * sigma**2)))


def placement_targets(capture_xy: jnp.ndarray, forward_xy: jnp.ndarray, offsets: jnp.ndarray) -> jnp.ndarray:
    """``[2, 2]``: each foot's landing target, the capture point plus the foot's standing offset from
    the CoM (``offsets [2, 2]``, heading frame) turned to the heading ``forward_xy`` (a unit vector)."""
    return capture_xy + offsets @ heading_rotation(forward_xy).T


def heading_rotation(forward_xy: jnp.ndarray) -> jnp.ndarray:
    """``[2, 2]``: the rotation from the heading frame to the world's, for the heading ``forward_xy``."""
    c, s = forward_xy[0], forward_xy[1]
    return jnp.array([[c, -s], [s, c]])


def termination(done: jnp.ndarray, step: jnp.ndarray, max_steps: int) -> jnp.ndarray:
    """``-1[done and t < t_max]``: an early end (a fall), not the time limit."""
    return -jnp.logical_and(done, step < max_steps).astype(jnp.float32)


TERMS = ("tracking_lin_vel", "tracking_ang_vel", "lin_vel_z", "ang_vel_xy", "orientation", "torques",
         "action_rate", "action_magnitude", "feet_air_time", "foot_slip", "feet_phase", "stand_still", "termination",
         "capture_point", "swing_load", "foot_placement")


class Inputs(NamedTuple):
    """What the terms read after one control step of one environment (``LocomotionEnv.step``)."""

    command: jnp.ndarray        # [3] vx, vy, yaw rate the step followed
    tracked: jnp.ndarray        # [3] the base's vx, vy (IMU frame) and yaw rate the tracking terms compare
    base_linvel: jnp.ndarray    # [3] IMU frame
    base_angvel: jnp.ndarray    # [3] IMU frame
    gravity: jnp.ndarray        # [3] projected gravity, true orientation
    motor_forces: jnp.ndarray   # [nu]
    q_motor: jnp.ndarray        # [nu]
    q_nom: jnp.ndarray          # [nu]
    action: jnp.ndarray         # [nu] clipped to [-1, 1]
    last_action: jnp.ndarray    # [nu]
    contact: jnp.ndarray        # [2] 1 where a foot touches
    first_contact: jnp.ndarray  # [2] 1 on a touchdown
    air_time: jnp.ndarray       # [2] s since each foot's last contact, this step included
    foot_linvel: jnp.ndarray    # [2, 3]
    foot_angvel: jnp.ndarray    # [2, 3]
    foot_z: jnp.ndarray         # [2]
    phase: jnp.ndarray          # [2] gait phase of each foot after the step, rad
    ordered: jnp.ndarray        # the gait ordered: command above epsilon or stepping in place (gait.ordered)
    pushed: jnp.ndarray         # a large kick allows stepping (gait.push_timer)
    foot_force: jnp.ndarray     # [2] normal force on each sole, N (touch sensors)
    weight: jnp.ndarray         # the robot's weight m g, N
    failed: jnp.ndarray         # fell or diverged
    step: jnp.ndarray           # steps of the episode, this one included
    balance: tuple              # (com_xy, com_vel_xy, com_height, support_xy): ``LocomotionEnv.balance_state``
    triggered: jnp.ndarray = False   # the policy's gait trigger runs the clock (gait.trigger_timer)
    placement: tuple = ()       # (foot_xy [2, 2], target_xy [2, 2]): ``placement_targets``; () where unscored


def compute(x: Inputs, scales: RewardScales, shape: RewardShape, episode_steps: int) -> dict:
    """Every term of ``TERMS`` (in that order) times its scale."""
    # the capture point: standing only (stepping moves the CoM over one foot, away from the feet's
    # midpoint); after a push also where capture_point_pushed_sigma_m > 0, wider: the feet stepped under it
    pushed_cp = x.pushed & (shape.capture_point_pushed_sigma_m > 0)
    cp_sigma = jnp.where(pushed_cp, shape.capture_point_pushed_sigma_m, shape.capture_point_sigma_m)
    # stepping on the clock: ordered, or the policy's own trigger while a push allows steps (gait.py)
    clocked = x.ordered | (x.pushed & x.triggered)
    terms = {
        "tracking_lin_vel": tracking_lin_vel(x.command[:2], x.tracked[:2], shape.tracking_sigma),
        "tracking_ang_vel": tracking_ang_vel(x.command[2], x.tracked[2], shape.tracking_sigma),
        "lin_vel_z": lin_vel_z(x.base_linvel[2]),
        "ang_vel_xy": ang_vel_xy(x.base_angvel[:2]),
        "orientation": orientation(x.gravity),
        "torques": torques(x.motor_forces),
        "action_rate": action_rate(x.action, x.last_action),
        "action_magnitude": action_magnitude(x.action),
        "feet_air_time": feet_air_time(x.air_time, x.first_contact, x.ordered | x.pushed, shape.air_time_threshold_s),
        "foot_slip": foot_slip(x.foot_linvel, x.foot_angvel, x.contact),
        "feet_phase": feet_phase(x.foot_z, phase_swing_height(x.phase, shape.swing_height_m), clocked,
                                 shape.feet_phase_sigma),
        "stand_still": stand_still(x.q_motor, x.q_nom, ~x.ordered & ~x.pushed),
        "termination": termination(x.failed, x.step, episode_steps),
        "capture_point": (~x.ordered & (~x.pushed | pushed_cp)) * capture_point(*x.balance, cp_sigma),
        "swing_load": swing_load(x.foot_force, x.phase, clocked, x.weight),
        # touchdowns while the gait runs or a push allows steps: where the capture point asks
        "foot_placement": (foot_placement(x.placement[0], x.first_contact, x.placement[1], x.ordered | x.pushed,
                                          shape.foot_placement_sigma_m) if x.placement else jnp.zeros(())),
    }
    return {k: terms[k] * getattr(scales, k) for k in TERMS}
