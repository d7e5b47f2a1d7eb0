"""Output torques -> motor torques through BRUCE's mechanisms: ``u = J_m^T tau_out`` (virtual work).

Per leg, outputs (hip yaw, hip roll, hip pitch, knee, ankle) and motors (hip_yaw, hip_motor1,
hip_motor2, knee_motor, ankle_motor), composed along the chain as the builder composes them:

* hip yaw: direct drive;
* hip differential, eq. (1): ``(u1, u2) = J_d^T (tau_roll, tau_pitch)`` (constant J_d);
* five-bar, eqs. (2)-(4): its actuated joints are the knee (knee motor) and the ankle crank, so
  ``(u_knee, tau_crank) = J_5(q_knee, q_crank)^T (tau_knee, tau_ankle)``;
* four-bar, eqs. (5)-(8): the ankle motor drives the crank with ``dq_crank/dq_motor = 1/rho_4``,
  so ``u_ankle = tau_crank / rho_4(q_motor)``.

The nonlinear ratios use the measured crank and motor angles (the chain's real configuration).
Arms: direct drive.
"""

from __future__ import annotations

import numpy as np

from bruce_rl.mechanisms import differential
from bruce_rl.model.builder import LegKinematics


def leg_torque_matrix(kin: LegKinematics, q_knee: float, q_crank: float, q_ankle_motor: float) -> np.ndarray:
    """5x5 ``J_m^T`` of one leg: ``u_leg = T @ tau_out_leg`` (orders in the module docstring)."""
    T = np.zeros((5, 5))
    T[0, 0] = 1.0
    T[1:3, 1:3] = differential.jacobian(kin.differential).T    # rows motor1/2, cols roll/pitch
    J5 = kin.five_bar.jacobian(q_knee, q_crank)                  # d(knee, ankle)/d(knee, crank)
    dcrank_dmotor = kin.four_bar.jacobian(kin.four_bar.input_nominal_rad + q_ankle_motor)  # = 1/rho_4
    T[3, 3:5] = J5.T[0]                                          # knee motor
    T[4, 3:5] = dcrank_dmotor * J5.T[1]                          # ankle motor (through the four-bar)
    return T


def torque_matrix(kin: LegKinematics, qpos: np.ndarray, qposadr: dict) -> np.ndarray:
    """16x16 ``J_m^T`` (legs r, l, arms r, l) at configuration ``qpos``: ``u = T @ tau_out``."""
    T = np.eye(16)
    for k, s in enumerate(("r", "l")):
        T[5 * k:5 * k + 5, 5 * k:5 * k + 5] = leg_torque_matrix(
            kin, qpos[qposadr[f"knee_pitch_{s}"]], qpos[qposadr[f"ankle_crank_{s}"]],
            qpos[qposadr[f"ankle_motor_{s}"]])
    return T
