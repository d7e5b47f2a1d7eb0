"""Footstep planner: DCM (LIPM) dynamics over a 3-step horizon, step placement and timing, one QP.

Westwood's stock BRUCE controller plans footholds, DCM offsets and the step duration with OSQP
over 3 steps, replanned at 500 Hz (shared/bruce-facts.md, "Model-based baseline"). We pose the
same problem in the linear form of Khadiv et al., "Walking control based on step timing
adaptation" (IEEE T-RO 2020): with the LIPM's divergent component of motion (DCM)
``xi = c + cdot/omega`` and a point foot ``u_0`` (the stance sole) the DCM evolves as
``xi(t) = u_0 + (xi_0 - u_0) e^{omega t}``. Writing ``tau = e^{omega T}`` for the current step's
duration ``T`` and ``b_i = xi(touchdown of step i) - u_i`` for the DCM offset, every relation is
linear in the unknowns ``x = (u_1, b_1, u_2, b_2, u_3, b_3, tau)``:

    u_1 + b_1 = u_0 + (xi - u_0) e^{-omega t} tau                        (current step, adaptive T)
    u_{i+1} + b_{i+1} = u_i + e^{omega T_nom} b_i          i = 1, 2      (later steps, nominal T)

The cost pulls each step towards the nominal step of the commanded velocity, each offset towards
the periodic gait's offset and ``tau`` towards ``e^{omega T_nom}``; box constraints bound the
step length / width (in the heading frame of the previous step) and the duration. Headings follow
the commanded yaw rate step by step; they are fixed before the QP so the problem stays convex.
A QP without a solution is no crash: the step keeps its last plan (the command's nominal steps
if it has none), counted in ``fallbacks``.

Periodic gait (constant command, heading frame, ``E = e^{omega T_nom}``): a left step lands at
``dy = +W + vy T``, a right step at ``-W + vy T``, ``dx = vx T``; its offsets are
``b_x = dx/(E - 1)`` and ``b_y = (vy T)/(E - 1) - s W/(E + 1)`` with ``s = +1`` for a left landing.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from bruce_rl.control import qp

GRAVITY = 9.81


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """Defaults: BRUCE's stock controller (shared/bruce-facts.md) unless noted."""

    com_height_m: float = 0.33
    """Stock value 0.365 m is BRUCE-OP's (0.2 m shank); OG's legs (0.175 + 0.169 m) reach 0.365 m
    only nearly straight (home_st CoM is ~0.36 m), so we walk 3.5 cm lower, knees bent (home: 0.323)."""
    step_time_s: float = 0.24          # stock stance duration 0.24 s
    step_time_min_s: float = 0.20      # stock range 0.20-0.28 s
    step_time_max_s: float = 0.28
    step_width_m: float = 0.152        # ASSUMED: the hip spacing (2 x 0.0759 m), feet under the hips
    step_width_min_m: float = 0.10     # ASSUMED: keeps the feet (capsules, 2 cm wide) clear of each other
    step_width_max_m: float = 0.26     # ASSUMED
    step_length_max_m: float = 0.20    # stock: step length up to 0.20 m
    horizon: int = 3                   # stock: 3 steps
    w_step: float = 1.0
    w_offset: float = 10.0
    w_tau: float = 0.3
    max_iter: int = 1000               # the solver's iteration cap (OSQP: a capped, feasible iterate is taken: qp.py)
    solver: str = "daqp"               # stock: OSQP (control/qp.py)
    replan_ticks: int = 1              # solve every this many control ticks (stock: every tick, 500 Hz)

    def __post_init__(self) -> None:
        if self.replan_ticks < 1 or self.max_iter < 1:
            raise ValueError(f"planner replan_ticks and max_iter must be >= 1, got {self.replan_ticks}, "
                             f"{self.max_iter}")

    @property
    def omega(self) -> float:
        return float(np.sqrt(GRAVITY / self.com_height_m))


def rot2(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


@dataclasses.dataclass(frozen=True)
class Plan:
    steps: np.ndarray     # (horizon, 2) footholds u_1..u_N
    offsets: np.ndarray   # (horizon, 2) DCM offsets b_1..b_N
    yaws: np.ndarray      # (horizon,) heading of each foothold
    duration: float       # adapted duration T of the current step
    status: str


def nominal_step(cfg: PlannerConfig, command: np.ndarray, heading: float, left_lands: bool) -> tuple[np.ndarray, np.ndarray]:
    """Nominal step ``u_{i} - u_{i-1}`` and offset ``b_i`` in the world, for a step in ``heading``."""
    vx, vy = float(command[0]), float(command[1])
    T, W = cfg.step_time_s, cfg.step_width_m
    E = np.exp(cfg.omega * T)
    s = 1.0 if left_lands else -1.0
    d = np.array([vx * T, s * W + vy * T])
    b = np.array([vx * T / (E - 1.0), vy * T / (E - 1.0) - s * W / (E + 1.0)])
    R = rot2(heading)
    return R @ d, R @ b


class FootstepPlanner:
    """The QP of the module docstring, set up once (fixed sparsity) and updated each call."""

    def __init__(self, cfg: PlannerConfig = PlannerConfig()):
        self.cfg = cfg
        N = cfg.horizon
        self.n = 4 * N + 1
        self._tau_col = 4 * N
        self._qp: qp.QP | None = None
        self._P, self._A0 = self._quadratic(), self._template()
        # the reach box's rotations R(prev)^T (rows 2i, 2i+1) at u_i's columns and, negated, at u_{i-1}'s:
        # their A entries, one fancy-index assignment per plan (values: _linear_terms)
        rows, cols = [], []
        for i in range(N):
            for k in ((0, 0), (0, 1), (1, 0), (1, 1)):
                rows.append(2 * i + k[0])
                cols.append(4 * i + k[1])
        for i in range(1, N):
            for k in ((0, 0), (0, 1), (1, 0), (1, 1)):
                rows.append(2 * i + k[0])
                cols.append(4 * (i - 1) + k[1])
        self._rot_entries = (np.array(rows), np.array(cols))

        self._last: tuple[np.ndarray, Plan] | None = None   # (stance foothold, its last plan)
        self.fallbacks: dict[str, int] = {}     # solver status -> plans that fell back
        self.last_compute_s = 0.0

    def _u(self, i: int) -> slice:   # columns of u_{i+1}
        return slice(4 * i, 4 * i + 2)

    def _b(self, i: int) -> slice:
        return slice(4 * i + 2, 4 * i + 4)

    def plan(self, stance_pos: np.ndarray, stance_is_left: bool, xi: np.ndarray, t_in_step: float,
             command: np.ndarray, heading: float) -> Plan:
        """Plan from the stance foothold ``u_0`` (xy), the measured DCM ``xi`` (xy), time ``t`` in the step.

        ``command = (vx, vy, yaw_rate)`` in the heading frame; ``heading`` is the stance foot's yaw.
        """
        t0 = time.perf_counter()
        plan = self._plan(stance_pos, stance_is_left, xi, t_in_step, command, heading)
        self.last_compute_s = time.perf_counter() - t0
        return plan

    def _plan(self, stance_pos, stance_is_left, xi, t_in_step, command, heading) -> Plan:
        cfg, N = self.cfg, self.cfg.horizon
        w = cfg.omega
        u0 = np.asarray(stance_pos, float)[:2]
        xi = np.asarray(xi, float)[:2]
        yaws = heading + float(command[2]) * cfg.step_time_s * np.arange(1, N + 1)
        q, A, lo, hi = self._linear_terms(u0, stance_is_left, xi, t_in_step, command, heading, yaws)
        x, status = self._solve(self._P, q, A, lo, hi)
        if x is None:
            return self._fallback(u0, stance_is_left, command, yaws, t_in_step, status)
        ub = x[:4 * N].reshape(N, 4)       # rows (u_i, b_i)
        steps, offsets = ub[:, :2].copy(), ub[:, 2:].copy()
        duration = math.log(max(float(x[self._tau_col]), 1.0)) / w
        plan = Plan(steps, offsets, yaws, duration, status)
        self._last = (u0, plan)
        return plan

    def _fallback(self, u0, stance_is_left, command, yaws, t_in_step, status: str) -> Plan:
        """No solution (counted in ``fallbacks``): the last plan of this step if there is one, else
        the command's nominal steps from the stance foot, at the nominal duration (or now)."""
        self.fallbacks[status] = self.fallbacks.get(status, 0) + 1
        cfg, N = self.cfg, self.cfg.horizon
        if self._last is not None and np.allclose(self._last[0], u0, atol=1e-3):   # the same stance foot
            return dataclasses.replace(self._last[1], status=f"fallback: {status}")
        steps, offsets, at, left = [], [], np.asarray(u0, float), not stance_is_left
        for i in range(N):
            d, b = nominal_step(cfg, command, yaws[i], left)
            at = at + d
            steps.append(at)
            offsets.append(b)
            left = not left
        duration = max(cfg.step_time_s, t_in_step + 0.002)
        return Plan(np.array(steps), np.array(offsets), yaws, duration, f"fallback: {status}")

    def _quadratic(self) -> np.ndarray:
        """The cost's constant Hessian: ``w_step sum |u_i - u_{i-1}|^2`` (u_0 fixed), ``w_offset
        sum |b_i|^2``, ``w_tau tau^2``."""
        cfg, N, n = self.cfg, self.cfg.horizon, self.n
        P = np.zeros((n, n))
        for i in range(N):
            a = np.zeros((2, n))
            a[:, self._u(i)] = np.eye(2)
            if i > 0:
                a[:, self._u(i - 1)] = -np.eye(2)
            P += cfg.w_step * a.T @ a
            P[self._b(i), self._b(i)] += cfg.w_offset * np.eye(2)
        P[self._tau_col, self._tau_col] += cfg.w_tau
        return P

    def _template(self) -> np.ndarray:
        """``A`` with its fixed entries: the reach rows (rotations filled per call), the DCM rows
        ``u_1 + b_1 - c tau = u_0`` (``c`` per call) and ``u_{i+1} + b_{i+1} - u_i - E b_i = 0``,
        the duration row."""
        N, n = self.cfg.horizon, self.n
        E = np.exp(self.cfg.omega * self.cfg.step_time_s)
        A = np.zeros((4 * N + 1, n))
        d = 2 * N                       # first dynamics row
        A[d:d + 2, self._u(0)] = A[d:d + 2, self._b(0)] = np.eye(2)
        for i in range(N - 1):
            r = d + 2 + 2 * i
            A[r:r + 2, self._u(i + 1)] = A[r:r + 2, self._b(i + 1)] = np.eye(2)
            A[r:r + 2, self._u(i)] = -np.eye(2)
            A[r:r + 2, self._b(i)] = -E * np.eye(2)
        A[4 * N, self._tau_col] = 1.0
        return A

    def _linear_terms(self, u0, stance_is_left, xi, t_in_step, command, heading, yaws):
        """``q`` (towards each step's nominal step and offset, ``tau`` towards ``e^{omega T_nom}``) and
        ``lo <= A x <= hi``: the reach box of every step in the previous foothold's heading frame,
        ``R(prev)^T (u_i - u_{i-1})`` in box; the DCM dynamics; the step duration, in
        ``[T_min, T_max]`` and not in the past (a late step is at least "now + dt"; the controller
        puts a late foot down, controller.py).

        In Python floats, then one array each: the vectors are 2-D and the horizon 3 steps, where
        each numpy call (~1 us) costs more than its arithmetic."""
        cfg, N, n, w = self.cfg, self.cfg.horizon, self.n, self.cfg.omega
        T, W = cfg.step_time_s, cfg.step_width_m
        E = math.exp(w * T)
        vx, vy = float(command[0]), float(command[1])
        u0x, u0y = float(u0[0]), float(u0[1])
        q, lo, hi = [0.0] * n, [0.0] * (4 * N + 1), [0.0] * (4 * N + 1)
        rot, rhs = [], []
        left, prev_yaw = not stance_is_left, heading
        for i, yaw in enumerate(yaws.tolist()):
            # nominal_step: the step and offset in the heading frame, rotated into the world
            s = 1.0 if left else -1.0
            c, sn = math.cos(yaw), math.sin(yaw)
            dx, dy = vx * T, s * W + vy * T
            bx, by = vx * T / (E - 1.0), vy * T / (E - 1.0) - s * W / (E + 1.0)
            base = (u0x, u0y) if i == 0 else (0.0, 0.0)
            rhs.append((c * dx - sn * dy + base[0], sn * dx + c * dy + base[1]))   # u_i - u_{i-1} towards it
            q[4 * i + 2] = -cfg.w_offset * (c * bx - sn * by)
            q[4 * i + 3] = -cfg.w_offset * (sn * bx + c * by)
            # the reach box in the previous foothold's frame, R(prev)^T = [[pc, ps], [-ps, pc]]
            pc, ps = math.cos(prev_yaw), math.sin(prev_yaw)
            rot.append((pc, ps, -ps, pc))
            box0 = (pc * u0x + ps * u0y, -ps * u0x + pc * u0y) if i == 0 else (0.0, 0.0)
            wy = (s * cfg.step_width_min_m, s * cfg.step_width_max_m) if left else \
                (s * cfg.step_width_max_m, s * cfg.step_width_min_m)
            lo[2 * i], lo[2 * i + 1] = -cfg.step_length_max_m + box0[0], wy[0] + box0[1]
            hi[2 * i], hi[2 * i + 1] = cfg.step_length_max_m + box0[0], wy[1] + box0[1]
            left, prev_yaw = not left, yaw
        for i in range(N):     # the gradient of w_step sum |u_i - u_{i-1} - rhs_i|^2 at 0
            nxt = rhs[i + 1] if i + 1 < N else (0.0, 0.0)
            q[4 * i] = -cfg.w_step * (rhs[i][0] - nxt[0])
            q[4 * i + 1] = -cfg.w_step * (rhs[i][1] - nxt[1])
        q[self._tau_col] = -cfg.w_tau * E
        d = 2 * N
        lo[d:d + 2] = hi[d:d + 2] = (u0x, u0y)
        lo[4 * N] = math.exp(w * max(cfg.step_time_min_s, t_in_step + 0.002))
        hi[4 * N] = max(math.exp(w * cfg.step_time_max_s), lo[4 * N])
        A = self._A0.copy()
        A[self._rot_entries] = [v for r in rot for v in r] + [-v for r in rot[1:] for v in r]
        A[d:d + 2, self._tau_col] = -(xi - u0) * math.exp(-w * t_in_step)
        return np.array(q), A, np.array(lo), np.array(hi)

    def _solve(self, P, q, A, l, u):
        if self._qp is None or (self._qp.solver, self._qp.max_iter) != (self.cfg.solver, self.cfg.max_iter):
            self._qp = qp.QP(self.cfg.solver, np.ones(P.shape, dtype=bool), np.ones(A.shape, dtype=bool),
                             self.cfg.max_iter, 1e-7)
        return self._qp.solve(P, q, A, l, u)
