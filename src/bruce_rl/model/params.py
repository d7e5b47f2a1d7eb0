"""Published facts of OG BRUCE, the paper's robot: one place for every number of the model.

Sources (see ``shared/bruce-facts.md`` of the project, which gathers them):
  [paper]  Tanaka, Zhu, Wang, Liu, Hong, "Mechanical Intelligence-Aware Curriculum RL for Humanoids
           with Parallel Actuation" (§III, Table "Parameter specifications").
  [og]     the public ``og_bruce`` MuJoCo model (geometry, masses, inertias, actuator gains).
  [ww]     Westwood Robotics' public BRUCE firmware/calibration code and wiki (BEAR data, the
           differential and five-bar hardware mappings, the four-bar lengths).
Values marked ASSUMED are not published; they are named parameters a user can change.

Frames: every body frame is parallel to the base frame at q = 0 (x forward, y left, z up); joint
axes are given explicitly. Vectors are for the right leg/arm; the left side mirrors y.
The OG model's rotated link frames were mapped into these frames (OG x -> -z down the leg, OG y
-> +x for the shank and foot, OG roll-frame z -> +x for the thigh).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bruce_rl.mechanisms.differential import DifferentialParams
from bruce_rl.mechanisms.mjcf import JointDynamics


@dataclasses.dataclass(frozen=True)
class Inertial:
    mass: float
    com: tuple[float, float, float]
    diaginertia: tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class ServoParams:
    """A position servo and the joint dynamics it brings (armature = reflected rotor inertia)."""

    kp: float
    kv: float
    force_limit: float
    joint: JointDynamics


@dataclasses.dataclass(frozen=True)
class BruceParams:
    # --- physics options [og]: timestep 0.005 there; 0.002 here so that 10 substeps make the
    # paper's 20 ms policy step and the stiff closed-chain constraints stay stable.
    timestep_s: float = 0.002
    # [og] iterations 3, ls_iterations 5, impratio 10. Newton needs more than 3 iterations to
    # converge when a backlash deadband engages (measured: 3 diverges within 0.2 s of standing with
    # 0.5 deg of play; 10 is stable and averages ~4.5 iterations per step, as Newton stops early).
    # With 10 line-search iterations an unconverged step can leave a light coupler spinning and the
    # next step shows a 0.25-5 mm closure gap; 20 keeps it under 0.05 mm (measured, 5 s of noisy
    # standing; both stop early when converged).
    solver_iterations: int = 10
    solver_ls_iterations: int = 20
    solver: str = "newton"       # newton | cg | pgs
    jacobian: str = "auto"       # auto | dense | sparse (auto: dense below 60 dofs)
    warmstart: bool = True
    impratio: float = 10.0
    # The floating robot is one kinematic tree and so one constraint island: MuJoCo's island
    # discovery (mj_island, on by default) splits nothing and costs 5 % of a walking step's
    # instructions (callgrind: docs/benchmarks.md); off, its steps are bit-identical (a fixed-base
    # model's trees are then solved together: docs/model.md). [og]: on.
    islands: bool = False

    # --- base [og]
    base: Inertial = Inertial(1.02819, (0.02325, -0.00013, 0.07844), (0.010858, 0.006859, 0.005915))
    #: [og] 0.5 kg box inside the torso, used there (and here) to randomise the COM.
    payload: Inertial = Inertial(0.5, (0.02, 0.0, -0.1), (8.3e-4, 8.3e-4, 8.3e-4))
    imu_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # ASSUMED: IMU at the base frame origin

    # --- leg geometry [og], right leg, metres
    hip_pos: tuple[float, float, float] = (0.029801, -0.0758555, -0.0384375)
    knee_pos: tuple[float, float, float] = (-0.0075, 0.0, -0.174817)     # thigh 0.1750 m
    ankle_pos: tuple[float, float, float] = (0.0503411, 0.0, -0.1618)    # shank 0.16945 m, bent 17.3 deg
    # Foot [og]: capsule r 0.01, half-length 0.037 along x, sole 0.025 below the ankle, spanning
    # -0.024..+0.050 m about the ankle; toe/heel contact points at +0.05/-0.032.
    foot_radius: float = 0.01
    foot_half_length: float = 0.037
    foot_center_x: float = 0.013
    sole_depth: float = 0.025
    toe_x: float = 0.05
    heel_x: float = -0.032
    foot_friction: tuple[float, float, float] = (1.0, 0.02, 0.01)  # [og]

    # --- leg masses [og]
    hip_yaw: Inertial = Inertial(0.73183, (0.0, 0.0, 0.0073), (0.0018184, 0.000549369, 0.0016741))
    hip_pitch: Inertial = Inertial(0.01436, (0.0, 0.0, 0.0), (9.8342e-07, 9.4912e-07, 5.4852e-07))
    thigh: Inertial = Inertial(0.76925, (-0.01343, -0.00193, -0.12175), (0.003032, 0.002841, 0.000428))
    shank: Inertial = Inertial(0.09227, (0.03979, 0.0, -0.049407), (3.46e-4, 3.40e-4, 4.46e-5))
    shank_left_mass: float = 0.09195
    foot: Inertial = Inertial(0.025, (0.0053931, 0.0, -0.014913), (1.6e-6, 2.12e-5, 2.03e-5))

    # --- arms [og]
    shoulder_pos: tuple[float, float, float] = (0.029801, -0.13225, 0.151062)
    upper_arm_len: float = 0.1145
    forearm_len: float = 0.12  # ASSUMED: visual/collision length only; the mass is what matters
    shoulder_pitch: Inertial = Inertial(0.08908, (0.0, -0.01353, 0.0), (1.6397e-05, 8.45928e-06, 1.54135e-05))
    upper_arm: Inertial = Inertial(0.03581, (0.0, -0.05766, 0.0), (6.66828e-05, 1.03399e-05, 6.63384e-05))
    forearm: Inertial = Inertial(0.09342, (0.0, -0.01939, 0.0), (6.6448e-05, 7.73303e-06, 6.49187e-05))

    # --- joint limits [og], rad (right side; mirrored conventions make the left side equal)
    hip_yaw_range: tuple[float, float] = (-1.5708, 1.5708)
    hip_pitch_range: tuple[float, float] = (-0.43633, 2.4435)
    hip_roll_range: tuple[float, float] = (-0.95993, 0.95993)
    knee_range: tuple[float, float] = (0.0, 2.4435)
    ankle_range: tuple[float, float] = (-1.2566, 1.0472)
    shoulder_pitch_range: tuple[float, float] = (-3.1416, 3.1416)
    shoulder_roll_range: tuple[float, float] = (-1.4835, 1.8326)
    elbow_range: tuple[float, float] = (-2.0595, 1.5708)

    # --- actuators [og] / [ww]
    #: Koala BEAR in the OG sim: armature 0.0182 (the datasheet's reflected inertia is 0.00182 kg m^2;
    #: the OG sim, which the paper trained with, uses ten times that), kp 65, kv 0.9, +-8 Nm
    #: (hardware peak 10.5 Nm).
    bear: ServoParams = ServoParams(65.0, 0.9, 8.0, JointDynamics(0.0182, 1.10816751e-3, 6.59247142e-2))
    #: Dynamixel arm servos [og]: armature 0.045, damping 1.084, kp 21.1, +-5 Nm.
    dynamixel: ServoParams = ServoParams(21.1, 0.0, 5.0, JointDynamics(0.045, 1.084, 0.0))

    # --- parallel mechanisms
    #: Hip differential, eq. (1) [paper]; OG uses equal ratios [og].
    differential: DifferentialParams = DifferentialParams(1.0, 1.0)
    #: Five-bar [og]: shank 0.16945 m (chain 1, from the ankle_pos vector), foot lever 0.030 m,
    #: ankle crank 0.030 m coaxial with the knee (L_{5,0} = 0), coupler 0.1695 m. The crank and
    #: the foot lever point backwards (-x) at q = 0.
    five_bar_lever_m: float = 0.030
    five_bar_crank_m: float = 0.030
    five_bar_coupler_m: float = 0.1695
    #: Four-bar on the thigh, ASSUMED lengths from Westwood's BEAR homing-calibration script [ww]:
    #: crank (on the ankle motor) 0.0325, coupler 0.20479, rocker (on the ankle crank) 0.0245,
    #: ground (motor pivot to knee along the thigh) 0.204949 m. ASSUMED placement: the rocker
    #: points forward, perpendicular to the ground link, at the nominal pose (best transmission).
    four_bar_crank_m: float = 0.0325
    four_bar_coupler_m: float = 0.20479
    four_bar_rocker_m: float = 0.0245
    four_bar_ground_m: float = 0.204949
    #: Range of the ankle crank (foot pitch relative to the thigh, rad) the four-bar must cover.
    four_bar_output_range: tuple[float, float] = (-0.9, 1.35)

    #: Output torque at which a configured backlash deadband is exact (the static play under this
    #: load equals the deadband; see mechanisms/backlash.py): about the ankle torque of standing.
    backlash_reference_torque_nm: float = 1.0
    default_backlash_deg: tuple[tuple[str, float], ...] = (("differential", 0.1), ("five_bar", 0.5),
                                                           ("four_bar", 0.5))

    # --- poses [og]: joint (output) space
    #: Crouched standing pose ``home``: hip pitch 0.5, knee 1.2, ankle -0.7, shoulder roll 1.4.
    home: tuple[tuple[str, float], ...] = (("hip_pitch", 0.5), ("knee_pitch", 1.2), ("ankle_pitch", -0.7),
                                           ("shoulder_roll", 1.4))
    #: Straight stance ``home_st``: knee 0.4, ankle -0.4 (sole 0.407 m below the base).
    home_st: tuple[tuple[str, float], ...] = (("knee_pitch", 0.4), ("ankle_pitch", -0.4), ("shoulder_roll", 1.4))

    def total_mass(self) -> float:
        leg = self.hip_yaw.mass + self.hip_pitch.mass + self.thigh.mass + self.foot.mass
        arm = self.shoulder_pitch.mass + self.upper_arm.mass + self.forearm.mass
        return self.base.mass + self.payload.mass + 2 * leg + self.shank.mass + self.shank_left_mass + 2 * arm


def mirror(vec: tuple[float, float, float] | np.ndarray, side: str) -> np.ndarray:
    """Right-side vector -> ``side`` (``"r"`` or ``"l"``) by mirroring y."""
    v = np.array(vec, dtype=float)
    if side == "l":
        v[1] = -v[1]
    return v


OG_BRUCE = BruceParams()
