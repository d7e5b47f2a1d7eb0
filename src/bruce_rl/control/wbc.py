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
from bruce_rl.control.robot_state import ROW_CONTACT, SIDES, ReducedState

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
    stance_acc: np.ndarray              # 12: toe, heel of each foot in the force order (usually -Kd v)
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
    """The QP of the module docstring. Its matrices live in buffers made once and updated in place
    each tick: the friction and force-bound rows never change, and what depends only on which feet
    stand (task weights, force bounds) is made once per stance pattern and configuration."""

    # rows of the constraint matrix: base dynamics (6), friction pyramids (16), force bounds (12), motor torques (16)
    DYN, FRIC, FB, TAU = slice(0, 6), slice(6, 22), slice(22, 34), slice(34, 50)
    N_TASK = 18   # cost rows: CoM 3, base rotation 3, per foot 6 (stance: toe, heel; swing: pose)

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
        nr, n = self.nr, self.n
        self._P, self._q = np.zeros((n, n)), np.zeros(n)
        self._P_diag = self._P.reshape(-1)[::n + 1]        # a view: the regularisation is added in place
        self._A = np.zeros((50, n))
        self._A[self.FRIC, nr:] = F
        self._A[self.FB, nr:] = np.eye(self.nf)
        self._lo, self._hi = np.zeros(50), np.zeros(50)
        self._lo[self.FRIC] = -np.inf                     # F f <= 0
        self._A_task, self._b_task = np.zeros((self.N_TASK, nr)), np.zeros(self.N_TASK)
        self._by_stance: dict = {}
        self._by_stance_cfg: WbcConfig | None = None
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
        Ma, ha, Jca = self._Ma, rs.h[self.act], self._Jca
        tau_out = Ma @ qdd + ha - Jca.T @ f
        self._last = WbcSolution(qdd=qdd, forces=f, tau_out=tau_out, u=T @ tau_out, status=status)
        return self._last

    def _stance_terms(self, stance: dict) -> dict:
        """What depends only on which feet stand (and the configuration): the cost rows' weights,
        the force bounds, the constant diagonal of the cost."""
        cfg = self.cfg
        if self._by_stance_cfg is not cfg:     # a changed configuration (the tests swap it) starts afresh
            self._by_stance, self._by_stance_cfg = {}, cfg
        key = (stance[SIDES[0]], stance[SIDES[1]])
        terms = self._by_stance.get(key)
        if terms is None:
            W = np.zeros(self.N_TASK)
            W[0:3], W[3:6] = np.broadcast_to(np.asarray(cfg.w_com, float), (3,)), cfg.w_base
            fmax, flo = np.zeros(self.nf), np.zeros(self.nf)
            for k, s in enumerate(SIDES):
                r = 6 + 6 * k
                if stance[s]:
                    W[r:r + 6] = cfg.w_stance
                    for p in POINTS:
                        fmax[force_slice(s, p)] = [np.inf, np.inf, cfg.normal_force_max_n]
                        flo[force_slice(s, p)] = [-np.inf, -np.inf, 0.0]
                else:
                    # orientation in the foot frame: pitch and yaw only. The sole is a capsule along
                    # the foot's x axis, so its roll does not change how it lands, and a 5-dof leg cannot
                    # set roll independently of the hip (asking for it fights the CoM and torso tasks).
                    W[r:r + 3] = cfg.w_swing_pos
                    W[r + 3:r + 6] = np.array([0.0, 1.0, 1.0]) * cfg.w_swing_rot
            # the diagonals added to the cost: posture weights of the actuated outputs (legs, then
            # arms), the regularisation of accelerations and forces
            posture = np.zeros(self.n)
            posture[self.act[:10]] = cfg.w_posture_leg
            posture[self.act[10:]] = cfg.w_posture_arm
            reg = np.zeros(self.n)
            reg[:self.nr], reg[self.nr:] = cfg.w_qdd, cfg.w_force
            # the z columns of the standing points (the CoP task's only non-zero entries)
            z_cols = np.array([force_slice(s, p).start + 2 for s in SIDES if stance[s] for p in POINTS], int)
            stood = np.array([2 * k + j for k, s in enumerate(SIDES) if stance[s] for j in range(2)], int)
            terms = self._by_stance[key] = dict(W=W, flo=flo, fmax=fmax, posture=posture, reg=reg,
                                                z_cols=z_cols, stood=stood)
        return terms

    def _cost(self, rs: ReducedState, tasks: Tasks) -> tuple[np.ndarray, np.ndarray]:
        """The QP's cost ``(P, q)``: the weighted tasks ``sum_k w_k |A_k qdd - a_k|^2`` (stacked into
        one product), the posture of the actuated outputs, the CoP at the stance foothold, regularisation."""
        cfg, nr = self.cfg, self.nr
        terms = self._stance_terms(tasks.stance)
        # rows: CoM, base rotation, then per foot its toe and heel (standing) or its pose (swinging)
        A, b = self._A_task, self._b_task
        A[:] = rs.J_tasks[:ROW_CONTACT.stop]           # CoM, base rotation, contact points: one copy
        b[0:3], b[3:6], b[6:18] = tasks.com_acc, tasks.base_ang_acc, tasks.stance_acc
        for k, s in enumerate(SIDES):
            if not tasks.stance[s]:
                r = 6 + 6 * k
                Rf = rs.foot_R[s]
                A[r:r + 3] = rs.J_foot[s][:3]
                A[r + 3:r + 6] = Rf.T @ rs.J_foot[s][3:]
                b[r:r + 3] = tasks.swing_acc[s][:3]
                b[r + 3:r + 6] = Rf.T @ tasks.swing_acc[s][3:]
        W = terms["W"]
        P, q = self._P, self._q
        P[:nr, :nr] = A.T @ (W[:, None] * A)
        q[:nr] = -A.T @ (W * b)
        q[self.act] -= terms["posture"][self.act] * tasks.posture_acc
        if tasks.cop is not None:
            # The LIPM/DCM plan assumes the CoP at the stance foothold; left free, the QP would slide
            # it to the heel or toe to buy angular momentum, and the CoM would run off the plan.
            # sum_i f_z,i (p_i - cop) = 0 (both axes; toe and heel lie on the ground), linear in f.
            row = np.zeros((2, self.nf))
            row[:, terms["z_cols"]] = (rs.contact_pos[terms["stood"], :2] - tasks.cop[:2]).T
            P[nr:, nr:] = cfg.w_cop * row.T @ row
        else:
            P[nr:, nr:] = 0.0
        # posture, then regularisation (two adds: the QP's force null space, weighted by w_force
        # alone, turns a changed rounding into 1e-9 N m of motor torque)
        self._P_diag += terms["posture"]
        self._P_diag += terms["reg"]
        return P, q

    def _constraints(self, rs: ReducedState, tasks: Tasks, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``lo <= A x <= hi``: the base's equations of motion, friction cones, normal forces of the
        stance points only, and the motor torque limits through ``T``."""
        nr = self.nr
        terms = self._stance_terms(tasks.stance)
        Jc = rs.J_contact
        A, lo, hi = self._A, self._lo, self._hi
        self._Ma, self._Jca = Ma, Jca = rs.M[self.act], Jc[:, self.act]
        A[self.DYN, :nr] = rs.M[:6]
        A[self.DYN, nr:] = -Jc[:, :6].T
        A[self.TAU, :nr] = T @ Ma
        A[self.TAU, nr:] = -T @ Jca.T
        Th = T @ rs.h[self.act]
        lo[self.DYN] = hi[self.DYN] = -rs.h[:6]
        lo[self.FB], hi[self.FB] = terms["flo"], terms["fmax"]
        lo[self.TAU] = -self.u_max - Th
        hi[self.TAU] = self.u_max - Th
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
