"""Backlash as a deadband of MuJoCo's constraint impedance (paper eq. 9).

MuJoCo enforces every equality constraint softly (paper eq. 9):

    a_c1 + D(r) (b_v v + k_v r) = (1 - D(r)) a_c0,

with the impedance ``D(r)`` a polynomial sigmoid of the violation ``r`` set by
``solimp = (d0, d_width, width, midpoint, power)``: with ``x = |r| / width`` clipped to [0, 1],

    y(x) = x^p / m^(p-1)                    for x <= m,
    y(x) = 1 - (1 - x)^p / (1 - m)^(p-1)    for x >  m,
    D(r) = d0 + y(x) (d_width - d0),

and ``solref = (timeconst, dampratio)`` giving ``b_v = 2 / (d_width timeconst)`` and
``k_v = D(r) / (d_width^2 timeconst^2 dampratio^2)``.  In static equilibrium eq. (9) gives the
violation under a load ``f`` carried by the constraint (``A`` its inverse inertia):

    r = (1 - D) A f d_width^2 timeconst^2 dampratio^2 / D^2,

so a constraint with ``D ~ d0 ~ 0`` carries (almost) no load: that is free play.

**Deadband -> solimp.** For a deadband ``eps`` (rad for joint/tendon couplings, m for point
constraints) we keep ``D`` at its floor ``d0 = 1e-4`` (MuJoCo's minimum impedance) inside the
band, and place the sigmoid's midpoint, where ``D`` is half-way to ``d_width``, at ``|r| = eps``:

    width = eps / midpoint.

With ``midpoint = 0.9`` and ``power = 6`` the impedance is below 5 % of ``d_width`` for
``|r| < 0.6 eps`` and reaches ``d_width`` at ``|r| = 1.11 eps``, so the static stiffness (which
scales with ``D^2 / (1 - D)``) rises by four orders of magnitude between ``0.6 eps`` and ``1.1 eps``:
under any load from a few percent to the full motor torque the measured play is ``eps`` within
about 10 % (``bruce-rl model check`` measures it).

Without backlash the constraint is made as stiff as MuJoCo allows at the model's timestep:
``d0 = d_width = 0.9999`` (no deadband), ``timeconst = 2 * timestep`` (the smallest value
MuJoCo's ``refsafe`` accepts), critically damped.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: MuJoCo's lower clamp on constraint impedance (mjMINIMP).
MIN_IMPEDANCE = 1e-4
#: Impedance of an engaged constraint; MuJoCo's upper clamp is 0.9999 (mjMAXIMP).
ENGAGED_IMPEDANCE = 0.9999
DEADBAND_MIDPOINT = 0.9
DEADBAND_POWER = 6.0
#: Width of the (flat) impedance curve of a backlash-free constraint.
RIGID_WIDTH = 1e-3


@dataclasses.dataclass(frozen=True)
class ConstraintSoftness:
    """``solref``/``solimp`` of one equality constraint, in MuJoCo's parameterisation."""

    timeconst_s: float
    dampratio: float
    d0: float
    d_width: float
    width: float
    midpoint: float
    power: float

    @property
    def solref(self) -> list[float]:
        return [self.timeconst_s, self.dampratio]

    @property
    def solimp(self) -> list[float]:
        return [self.d0, self.d_width, self.width, self.midpoint, self.power]

    @property
    def deadband(self) -> float:
        """Half-impedance violation: the configured play (0 for a rigid constraint)."""
        if self.d0 >= self.d_width:
            return 0.0
        return self.midpoint * self.width

    def impedance(self, r: float | np.ndarray) -> np.ndarray:
        """``D(r)`` of paper eq. (9), MuJoCo's polynomial sigmoid (see module docstring)."""
        x = np.clip(np.abs(np.asarray(r, dtype=float)) / self.width, 0.0, 1.0)
        m, p = self.midpoint, self.power
        if p == 1.0:
            y = x
        else:
            y = np.where(x <= m, x**p / m ** (p - 1.0), 1.0 - (1.0 - x) ** p / (1.0 - m) ** (p - 1.0))
        return self.d0 + y * (self.d_width - self.d0)


def softness_for_deadband(deadband: float, timestep_s: float, dampratio: float = 1.0) -> ConstraintSoftness:
    """Constraint parameters realising a deadband (rad or m; 0 = no backlash).

    ``deadband`` is the one-sided play: the constraint is free for ``|r| < deadband`` and engaged
    beyond it (see the module docstring for the formula).
    """
    if not np.isfinite(deadband) or deadband < 0.0:
        raise ValueError(f"backlash deadband must be a finite number >= 0, got {deadband!r}")
    if timestep_s <= 0.0:
        raise ValueError(f"timestep must be > 0 s, got {timestep_s!r}")
    timeconst = 2.0 * timestep_s
    if deadband == 0.0:
        return ConstraintSoftness(timeconst, dampratio, ENGAGED_IMPEDANCE, ENGAGED_IMPEDANCE,
                                  RIGID_WIDTH, 0.5, 2.0)
    return ConstraintSoftness(timeconst, dampratio, MIN_IMPEDANCE, ENGAGED_IMPEDANCE,
                              deadband / DEADBAND_MIDPOINT, DEADBAND_MIDPOINT, DEADBAND_POWER)
