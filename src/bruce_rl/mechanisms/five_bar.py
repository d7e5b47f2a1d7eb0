r"""Five-bar linkage: two serial chains whose end points coincide (paper §III-B, eqs. 2-4).

    p_C = R(θ_1) [l_1, 0]^T + R(θ_2) [l_2, 0]^T                                          (2)
    p_D = g + R(θ_4) [l_4, 0]^T + R(θ_3) [l_3, 0]^T,    closure  p~_C = p~_D             (3, 4)

``θ_1`` and ``θ_4`` are actuated, ``θ_2`` and ``θ_3`` passive; all angles are absolute in the
mechanism plane, the first chain's base pivot A is the origin and ``g`` is the second chain's base
pivot F (``g = 0`` for BRUCE's coaxial knee, ``L_{5,0} = 0``). The outputs are the joint angles of
chain 1 (for BRUCE: knee and ankle), measured from the nominal pose:

    q_1 = θ_1 - θ_1^0,      q_2 = (θ_2 - θ_1) - (θ_2^0 - θ_1^0),      p_4 = θ_4 - θ_4^0.

Closed form: given the actuators, C lies on the circles (P_1, l_2) and (P_4, l_3): two assembly
branches. Given the outputs, P_4 lies on the circles (F, l_4) and (C, l_3): two working modes.
Given only the end point C each chain has two elbows, four inverse solutions in all. The branch is
chosen by continuity from the nominal configuration.

Velocity Jacobian (projecting the derivative of the closure onto link 3 removes θ̇_3):

    l_1 sin(θ_3 - θ_1) θ̇_1 + l_2 sin(θ_3 - θ_2) θ̇_2 = l_4 sin(θ_3 - θ_4) θ̇_4,

so ``J = d(q_1, q_2)/d(θ_1, θ_4) = [[1, 0], [dθ_2/dθ_1 - 1, dθ_2/dθ_4]]`` with
``det J = l_4 sin(θ_3 - θ_4) / (l_2 sin(θ_3 - θ_2))``. Singularities: links 2 and 3 collinear
(det J -> ∞, the closure cannot carry load along the coupler: "type II") and links 3 and 4
collinear (det J -> 0, the crank loses control of the output: "type I"); the measure is
``min(|sin(θ_3 - θ_2)|, |sin(θ_3 - θ_4)|)``. Torque map: ``tau_motor = J^T tau_out``.

Polynomial representation. With coaxial actuated pivots (``g = 0``, BRUCE's knee) the linkage
seen from link 1 is a four-bar whose ground is link 1: the shape, hence ``q_2``, depends on the
crank's angle relative to link 1 alone, ``q_2 = F(p_4 - q_1)``. A degree-4 polynomial of
``p_4 - q_1`` (eqs. 6-8 applied to that four-bar) then closes the chain with one scalar coupling
of two tendons instead of a coupler body and a 3-row point constraint; it cannot represent a
singularity, so use it only where the range has none (BRUCE's has none).
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from bruce_rl.mechanisms import mjcf, planar
from bruce_rl.mechanisms.backlash import ConstraintSoftness


@dataclasses.dataclass(frozen=True)
class FiveBarParams:
    """Link lengths (m), nominal link angles (rad, plane) and the output box the linkage must reach.

    ``l1``/``l2``: chain 1 (actuated link, distal link); ``l4``/``l3``: chain 2 (actuated crank,
    coupler). ``theta1_0``, ``theta2_0``, ``theta4_0``: absolute angles at the nominal pose.
    ``q1_range``/``q2_range``: output joint ranges (rad) that must be reachable.
    """

    l1: float
    l2: float
    l3: float
    l4: float
    theta1_0: float
    theta2_0: float
    theta4_0: float
    ground: tuple[float, float] = (0.0, 0.0)
    q1_range: tuple[float, float] = (-0.5, 0.5)
    q2_range: tuple[float, float] = (-0.5, 0.5)

    def __post_init__(self) -> None:
        for name in ("l1", "l2", "l3", "l4"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"five_bar.{name} must be a length > 0 m (valid range (0, inf)), got {value!r}")
        for name in ("q1_range", "q2_range"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise ValueError(f"five_bar.{name} must be (lo, hi) with lo <= hi, got {(lo, hi)!r}")
        # The target range is reachable iff every output pair in the box has a crank solution:
        # |C - F| must lie in [|l_4 - l_3|, l_4 + l_3] (checked on a grid over the box).
        q1s, q2s = np.meshgrid(np.linspace(*self.q1_range, 25), np.linspace(*self.q2_range, 25))
        dist = np.array([np.hypot(*(self.endpoint(a, b) - self.f)) for a, b in zip(q1s.ravel(), q2s.ravel())])
        lo_ok, hi_ok = abs(self.l4 - self.l3), self.l4 + self.l3
        bad = (dist < lo_ok - 1e-12) | (dist > hi_ok + 1e-12)
        if bad.any():
            i = int(np.argmax(bad))
            need_lo, need_hi = float(dist.max() - self.l4), float(dist.min() + self.l4)
            valid = f"[{need_lo:.6g}, {need_hi:.6g}] m" if need_lo <= need_hi else "none for this box"
            raise ValueError(
                f"five_bar: the target range q1_range={self.q1_range}, q2_range={self.q2_range} is not reachable: "
                f"at q1={q1s.ravel()[i]:.3f}, q2={q2s.ravel()[i]:.3f} rad the end point is "
                f"{dist[i]:.6g} m from the crank pivot, outside [{lo_ok:.6g}, {hi_ok:.6g}] m; "
                f"valid l3 (coupler) for this box: {valid}")

    @property
    def f(self) -> np.ndarray:
        return np.asarray(self.ground, dtype=float)

    # ------------------------------------------------------------------ outputs -> points
    def link_angles_from_outputs(self, q1: float, q2: float) -> tuple[float, float]:
        theta1 = self.theta1_0 + q1
        return theta1, theta1 + (self.theta2_0 - self.theta1_0) + q2

    def endpoint(self, q1: float, q2: float) -> np.ndarray:
        """End point C of chain 1 (eq. 2) for output joint angles ``(q1, q2)``."""
        t1, t2 = self.link_angles_from_outputs(q1, q2)
        return self.l1 * planar.unit(t1) + self.l2 * planar.unit(t2)

    # ------------------------------------------------------------------ closed-form kinematics
    def forward_all(self, q1: float, p4: float) -> np.ndarray:
        """``θ_2`` on both assembly branches ``[+1, -1]`` for actuators ``(θ_1, θ_4)`` (NaN: no assembly)."""
        p1 = self.l1 * planar.unit(self.theta1_0 + q1)
        p_4 = self.f + self.l4 * planar.unit(self.theta4_0 + p4)
        pts = planar.circle_intersections(p1, self.l2, p_4, self.l3)
        if pts is None:
            return np.full(2, np.nan)
        return planar.angle_of(pts - p1)

    @functools.cached_property
    def branch(self) -> int:
        """Assembly branch of the nominal pose (the one whose ``θ_2`` is the nominal ``θ_2^0``)."""
        t2 = self.forward_all(0.0, 0.0)
        if not np.all(np.isfinite(t2)):
            raise ValueError("five_bar: the nominal configuration does not assemble; check the lengths and angles")
        return 1 if abs(planar.wrap(t2[0] - self.theta2_0)) <= abs(planar.wrap(t2[1] - self.theta2_0)) else -1

    def forward(self, q1: float, p4: float) -> np.ndarray:
        """Actuators ``(q1, p4)`` -> outputs ``(q1, q2)`` on the nominal branch."""
        t2 = self.forward_all(q1, p4)[planar.branch_index(self.branch)]
        t1 = self.theta1_0 + q1
        return np.array([q1, planar.wrap((t2 - t1) - (self.theta2_0 - self.theta1_0))])

    def inverse_all(self, q1: float, q2: float) -> np.ndarray:
        """Crank offsets ``p4`` of both working modes for outputs ``(q1, q2)`` (NaN: unreachable)."""
        c = self.endpoint(q1, q2)
        pts = planar.circle_intersections(self.f, self.l4, c, self.l3)
        if pts is None:
            return np.full(2, np.nan)
        return planar.wrap(planar.angle_of(pts - self.f) - self.theta4_0)

    @functools.cached_property
    def working_mode(self) -> int:
        """Working mode (index into :meth:`inverse_all`) of the nominal pose."""
        p4 = self.inverse_all(0.0, self.forward(0.0, 0.0)[1])
        return int(np.argmin(np.abs(p4)))

    def inverse(self, q1: float, q2: float) -> np.ndarray:
        """Outputs ``(q1, q2)`` -> actuators ``(q1, p4)`` in the nominal working mode."""
        return np.array([q1, self.inverse_all(q1, q2)[self.working_mode]])

    def inverse_endpoint(self, c: np.ndarray) -> list[tuple[float, float]]:
        """All ``(θ_1, θ_4)`` placing both chain ends at ``c`` (up to four solutions)."""
        sols = []
        ch1 = planar.circle_intersections(np.zeros(2), self.l1, c, self.l2)
        ch2 = planar.circle_intersections(self.f, self.l4, c, self.l3)
        if ch1 is None or ch2 is None:
            return sols
        for p1 in ch1:
            for p4 in ch2:
                sols.append((float(planar.angle_of(p1)), float(planar.angle_of(p4 - self.f))))
        return sols

    def _angles(self, q1: float, p4: float) -> tuple[float, float, float, float]:
        t1 = self.theta1_0 + q1
        t4 = self.theta4_0 + p4
        t2 = float(self.forward_all(q1, p4)[planar.branch_index(self.branch)])
        c = self.l1 * planar.unit(t1) + self.l2 * planar.unit(t2)
        t3 = float(planar.angle_of(c - self.f - self.l4 * planar.unit(t4)))
        return t1, t2, t3, t4

    def jacobian(self, q1: float, p4: float) -> np.ndarray:
        """``J = d(q1, q2) / d(q1, p4)`` (module docstring)."""
        t1, t2, t3, t4 = self._angles(q1, p4)
        den = self.l2 * np.sin(t3 - t2)
        dt2_dt1 = -self.l1 * np.sin(t3 - t1) / den
        dt2_dt4 = self.l4 * np.sin(t3 - t4) / den
        return np.array([[1.0, 0.0], [dt2_dt1 - 1.0, dt2_dt4]])

    def motor_torques(self, q1: float, p4: float, tau_out: np.ndarray) -> np.ndarray:
        """Output torques ``(tau_1, tau_2)`` -> actuator torques: ``tau_m = J^T tau_out``."""
        return self.jacobian(q1, p4).T @ np.asarray(tau_out, dtype=float)

    def singularity_measure(self, q1: float, p4: float) -> float:
        t2 = self.forward_all(q1, p4)
        if not np.all(np.isfinite(t2)):
            return 0.0
        _, t2, t3, t4 = self._angles(q1, p4)
        return min(planar.sin_between(t3, t2), planar.sin_between(t3, t4))

    def singularities(self, n: int = 41) -> list[tuple[float, float]]:
        """Output pairs of the target box where the mechanism is singular (measure < threshold)."""
        found = []
        for q1 in np.linspace(*self.q1_range, n):
            for q2 in np.linspace(*self.q2_range, n):
                p4 = self.inverse(q1, q2)[1]
                if not np.isfinite(p4) or self.singularity_measure(q1, p4) < planar.SINGULARITY_THRESHOLD:
                    found.append((float(q1), float(q2)))
        return found

    @property
    def coupler_reference(self) -> float:
        """Coupler angle ``θ_3`` at q = 0: from the crank tip towards the nominal end of link 2."""
        p1 = self.l1 * planar.unit(self.theta1_0)
        c = p1 + self.l2 * planar.unit(self.theta2_0)
        return float(planar.angle_of(c - self.f - self.l4 * planar.unit(self.theta4_0)))

    def coupler_joint(self, q1: float, p4: float) -> float:
        """Passive coupler joint angle (relative to the crank, zero at q = 0) at actuators ``(q1, p4)``."""
        _, _, t3, t4 = self._angles(q1, p4)
        return float(planar.wrap((t3 - t4) - (self.coupler_reference - self.theta4_0)))

    @functools.lru_cache(maxsize=None)
    def fit_polynomial(self, n: int = 401) -> tuple[np.ndarray, float, float]:
        """Degree-4 least-squares fit ``q_2 ~ sum_i a_i (p_4 - q_1)^i`` over ``q2_range`` (coaxial only).

        Returns ``(a, max_error_rad, rms_error_rad)``.
        """
        if np.any(self.f != 0.0):
            raise ValueError("five_bar: the polynomial representation needs coaxial actuated pivots (ground = 0)")
        q2 = np.linspace(*self.q2_range, n)
        x = np.array([self.inverse(0.0, q)[1] for q in q2])
        basis = np.vander(x, 5, increasing=True)
        a, *_ = np.linalg.lstsq(basis, q2, rcond=None)
        err = basis @ a - q2
        return a, float(np.max(np.abs(err))), float(np.sqrt(np.mean(err**2)))

    def linear_inverse(self) -> np.ndarray:
        """``J^{-1}`` at the nominal pose: the ideal linear map outputs -> actuators."""
        return np.linalg.inv(self.jacobian(0.0, 0.0))


# ---------------------------------------------------------------------- MuJoCo elements
@dataclasses.dataclass(frozen=True)
class FiveBarNames:
    crank: str
    coupler: str
    coupler_tip_site: str
    attachment_site: str
    equality: str
    link1_joint: str = ""   # poly representation: the chain-1 joints (knee, ankle)
    link2_joint: str = ""


def nominal_points(params: FiveBarParams) -> dict[str, np.ndarray]:
    """Joint and site positions at q = 0 in the plane (A = chain-1 base pivot = origin).

    ``C`` is the end of link 2 at its nominal angle ``θ_2^0`` and ``D`` the coupler tip, the coupler
    pointing from P4 towards C. A near-closed nominal (e.g. BRUCE's 0.16945 m shank against its
    0.1695 m coupler) leaves ``|C - D|`` = the length mismatch at q = 0; every solved pose closes it.
    """
    p1 = params.l1 * planar.unit(params.theta1_0)
    c = p1 + params.l2 * planar.unit(params.theta2_0)
    p4 = params.f + params.l4 * planar.unit(params.theta4_0)
    d = p4 + params.l3 * planar.unit(params.coupler_reference)
    return {"A": np.zeros(2), "P1": p1, "C": c, "F": params.f, "P4": p4, "D": d}


def add_closed(spec: mujoco.MjSpec, params: FiveBarParams, names: FiveBarNames, crank_body: mujoco.MjsBody,
               distal_body: mujoco.MjsBody, distal_origin_uv: np.ndarray, softness: ConstraintSoftness) -> None:
    """Add the coupler (link 3) on the crank body and the point constraint C = D (eq. 4).

    ``crank_body`` turns with link 4 about F (its origin); ``distal_body`` carries link 2 and has
    its origin at ``distal_origin_uv`` (plane coordinates relative to A: the joint P1 at the
    nominal pose). Both bodies are in the frame orientation of the mechanism plane at q = 0.
    """
    pts = nominal_points(params)
    coupler = mjcf.add_rod_body(crank_body, names.coupler, planar.plane_to_body(pts["P4"] - pts["F"]),
                                planar.plane_to_body(pts["D"] - pts["P4"]))
    mjcf.add_hinge(coupler, names.coupler, (0, 1, 0), mjcf.PASSIVE_JOINT)
    coupler.add_site(name=names.coupler_tip_site, pos=list(planar.plane_to_body(pts["D"] - pts["P4"])))
    distal_body.add_site(name=names.attachment_site,
                         pos=list(planar.plane_to_body(pts["C"] - np.asarray(distal_origin_uv))))
    mjcf.add_connect(spec, names.equality, names.coupler_tip_site, names.attachment_site, softness)


def add_closed_rod(spec: mujoco.MjSpec, params: FiveBarParams, names: FiveBarNames, crank_body: mujoco.MjsBody,
                   distal_body: mujoco.MjsBody, distal_origin_uv: np.ndarray, softness: ConstraintSoftness) -> None:
    """Close the loop with the coupler (link 3) as a distance constraint |P4 C| = l3 (eq. 4's loop
    without the coupler body: :func:`bruce_rl.mechanisms.mjcf.add_rod`). Arguments as :func:`add_closed`."""
    pts = nominal_points(params)
    pin = f"{names.equality}_crank_pin"
    crank_body.add_site(name=pin, pos=list(planar.plane_to_body(pts["P4"] - pts["F"])))
    distal_body.add_site(name=names.attachment_site,
                         pos=list(planar.plane_to_body(pts["C"] - np.asarray(distal_origin_uv))))
    mjcf.add_rod(spec, names.equality, pin, names.attachment_site, params.l3,
                 float(np.linalg.norm(pts["C"] - pts["P4"])), softness)


def add_closed_poly(spec: mujoco.MjSpec, params: FiveBarParams, names: FiveBarNames,
                    softness: ConstraintSoftness) -> None:
    """Close the chain with ``q_2 = P(p_4 - q_1)`` on two fixed tendons (module docstring)."""
    a, _, _ = params.fit_polynomial()
    out = f"{names.equality}_output"
    rel = f"{names.equality}_relative_crank"
    mjcf.add_fixed_tendon(spec, out, {names.link2_joint: 1.0})
    mjcf.add_fixed_tendon(spec, rel, {names.crank: 1.0, names.link1_joint: -1.0})
    mjcf.add_polynomial(spec, names.equality, "tendon", out, rel, a, softness)
