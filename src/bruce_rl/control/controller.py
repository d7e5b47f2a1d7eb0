"""BRUCE's model-based walking baseline behind a policy-like interface.

    ctrl = Controller().reset(model, data)          # once
    ctrl = controller.control(model, data, (vx, vy, yaw_rate))   # every physics step (500 Hz)

Each call: MuJoCo's position and velocity stages (kinematics, M, bias, constraint Jacobians of
``data``'s state; the whole ``mj_forward`` where the touch sensors are read, which need the contact forces),
reduced dynamics in output coordinates (:mod:`robot`), the footstep QP (:mod:`planner`) in
single support, the swing reference (:mod:`swing`), the whole-body QP (:mod:`wbc`), and the motor
torques ``u = J_m^T tau_out`` through the mechanisms (MuJoCo's moment arms by default, checked at
reset against the library's closed forms, :mod:`torque_map`).

Phases: ``stand`` (double support, CoM over the feet) -> ``shift`` (double support, the CoM moves
to the periodic gait's DCM offset over the first stance foot, at rest) -> ``walk`` (single
support, alternating; touchdown when the step's planned duration is over or when the swing foot
touches after half its swing). With ``walk=False`` the controller only stands (balance).

Actuation. BEARs are torque-controlled motors and the stock controller's QP outputs torques, so
the physically right model is a torque source per motor: :func:`torque_actuated` turns the
position servos of a model into motors (gain 1, no bias, ctrl range = the +-8 / +-5 N m force
range). On a model that keeps its position servos the controller instead sends the target
``q + (u + kv qd) / kp`` that makes the servo produce ``u`` (same step, same force limit).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time

import mujoco
import numpy as np

from bruce_rl.control.planner import FootstepPlanner, PlannerConfig, nominal_step, rot2
from bruce_rl.control.robot_state import SIDES, RobotIndex, Workspace, motor_jacobian_mujoco, reduced_state
from bruce_rl.control.swing import SwingConfig, quintic_step, swing_reference
from bruce_rl.control.torque_map import torque_matrix
from bruce_rl.control.wbc import Tasks, WbcConfig, WholeBodyQP
from bruce_rl.model.builder import LegKinematics
from bruce_rl.model.params import OG_BRUCE


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    planner: PlannerConfig = PlannerConfig()
    swing: SwingConfig = SwingConfig()
    wbc: WbcConfig = WbcConfig()
    walk: bool = True
    stand_time_s: float = 0.4          # ASSUMED: settle before the weight shift
    shift_time_s: float = 0.6          # ASSUMED
    kp_com: float = 60.0               # double-support CoM PD (1/s^2)
    kd_com: float = 16.0
    kp_height: float = 150.0
    kd_height: float = 25.0
    kp_base: float = 250.0
    kd_base: float = 30.0
    kp_swing: float = 800.0
    kd_swing: float = 56.0
    kp_swing_rot: float = 400.0
    kd_swing_rot: float = 40.0
    kd_stance: float = 20.0
    kp_posture: float = 40.0
    kd_posture: float = 6.0
    touchdown_force_n: float = 5.0
    touchdown_min_fraction: float = 0.5
    late_touchdown_s: float = 0.03     # ASSUMED: past T_max + this, switch support even without contact
    # Step-level velocity integrator: at each touchdown the CoM's mean velocity over the step is
    # compared with the command and the planner's nominal velocity is corrected. It absorbs the
    # steady bias that the LIPM leaves (angular momentum of the heavy swing leg, a finite foot),
    # which otherwise makes "in place" creep forward by several cm/s. ASSUMED gains.
    velocity_ki: float = 0.3
    velocity_bias_max: float = 0.15
    max_command: tuple[float, float, float] = (0.30, 0.15, 0.6)  # clip (vx, vy, yaw rate)
    # u = T tau_out with T from MuJoCo's actuator moment arms through G (``mujoco``: one 16 x 16
    # inverse) or from the mechanism library's closed forms (``library``); reset checks that both
    # agree (1e-14 measured), so the choice is speed alone (docs/mpc.md, "Real time")
    torque_map: str = "mujoco"

    def __post_init__(self) -> None:
        if self.torque_map not in ("mujoco", "library"):
            raise ValueError(f"torque_map must be mujoco or library, got {self.torque_map!r}")


def torque_actuated(model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``model`` whose actuators are torque sources (ctrl = force, within the force range)."""
    m = copy.deepcopy(model)
    for i in range(m.nu):
        lim = m.actuator_forcerange[i].copy()
        m.actuator_gainprm[i] = 0.0
        m.actuator_gainprm[i, 0] = 1.0
        m.actuator_biasprm[i] = 0.0
        m.actuator_biastype[i] = mujoco.mjtBias.mjBIAS_NONE
        m.actuator_gaintype[i] = mujoco.mjtGain.mjGAIN_FIXED
        m.actuator_ctrlrange[i] = lim
    return m


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector of ``R`` (axis * angle)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, R.ravel())
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, quat, 1.0)
    return v


def _yaw(R: np.ndarray) -> float:
    return float(np.arctan2(R[1, 0], R[0, 0]))


def _rotz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class Controller:
    """Footstep MPC + whole-body QP at the physics rate. ``control`` returns ``data.ctrl``-ready values."""

    def __init__(self, config: ControllerConfig = ControllerConfig(), kinematics: LegKinematics | None = None):
        self.cfg = config
        self.kin = kinematics or LegKinematics(OG_BRUCE)
        self.last_compute_s = 0.0
        self.last = None

    # ------------------------------------------------------------------ setup
    def reset(self, model: mujoco.MjModel, data: mujoco.MjData) -> "Controller":
        self.idx = idx = RobotIndex.from_model(model)
        self.ws = Workspace(model, idx)
        self._cmd_max = np.asarray(self.cfg.max_command, float)
        mujoco.mj_forward(model, data)
        rs = reduced_state(model, data, idx, ws=self.ws)
        T = torque_matrix(self.kin, data.qpos, idx.qposadr)
        D = motor_jacobian_mujoco(model, data, idx, rs.G)
        err = np.abs(T @ D.T - np.eye(len(T))).max()
        if err > 1e-6:
            raise ValueError(f"the mechanism library's torque map disagrees with the model's transmissions "
                             f"(max |J_m^T D^T - I| = {err:.2e}): build the model with bruce_rl.model.build "
                             f"and all mechanisms closed, and pass the same LegKinematics to Controller")
        self.torque_mode = bool(np.all(model.actuator_biastype[idx.actuators] == mujoco.mjtBias.mjBIAS_NONE))
        if not self.torque_mode:
            self.kp = model.actuator_gainprm[idx.actuators, 0].copy()
            self.kv = -model.actuator_biasprm[idx.actuators, 2].copy()
        self.u_max = model.actuator_forcerange[idx.actuators, 1].copy()
        self._omega = self.cfg.planner.omega
        self.planner = FootstepPlanner(self.cfg.planner)
        self.wbc = WholeBodyQP(idx.n_red, idx.act_red, self.u_max, self.cfg.wbc)
        self.dt = model.opt.timestep
        self.t = 0.0
        self.G_prev = rs.G
        # qpos address of each actuated output (a hinge: one address per dof)
        self._act_qpos = np.array([model.jnt_qposadr[model.dof_jntid[idx.red_dofs[k]]] for k in idx.act_red])
        self.q_nom = data.qpos[self._act_qpos].copy()
        self.heading = _yaw(rs.R_base)
        self.ground_z = float(min(rs.foot_pos[s][2] for s in SIDES))
        self.phase = "stand" if self.cfg.walk else "stand_only"
        self.stance = "r"            # first stance foot
        self.step_t = 0.0
        self.stance_yaw = self.heading
        self.swing_start = None
        self.swing_target = None
        self.plan = None
        self._ticks = 0
        self.steps_taken = 0
        self.com0 = rs.com.copy()
        self.shift_from = None
        self.v_bias = np.zeros(2)
        return self

    @property
    def stance_feet(self) -> dict[str, bool]:
        """The feet the controller stands on now: both until it walks, then its stance foot."""
        return {s: self.phase != "walk" or s == self.stance for s in SIDES}

    @property
    def fallbacks(self) -> dict[str, dict[str, int]]:
        """Solves that fell back (planner.py, wbc.py), by QP and solver status."""
        return {"planner": dict(self.planner.fallbacks), "wbc": dict(self.wbc.fallbacks)}

    # ------------------------------------------------------------------ one tick
    def control(self, model: mujoco.MjModel, data: mujoco.MjData, command=(0.0, 0.0, 0.0),
                touch: dict[str, float] | None = None) -> np.ndarray:
        """``data``: the simulator's (true state) or the estimator's; ``touch``: the feet's contact
        (N, in place of the touch sensors: the estimator's contact estimate)."""
        t0 = time.perf_counter()
        cfg, idx = self.cfg, self.idx
        cmd = np.minimum(np.maximum(np.asarray(command, float), -self._cmd_max), self._cmd_max)
        if touch is None:     # the touch sensors need the contact forces: the whole forward pass
            mujoco.mj_forward(model, data)
        else:                 # everything else comes from the position and velocity stages
            mujoco.mj_fwdPosition(model, data)
            mujoco.mj_fwdVelocity(model, data)
        rs = reduced_state(model, data, idx, self.G_prev, self.ws)
        t_model = time.perf_counter()
        self.planner.last_compute_s = 0.0
        if touch is not None:
            rs.touch = dict(touch)
        self.G_prev = rs.G
        stance = {s: True for s in SIDES}
        swing_acc = {}
        com_acc = np.zeros(3)
        cop = None
        if self.phase in ("stand", "stand_only", "shift"):
            com_acc[:2] = self._standing_com_acc(rs, cmd)
        if self.phase == "walk":    # also on the tick the shift ends
            com_acc[:2], cop, ground_z = self._walking(rs, cmd, stance, swing_acc)
        else:
            ground_z = float(min(rs.foot_pos[s][2] for s in SIDES))
        tasks = self._tasks(model, data, rs, com_acc, ground_z, stance, swing_acc, cop)
        t_tasks = time.perf_counter()
        if cfg.torque_map == "mujoco":
            T = np.linalg.inv(motor_jacobian_mujoco(model, data, idx, rs.G, self.ws.moment)).T
        else:
            T = torque_matrix(self.kin, data.qpos, idx.qposadr)
        t_map = time.perf_counter()
        sol = self.wbc.solve(rs, tasks, T)
        ctrl = self._ctrl(data, np.minimum(np.maximum(sol.u, -self.u_max), self.u_max))
        self.last = dict(solution=sol, tasks=tasks, T=T, rs=rs)
        self.t += self.dt
        self._ticks += 1
        if self.phase == "walk":
            self.step_t += self.dt
        end = time.perf_counter()
        self.last_compute_s = end - t0
        # where the tick's time went (benchmarks/mpc.py): the footstep QP inside the gait logic
        planner = self.planner.last_compute_s
        self.last_timing = {"model": t_model - t0, "planner": planner, "gait_and_tasks": t_tasks - t_model - planner,
                            "torque_map": t_map - t_tasks, "wbc": end - t_map}
        return ctrl

    def _standing_com_acc(self, rs, cmd: np.ndarray) -> np.ndarray:
        """CoM (x, y) acceleration on both feet: over their midpoint, or shifting over the first
        stance foot; moves on to the shift, then the walk, when their times are up."""
        cfg = self.cfg
        if self.phase == "shift":
            s_frac = min(self.t - cfg.stand_time_s, cfg.shift_time_s) / cfg.shift_time_s
            blend = 0.5 - 0.5 * np.cos(np.pi * s_frac)
            target = (1 - blend) * self.shift_from + blend * self.shift_to
        else:
            target = (0.5 * (rs.foot_pos["r"] + rs.foot_pos["l"]))[:2]
        acc = cfg.kp_com * (target - rs.com[:2]) - cfg.kd_com * rs.com_vel[:2]
        if self.phase == "stand" and self.t >= cfg.stand_time_s:
            self.phase = "shift"
            self.shift_from = rs.com[:2].copy()
            u0 = rs.foot_pos[self.stance][:2]
            # DCM at rest over the periodic offset of the stance foot: the first step starts periodic
            _, b0 = nominal_step(cfg.planner, cmd * 0.0, self.heading, left_lands=self.stance == "l")
            self.shift_to = u0 + b0
        elif self.phase == "shift" and self.t >= cfg.stand_time_s + cfg.shift_time_s:
            self.phase = "walk"
            self._start_swing(rs)
        return acc

    def _walking(self, rs, cmd: np.ndarray, stance: dict, swing_acc: dict) -> tuple[np.ndarray, np.ndarray, float]:
        """One tick of a step: replan the footholds, track the swing foot (``swing_acc``, ``stance``
        updated), land it. Returns the CoM (x, y) acceleration, the CoP and the stance foot's height."""
        cfg = self.cfg
        w = self._omega
        sw = "l" if self.stance == "r" else "r"
        u0 = rs.foot_pos[self.stance][:2]
        xi = rs.com[:2] + rs.com_vel[:2] / w
        cmd_plan = cmd.copy()
        cmd_plan[:2] += self.v_bias
        # the footstep QP at its own rate (planner.replan_ticks; stock: every tick), and at each step's start
        if self.plan is None or self.step_t == 0.0 or self._ticks % cfg.planner.replan_ticks == 0:
            self.plan = self.planner.plan(u0, self.stance == "l", xi, self.step_t, cmd_plan, self.stance_yaw)
        frac = self.step_t / max(self.plan.duration, 1e-3)
        if frac < 1.0 - cfg.swing.freeze_fraction or self.swing_target is None:
            self.swing_target = self.plan.steps[0].copy()
            self.swing_yaw = float(self.plan.yaws[0])
        ground = rs.foot_pos[self.stance][2]
        # vertical profile from the step's phase; horizontal reference replanned as a quintic
        # from its own state to the (moving) foothold over the time left (swing.quintic_step)
        p, v, a = swing_reference(cfg.swing, self.swing_start, self.swing_target, ground, self.step_t,
                                  self.plan.duration)
        self.swing_ref = quintic_step(*self.swing_ref, self.swing_target, self.plan.duration - self.step_t,
                                      self.dt)
        p[:2], v[:2], a[:2] = self.swing_ref
        lin = a + cfg.kp_swing * (p - rs.foot_pos[sw]) + cfg.kd_swing * (v - rs.foot_vel[sw][:3])
        R_des = _rotz(self.swing_yaw)
        ang = cfg.kp_swing_rot * _rotvec(R_des @ rs.foot_R[sw].T) - cfg.kd_swing_rot * rs.foot_vel[sw][3:]
        swing_acc[sw] = np.concatenate((lin, ang))
        stance[sw] = False
        com_acc = w**2 * (rs.com[:2] - u0)       # LIPM: the CMP sits on the stance foot
        touched = rs.touch[sw] > cfg.touchdown_force_n and frac > cfg.touchdown_min_fraction
        late = self.step_t >= cfg.planner.step_time_max_s + cfg.late_touchdown_s
        if touched or late:  # late: the foot is pressed down (swing.py), count it as landed
            v_step = rot2(self.stance_yaw).T @ (rs.com[:2] - self.step_com0) / max(self.step_t, 1e-3)
            self.v_bias = np.clip(self.v_bias + cfg.velocity_ki * (cmd[:2] - v_step),
                                  -cfg.velocity_bias_max, cfg.velocity_bias_max)
            self._touchdown(rs, sw)
        return com_acc, u0, ground

    def _tasks(self, model, data, rs, com_acc: np.ndarray, ground_z: float, stance: dict, swing_acc: dict,
               cop) -> Tasks:
        """The whole-body QP's tasks: CoM height over the ground, base orientation, stance feet held, posture."""
        cfg, idx = self.cfg, self.idx
        com_acc[2] = cfg.kp_height * (ground_z + cfg.planner.com_height_m - rs.com[2]) - cfg.kd_height * rs.com_vel[2]
        base_yaw = self.stance_yaw if self.phase != "walk" else 0.5 * (self.stance_yaw + getattr(self, "swing_yaw", self.stance_yaw))
        base_acc = cfg.kp_base * _rotvec(_rotz(base_yaw) @ rs.R_base.T) - cfg.kd_base * rs.w_base
        stance_acc = -cfg.kd_stance * rs.contact_vel    # toe, heel of each foot (the force order)
        q_act = data.qpos[self._act_qpos]
        posture = cfg.kp_posture * (self.q_nom - q_act) - cfg.kd_posture * rs.qd[idx.act_red]
        return Tasks(com_acc=com_acc, base_ang_acc=base_acc, stance=stance, stance_acc=stance_acc,
                     swing_acc=swing_acc, posture_acc=posture, cop=cop)

    def _ctrl(self, data: mujoco.MjData, u: np.ndarray) -> np.ndarray:
        """``data.ctrl`` with the motors' torques ``u``: as they are, or as position targets of the servos."""
        idx = self.idx
        ctrl = np.array(data.ctrl, copy=True)
        if self.torque_mode:
            ctrl[idx.actuators] = u
        else:
            L = data.actuator_length[idx.actuators]
            V = data.actuator_velocity[idx.actuators]
            ctrl[idx.actuators] = L + (u + self.kv * V) / self.kp
        return ctrl

    # ------------------------------------------------------------------ gait events
    def _start_swing(self, rs) -> None:
        sw = "l" if self.stance == "r" else "r"
        self.swing_start = rs.foot_pos[sw].copy()
        self.swing_ref = (self.swing_start[:2].copy(), np.zeros(2), np.zeros(2))
        self.step_com0 = rs.com[:2].copy()
        self.swing_target = None
        self.step_t = 0.0

    def _touchdown(self, rs, sw: str) -> None:
        self.stance = sw
        self.stance_yaw = self.swing_yaw
        self.steps_taken += 1
        self._start_swing(rs)
