"""The controller's small QPs, ``min 1/2 x^T P x + q^T x  s.t.  lo <= A x <= hi``, one shape each,
solved every tick, with every failure a value instead of an exception.

Two solvers: DAQP (Arnström et al., "A dual active-set solver for embedded quadratic
programming", IEEE TAC 2022: dense, built for small MPC problems; the default) and OSQP (ADMM,
sparse; the stock BRUCE controller's), set up once with a fixed pattern and updated. Measured on
the whole-body QP (34 unknowns, 50 rows), same solution to 3e-12: DAQP 0.075 ms a solve, OSQP
0.73 ms (update 0.29 + solve 0.44; docs/mpc.md).

OSQP does not always say when it failed: an update whose lower bound exceeds its upper bound is
refused with a printed message and the *previous* problem is solved again; a primal-infeasible
problem returns a certificate (finite, ~1e9) in ``x``; the iteration cap returns the last
iterate. So the data are checked here first, and only a solved problem's ``x`` (OSQP: or the
capped iterate where it meets every constraint to ``feasibility_tol``, its primal residual)
comes back; anything else is ``None`` and its reason, for the caller's fallback (planner.py,
wbc.py), which also sets OSQP up afresh.
"""

from __future__ import annotations

import ctypes
import math

import numpy as np

SOLVERS = ("daqp", "osqp")
#: OSQP statuses whose ``x`` is a solution
OSQP_SOLVED = ("solved", "solved inaccurate")
#: DAQP's exit flags (daqp/include/constants.h)
DAQP_STATUS = {1: "solved", 2: "solved (soft constraints)", -1: "primal infeasible", -2: "cycling",
               -3: "unbounded", -4: "iteration limit", -5: "nonconvex", -6: "overdetermined initial active set"}
_DAQP_EQUALITY = 5     # sense bits: active (1) + immutable (4)
_C_INT = np.dtype(ctypes.c_int)   # resolved once: a ctypes type as a dtype is slow to convert each call


class QP:
    """One QP shape. ``P_mask``/``A_mask``: where the entries may be non-zero (OSQP's fixed pattern;
    DAQP is dense and ignores them)."""

    def __init__(self, solver: str, P_mask: np.ndarray, A_mask: np.ndarray, max_iter: int, eps: float,
                 feasibility_tol: float = 1e-3):
        if solver not in SOLVERS:
            raise ValueError(f"QP solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        self.solver, self.max_iter, self.eps, self.feasibility_tol = solver, max_iter, eps, feasibility_tol
        self._P_mask, self._A_mask = np.triu(P_mask), A_mask
        self._osqp = None

    def solve(self, P: np.ndarray, q: np.ndarray, A: np.ndarray, lo: np.ndarray,
              hi: np.ndarray) -> tuple[np.ndarray | None, str]:
        """``(x, status)``, or ``(None, why)``."""
        if not _finite(P, A, q):
            return None, "non-finite data"
        if not (lo <= hi).all():       # false for a NaN bound too
            if np.isnan(lo).any() or np.isnan(hi).any():
                return None, "non-finite data"
            return None, "invalid bounds (lower > upper)"
        x, status = self._daqp(P, q, A, lo, hi) if self.solver == "daqp" else self._osqp_solve(P, q, A, lo, hi)
        if x is not None and not np.isfinite(x).all():
            x, status = None, f"non-finite solution ({status})"
        if x is None:
            self._osqp = None          # no warm start from a failed solve's iterate
        return x, status

    def _daqp(self, P, q, A, lo, hi):
        import daqp

        sense = (lo == hi).astype(_C_INT) * _DAQP_EQUALITY
        x, _, flag, _ = daqp.solve(P, q, A, hi, lo, sense, primal_tol=self.eps, iter_limit=self.max_iter)
        status = DAQP_STATUS.get(int(flag), f"exit flag {flag}")
        return (np.asarray(x) if flag > 0 else None), status

    def _osqp_solve(self, P, q, A, lo, hi):
        import osqp
        import scipy.sparse as sp

        if self._osqp is None:
            # the pattern only; the data (checked above) come with the update
            free = np.full(len(lo), np.inf)
            self._osqp = osqp.OSQP()
            self._osqp.setup(sp.csc_matrix(self._P_mask.astype(float)), np.zeros_like(q),
                             sp.csc_matrix(self._A_mask.astype(float)), -free, free, verbose=False,
                             eps_abs=self.eps, eps_rel=self.eps, polishing=True, max_iter=self.max_iter,
                             adaptive_rho=True)
        self._osqp.update(Px=np.triu(P).T[self._P_mask.T], Ax=A.T[self._A_mask.T], q=q, l=lo, u=hi)
        res = self._osqp.solve(raise_error=False)
        status = str(res.info.status)
        if res.x is None:
            return None, status
        capped = status == "maximum iterations reached" and res.info.prim_res <= self.feasibility_tol
        return (res.x if status in OSQP_SOLVED or capped else None), status


def _finite(*arrays: np.ndarray) -> bool:
    """Every entry finite. ``x . x`` is finite exactly when every entry is, unless it overflows
    (entries beyond 1e154): then the entries are tested one by one. One BLAS call per array
    instead of an isfinite pass and a reduction (the check runs on both QPs every tick)."""
    for x in arrays:
        v = x.reshape(-1)
        if not math.isfinite(v.dot(v)) and not np.isfinite(v).all():
            return False
    return True
