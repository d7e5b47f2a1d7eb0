"""Whole-body QP in output coordinates: accelerations + toe/heel forces -> output and motor torques.

Westwood's stock low level is a QP at 500 Hz over the joint accelerations and toe/heel contact
forces, friction 0.5, normal force up to 100 N (shared/bruce-facts.md). Here:

    x = (qdd, f),  qdd: 22 reduced accelerations (base 6, leg outputs 10, arms 6)
                    f:   world-frame forces at toe and heel of each foot (4 x 3)
    min  sum_k w_k |A_k qdd - a_k|^2 + reg            (tasks: CoM, torso orientation, stance points,
                                                        swing foot pose, posture)
    s.t. M_b qdd + h_b = J_cb^T f                     (unactuated base rows of the dynamics)
         |f_x|, |f_y| <= mu/sqrt(2) f_z               (pyramid inscribed in the friction cone)
         0 <= f_z <= f_max on stance feet, f = 0 on swing feet
         -u_max <= T (M_a qdd + h_a - J_ca^T f) <= u_max   (motor torque limits through J_m^T = T)

``tau_out = M_a qdd + h_a - J_ca^T f`` are the output-space joint torques; ``u = T tau_out`` are
the 16 motor torques. The torque limits are imposed on the motors, where the BEAR's current limit
acts, not on the outputs (the differential shares two motors between roll and pitch).

A solve that returns no solution (invalid or infeasible data, the iteration cap: qp.py) is no
crash: the motors keep the last solution's torques for the tick (zero before any), and
``fallbacks`` counts it by the solver's status.
Task-space accelerations drop the ``Jdot qd`` terms (slow walking; the feedback absorbs them).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bruce_rl.control import qp
from bruce_rl.control.robot_state import SIDES, ReducedState

POINTS = ("toe", "heel")


@dataclasses.dataclass(frozen=True)
class WbcConfig:
    friction: float = 0.5              # stock controller's friction coefficient
    normal_force_max_n: float = 100.0  # stock controller's normal force bound
    w_com: tuple[float, float, float] = (300.0, 300.0, 300.0)
    w_base: float = 10.0
    w_stance: float = 1000.0
    w_swing_pos: float = 300.0
    w_swing_rot: float = 10.0
    w_posture_leg: float = 0.05
    w_posture_arm: float = 1.0
    w_cop: float = 1e4
    w_qdd: float = 1e-4
    w_force: float = 1e-4
    eps: float = 1e-6
    max_iter: int = 1000
    # stock: OSQP; ours: DAQP, the same solution 10 x faster (control/qp.py, docs/mpc.md "Real time")
    solver: str = "daqp"


@dataclasses.dataclass
class Tasks:
    com_acc: np.ndarray                 # 3
    base_ang_acc: np.ndarray            # 3 (world)
    stance: dict                        # side -> bool
    stance_acc: dict                    # side -> {"toe": 3, "heel": 3} (usually -Kd v)
    swing_acc: dict                     # side -> 6 (linear of the sole site, angular of the foot)
    posture_acc: np.ndarray             # 16, actuated outputs
    cop: np.ndarray | None = None       # desired centre of pressure (xy) in single support


@dataclasses.dataclass
class WbcSolution:
    qdd: np.ndarray
    forces: np.ndarray       # (12,) toe_r, heel_r, toe_l, heel_l, xyz each
    tau_out: np.ndarray      # 16 output-space torques
    u: np.ndarray            # 16 motor torques
    status: str


def force_slice(side: str, point: str) -> slice:
    k = 2 * SIDES.index(side) + POINTS.index(point)
    return slice(3 * k, 3 * k + 3)


class WholeBodyQP:
    def __init__(self, n_red: int, act_red: np.ndarray, u_max: np.ndarray, cfg: WbcConfig = WbcConfig()):
        self.cfg = cfg
        self.nr = n_red
        self.nf = 12
        self.n = n_red + self.nf
        self.act = np.asarray(act_red)
        self.u_max = np.asarray(u_max, float)
        mu = cfg.friction / np.sqrt(2.0)
        F = np.zeros((16, self.nf))
        for k in range(4):
            for j, (axis, sign) in enumerate(((0, 1), (0, -1), (1, 1), (1, -1))):
                F[4 * k + j, 3 * k + axis] = sign
                F[4 * k + j, 3 * k + 2] = -mu
        self._F = F
        self._qp: qp.QP | None = None
        self._last: WbcSolution | None = None
        self.fallbacks: dict[str, int] = {}     # solver status -> ticks that fell back

    def solve(self, rs: ReducedState, tasks: Tasks, T: np.ndarray) -> WbcSolution:
        nr = self.nr
        P, q = self._cost(rs, tasks)
        A, lo, hi = self._constraints(rs, tasks, T)
        x, status = self._solve(P, q, A, lo, hi)
        if x is None:
            self.fallbacks[status] = self.fallbacks.get(status, 0) + 1
            last = self._last
            if last is None:
                zero = np.zeros(len(self.act))
                return WbcSolution(qdd=np.zeros(nr), forces=np.zeros(self.nf), tau_out=zero, u=zero.copy(),
                                   status=f"fallback: {status}")
            return dataclasses.replace(last, status=f"fallback: {status}")
        qdd, f = x[:nr], x[nr:]
        Ma, ha, Jca = rs.M[self.act], rs.h[self.act], self._contact_jacobian(rs)[:, self.act]
        tau_out = Ma @ qdd + ha - Jca.T @ f
        self._last = WbcSolution(qdd=qdd, forces=f, tau_out=tau_out, u=T @ tau_out, status=status)
        return self._last

    def _cost(self, rs: ReducedState, tasks: Tasks) -> tuple[np.ndarray, np.ndarray]:
        """The QP's cost ``(P, q)``: the weighted tasks ``sum_k w_k |A_k qdd - a_k|^2`` (stacked into
        one product), the posture of the actuated outputs, the CoP at the stance foothold, regularisation."""
        cfg, nr, n = self.cfg, self.nr, self.n
        rows, targets, weights = [rs.J_com, rs.J_base_rot], [tasks.com_acc, tasks.base_ang_acc], \
            [np.broadcast_to(np.asarray(cfg.w_com, float), (3,)), np.full(3, cfg.w_base)]
        for s in SIDES:
            if tasks.stance[s]:
                for p in POINTS:
                    rows.append(rs.J_point[s][p])
                    targets.append(tasks.stance_acc[s][p])
                    weights.append(np.full(3, cfg.w_stance))
            else:
                rows.append(rs.J_foot[s][:3])
                targets.append(tasks.swing_acc[s][:3])
                weights.append(np.full(3, cfg.w_swing_pos))
                # orientation in the foot frame: pitch and yaw only. The sole is a capsule along
                # the foot's x axis, so its roll does not change how it lands, and a 5-dof leg cannot
                # set roll independently of the hip (asking for it fights the CoM and torso tasks).
                Rf = rs.foot_R[s]
                rows.append(Rf.T @ rs.J_foot[s][3:])
                targets.append(Rf.T @ tasks.swing_acc[s][3:])
                weights.append(np.array([0.0, 1.0, 1.0]) * cfg.w_swing_rot)
        A, b, W = np.vstack(rows), np.concatenate(targets), np.concatenate(weights)
        P = np.zeros((n, n))
        q = np.zeros(n)
        P[:nr, :nr] = A.T @ (W[:, None] * A)
        q[:nr] = -A.T @ (W * b)
        # posture: the actuated outputs' accelerations, legs then arms
        w_post = np.full(len(self.act), cfg.w_posture_leg)
        w_post[10:] = cfg.w_posture_arm
        P[self.act, self.act] += w_post
        q[self.act] -= w_post * tasks.posture_acc
        if tasks.cop is not None:
            # The LIPM/DCM plan assumes the CoP at the stance foothold; left free, the QP would slide
            # it to the heel or toe to buy angular momentum, and the CoM would run off the plan.
            # sum_i f_z,i (p_i - cop) = 0 (both axes; toe and heel lie on the ground), linear in f.
            row = np.zeros((2, self.nf))
            for s in SIDES:
                if tasks.stance[s]:
                    for p in POINTS:
                        row[:, force_slice(s, p).start + 2] = rs.point_pos[s][p][:2] - tasks.cop[:2]
            P[nr:, nr:] += cfg.w_cop * row.T @ row
        P[np.arange(nr), np.arange(nr)] += cfg.w_qdd
        P[np.arange(nr, n), np.arange(nr, n)] += cfg.w_force
        return P, q

    @staticmethod
    def _contact_jacobian(rs: ReducedState) -> np.ndarray:
        """The contact Jacobian (12 x nr) in the order of the force vector."""
        return np.vstack([rs.J_point[s][p] for s in SIDES for p in POINTS])

    def _constraints(self, rs: ReducedState, tasks: Tasks, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``lo <= A x <= hi``: the base's equations of motion, friction cones, normal forces of the
        stance points only, and the motor torque limits through ``T``."""
        cfg, nr = self.cfg, self.nr
        Jc = self._contact_jacobian(rs)
        base = np.arange(6)
        Ma, ha, Jca = rs.M[self.act], rs.h[self.act], Jc[:, self.act]
        A_dyn = np.hstack([rs.M[base], -Jc[:, base].T])
        A_fric = np.hstack([np.zeros((16, nr)), self._F])
        A_fb = np.hstack([np.zeros((self.nf, nr)), np.eye(self.nf)])
        A_tau = np.hstack([T @ Ma, -T @ Jca.T])
        A = np.vstack([A_dyn, A_fric, A_fb, A_tau])
        fmax = np.zeros(self.nf)
        flo = np.zeros(self.nf)
        for s in SIDES:
            for p in POINTS:
                sl = force_slice(s, p)
                if tasks.stance[s]:
                    fmax[sl] = [np.inf, np.inf, cfg.normal_force_max_n]
                    flo[sl] = [-np.inf, -np.inf, 0.0]
        Th = T @ ha
        lo = np.r_[-rs.h[base], np.full(16, -np.inf), flo, -self.u_max - Th]
        hi = np.r_[-rs.h[base], np.zeros(16), fmax, self.u_max - Th]
        return A, lo, hi

    def _solve(self, P, q, A, lo, hi):
        if self._qp is None or (self._qp.solver, self._qp.max_iter) != (self.cfg.solver, self.cfg.max_iter):
            mask = np.ones(A.shape, dtype=bool)
            nr = self.nr
            mask[6:6 + 16 + self.nf, :nr] = False  # friction and force-bound rows never touch qdd
            fr = np.zeros_like(mask[6:6 + 16 + self.nf, nr:])
            fr[:16] = self._F != 0
            fr[16:] = np.eye(self.nf, dtype=bool)
            mask[6:6 + 16 + self.nf, nr:] = fr
            self._qp = qp.QP(self.cfg.solver, np.ones(P.shape, dtype=bool), mask, self.cfg.max_iter, self.cfg.eps)
        return self._qp.solve(P, q, A, lo, hi)
