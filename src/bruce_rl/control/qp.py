"""One OSQP solve of a problem set up once (fixed sparsity), with its failures as values.

OSQP itself does not always say when it failed: an update whose lower bound exceeds its upper
bound is refused with a printed message and the *previous* problem is solved again; a primal
infeasible problem returns a certificate (finite, ~1e9) in ``x``; the iteration cap returns the
last iterate. Only a solved problem's ``x``, or the capped iterate where it meets every
constraint to ``feasibility_tol`` (the primal residual), comes back here; anything else is
``None`` and its reason, for the caller's fallback (planner.py, wbc.py).
"""

from __future__ import annotations

import numpy as np
import osqp

#: OSQP statuses whose ``x`` is a solution
SOLVED = ("solved", "solved inaccurate")


def solve(prob: osqp.OSQP, Px: np.ndarray, Ax: np.ndarray, q: np.ndarray, lo: np.ndarray,
          hi: np.ndarray, feasibility_tol: float = 1e-3) -> tuple[np.ndarray | None, str]:
    """``(x, status)`` of the problem with this data, or ``(None, why)``."""
    if not (np.all(np.isfinite(Px)) and np.all(np.isfinite(Ax)) and np.all(np.isfinite(q))
            and not np.any(np.isnan(lo)) and not np.any(np.isnan(hi))):
        return None, "non-finite data"
    if np.any(lo > hi):
        return None, "invalid bounds (lower > upper)"
    prob.update(Px=Px, Ax=Ax, q=q, l=lo, u=hi)
    res = prob.solve(raise_error=False)
    status = str(res.info.status)
    if res.x is None or not np.all(np.isfinite(res.x)):
        return None, status
    capped = status == "maximum iterations reached" and res.info.prim_res <= feasibility_tol
    if status not in SOLVED and not capped:
        return None, status
    return res.x, status
