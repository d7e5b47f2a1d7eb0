r"""Cable/bevel differential: two motors drive two output joints (paper §III-A, eq. 1).

    [q̇_roll ]        1       [ρ_L   ρ_R] [q̇_L]
    [q̇_pitch]  =  -------  [ρ_L  -ρ_R] [q̇_R]                                     (1)
                 ρ_L + ρ_R

The map is linear, so it holds at the position level too (all angles zero together) and it has a
single assembly branch. Its Jacobian ``J = d(q_roll, q_pitch)/d(q_L, q_R)`` is the constant matrix
above; the torque map is ``tau_motor = J^T tau_out``; ``det J = -2 ρ_L ρ_R / (ρ_L + ρ_R)^2`` never
vanishes for positive ratios, so the differential has no singularity.

In MuJoCo the two motors are rotor joints on the parent body and eq. (1) becomes two residual
tendons ``(ρ_L q_L + ρ_R q_R)/(ρ_L + ρ_R) - q_roll`` and ``(ρ_L q_L - ρ_R q_R)/(ρ_L + ρ_R) - q_pitch``
held at zero by tendon equality constraints, whose deadband (rad of output) is the backlash.
When the differential is not simulated as a closed chain it is replaced by its ideal mapping: each
motor's actuator acts on a fixed tendon ``q_motor = (J^{-1} q_out)_i`` over the output joints, which
applies exactly ``tau_out = J^{-T} tau_motor``, and the rotor inertia moves to that tendon's
armature (reflected inertia ``J^{-T} I_m J^{-1}``).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from bruce_rl.mechanisms import mjcf
from bruce_rl.mechanisms.backlash import ConstraintSoftness


@dataclasses.dataclass(frozen=True)
class DifferentialParams:
    """Gear ratios between the left/right drive gears and the idler (eq. 1). OG BRUCE: equal."""

    rho_l: float = 1.0
    rho_r: float = 1.0

    def __post_init__(self) -> None:
        for name in ("rho_l", "rho_r"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"differential.{name} must be a finite ratio > 0 (valid range (0, inf)), "
                                 f"got {value!r}")


def jacobian(params: DifferentialParams) -> np.ndarray:
    """``J`` of eq. (1): rows (roll, pitch), columns (motor L, motor R)."""
    s = params.rho_l + params.rho_r
    return np.array([[params.rho_l, params.rho_r], [params.rho_l, -params.rho_r]]) / s


def forward(params: DifferentialParams, q_motor: np.ndarray) -> np.ndarray:
    """Motor angles ``(q_L, q_R)`` -> outputs ``(q_roll, q_pitch)``; works on ``[..., 2]``."""
    return np.asarray(q_motor, dtype=float) @ jacobian(params).T


def inverse(params: DifferentialParams, q_out: np.ndarray) -> np.ndarray:
    """Outputs ``(q_roll, q_pitch)`` -> motor angles ``(q_L, q_R)``."""
    return np.asarray(q_out, dtype=float) @ np.linalg.inv(jacobian(params)).T


def motor_torques(params: DifferentialParams, tau_out: np.ndarray) -> np.ndarray:
    """Output torques ``(tau_roll, tau_pitch)`` -> motor torques: ``tau_m = J^T tau_out``."""
    return np.asarray(tau_out, dtype=float) @ jacobian(params)


def output_torques(params: DifferentialParams, tau_motor: np.ndarray) -> np.ndarray:
    """Motor torques -> output torques: ``tau_out = J^{-T} tau_m``."""
    return np.asarray(tau_motor, dtype=float) @ np.linalg.inv(jacobian(params))


def singularity_measure(params: DifferentialParams) -> float:
    """``|det J|`` normalised to 1 for equal ratios; constant, > 0 for any valid ratios."""
    return float(abs(np.linalg.det(jacobian(params))) / 0.5)


@dataclasses.dataclass(frozen=True)
class DifferentialNames:
    """MuJoCo names of one differential instance."""

    motor_l: str
    motor_r: str
    roll: str
    pitch: str
    eq_roll: str
    eq_pitch: str


def add_closed(spec: mujoco.MjSpec, params: DifferentialParams, names: DifferentialNames,
               motor_parent: mujoco.MjsBody, motor_pos: np.ndarray, motor_axis: np.ndarray,
               motor_dyn: mjcf.JointDynamics, softness: ConstraintSoftness) -> None:
    """Add the two rotor bodies/joints and the two coupling constraints of eq. (1).

    The output joints ``names.roll``/``names.pitch`` must already exist in ``spec``.
    """
    for motor in (names.motor_l, names.motor_r):
        body = mjcf.add_link_body(motor_parent, motor, motor_pos)
        mjcf.add_hinge(body, motor, motor_axis, motor_dyn)
    j = jacobian(params)
    for row, out, eq_name in ((0, names.roll, names.eq_roll), (1, names.pitch, names.eq_pitch)):
        tendon = f"{eq_name}_residual"
        mjcf.add_fixed_tendon(spec, tendon, {names.motor_l: j[row, 0], names.motor_r: j[row, 1], out: -1.0})
        mjcf.add_tendon_equality(spec, eq_name, tendon, softness)


def add_ideal(spec: mujoco.MjSpec, params: DifferentialParams, names: DifferentialNames,
              motor_dyn: mjcf.JointDynamics) -> dict[str, str]:
    """Open differential: one motor tendon per motor over the output joints; returns motor -> tendon."""
    j_inv = np.linalg.inv(jacobian(params))
    tendons = {}
    for row, motor in enumerate((names.motor_l, names.motor_r)):
        tendon = f"{motor}_transmission"
        mjcf.add_fixed_tendon(spec, tendon, {names.roll: j_inv[row, 0], names.pitch: j_inv[row, 1]}, motor_dyn)
        tendons[motor] = tendon
    return tendons
