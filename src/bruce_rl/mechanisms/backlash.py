"""Backlash as a deadband of MuJoCo's constraint impedance (paper eq. 9).

MuJoCo enforces every equality constraint softly (paper eq. 9):

    a_c1 + D(r) (b_v v + k_v r) = (1 - D(r)) a_c0,

with the impedance ``D(r)`` a polynomial sigmoid of the violation ``r`` set by
``solimp = (d0, d_width, width, midpoint, power)``: with ``x = |r| / width`` clipped to [0, 1],

    y(x) = x^p / m^(p-1)                    for x <= m,
    y(x) = 1 - (1 - x)^p / (1 - m)^(p-1)    for x >  m,
    D(r) = d0 + y(x) (d_width - d0),

and ``solref = (timeconst, dampratio)`` giving ``b_v = 2 / (d_width timeconst)`` and
``k_v = D(r) / (d_width^2 timeconst^2 dampratio^2)`` (the D(r) there is why ``D^2`` appears below).  In static equilibrium eq. (9) gives the
violation under a load ``f`` carried by the constraint (``A`` its inverse inertia):

    r = (1 - D) A f d_width^2 timeconst^2 dampratio^2 / D^2

(the ``D^2``: MuJoCo scales the reference stiffness by the impedance once more, as measured), so
a constraint with ``D ~ d0 ~ 0`` carries (almost) no load: that is free play.

**Deadband -> solimp.** MuJoCo's constraint stiffness is normalised by the constraint's inverse
inertia ``A`` (its diagonal approximation), so the same ``solimp`` gives a heavy output (the hip
differential, behind 18 g m^2 of rotor armature) and a light one (the 25 g foot) very different
play. We therefore derive ``solimp`` from the deadband ``eps`` *and* a reference load ``f_ref``
that the constraint carries (the reference output torque, in the constraint's force units), so
that the static equilibrium of eq. (9) under ``f_ref`` sits exactly at ``|r| = eps``:

    (1 - D*) / D*^2 = eps / (A f_ref d_width^2 timeconst^2 dampratio^2),
    y* = (D* - d0) / (d_width - d0),        width = eps / y^-1(y*),

with ``y^-1`` the inverse of the sigmoid above. The shape is fixed at ``d0 = 1e-3``,
``d_width = 0.99`` (raised towards 0.9999 only when ``D*`` needs it), ``midpoint = 0.5``,
``power = 2`` and ``timeconst = 2 * timestep``: steeper
shapes or ``d_width`` closer to 1 make the incremental stiffness at the equilibrium exceed what
MuJoCo's explicit impedance can integrate at a 2 ms step and the linkages chatter (measured).
Inside the band the constraint carries well under 1 % of its engaged stiffness; beyond it the play
keeps growing slowly with load (``bruce-rl model check`` measures both).

Without backlash the constraint is made as stiff as MuJoCo allows at the model's timestep:
``d0 = d_width = 0.9999`` (no deadband), ``timeconst = 2 * timestep`` (the smallest value
MuJoCo's ``refsafe`` accepts), critically damped.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: Impedance of a rigid (backlash-free) constraint; MuJoCo's upper clamp is 0.9999 (mjMAXIMP).
RIGID_IMPEDANCE = 0.9999
RIGID_WIDTH = 1e-3
#: Sigmoid of a constraint with backlash (see the module docstring).
DEADBAND_D0 = 1e-3
DEADBAND_DWIDTH = 0.99
DEADBAND_MIDPOINT = 0.5
DEADBAND_POWER = 2.0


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

    def impedance(self, r: float | np.ndarray) -> np.ndarray:
        """``D(r)`` of paper eq. (9), MuJoCo's polynomial sigmoid (see module docstring)."""
        x = np.clip(np.abs(np.asarray(r, dtype=float)) / self.width, 0.0, 1.0)
        m, p = self.midpoint, self.power
        if p == 1.0:
            y = x
        else:
            y = np.where(x <= m, x**p / m ** (p - 1.0), 1.0 - (1.0 - x) ** p / (1.0 - m) ** (p - 1.0))
        return self.d0 + y * (self.d_width - self.d0)


def _sigmoid_inverse(y: float, m: float, p: float) -> float:
    """x in [0, 1] with MuJoCo's sigmoid y(x) = y (see the module docstring)."""
    if y <= m:  # the lower branch ends at y(m) = m
        return float((y * m ** (p - 1.0)) ** (1.0 / p))
    return float(1.0 - ((1.0 - y) * (1.0 - m) ** (p - 1.0)) ** (1.0 / p))


def rigid_softness(timestep_s: float, dampratio: float = 1.0) -> ConstraintSoftness:
    return ConstraintSoftness(2.0 * timestep_s, dampratio, RIGID_IMPEDANCE, RIGID_IMPEDANCE, RIGID_WIDTH, 0.5, 2.0)


def softness_for_deadband(deadband: float, timestep_s: float, inv_weight: float | None = None,
                          load: float | None = None, dampratio: float = 1.0) -> ConstraintSoftness:
    """Constraint parameters realising a one-sided deadband ``deadband`` (rad or m; 0 = no backlash).

    ``inv_weight`` is MuJoCo's diagonal approximation of the constraint's inverse inertia and
    ``load`` the reference load the constraint carries (N or N m); see the module docstring.
    ``dampratio`` > 1 overdamps the engaged band, which lowers its stiffness ``k_v`` and so needs
    an impedance closer to 1 for the same play: where a small deadband cannot have it, the largest
    damping ratio between 1 and ``dampratio`` that holds the load is taken.
    """
    ratios = np.geomspace(dampratio, 1.0, 13) if dampratio > 1.0 and deadband > 0.0 else np.array([dampratio])
    for ratio in ratios[:-1]:
        try:
            return _softness_for_deadband(deadband, timestep_s, inv_weight, load, float(ratio))
        except ValueError:
            continue
    return _softness_for_deadband(deadband, timestep_s, inv_weight, load, float(ratios[-1]))


def _softness_for_deadband(deadband: float, timestep_s: float, inv_weight: float | None,
                           load: float | None, dampratio: float) -> ConstraintSoftness:
    if not np.isfinite(deadband) or deadband < 0.0:
        raise ValueError(f"backlash deadband must be a finite number >= 0, got {deadband!r}")
    if timestep_s <= 0.0:
        raise ValueError(f"timestep must be > 0 s, got {timestep_s!r}")
    if deadband == 0.0:
        return rigid_softness(timestep_s, dampratio)
    if inv_weight is None or load is None or inv_weight <= 0.0 or load <= 0.0:
        raise ValueError("a backlash deadband needs the constraint's inverse weight and a reference load > 0")
    timeconst = 2.0 * timestep_s
    d0, dw, m, p = DEADBAND_D0, DEADBAND_DWIDTH, DEADBAND_MIDPOINT, DEADBAND_POWER

    def engaged_impedance(d_width: float) -> float:
        c = deadband / (inv_weight * load * (d_width * timeconst * dampratio) ** 2)  # k_v eps / (A f)
        return float(2.0 / (1.0 + np.sqrt(1.0 + 4.0 * c)))  # the root of (1 - D) / D^2 = c, stable form

    d_star = engaged_impedance(dw)
    for _ in range(20):
        # A light link under a heavy load: the band must end higher up the sigmoid, with the
        # equilibrium at most half-way into the gap between d_width and 1 (measured: steeper
        # placements chatter).
        if (d_star <= 1.0 - 0.5 * (1.0 - dw) and d_star < dw) or dw >= RIGID_IMPEDANCE:
            break
        dw = min(RIGID_IMPEDANCE, 1.0 - 0.5 * (1.0 - d_star))
        d_star = engaged_impedance(dw)
    y_star = (d_star - d0) / (dw - d0)
    if not 0.0 < y_star < 1.0:
        raise ValueError(f"backlash deadband {deadband:.3g} cannot hold the reference load {load:.3g}: the "
                         f"engaged impedance would need to be {d_star:.5f}, above d_width {dw:.5f} (at most "
                         f"{RIGID_IMPEDANCE}); use a larger deadband or a smaller reference load")
    width = deadband / _sigmoid_inverse(y_star, m, p)
    return ConstraintSoftness(timeconst, dampratio, d0, dw, width, m, p)
