r"""Four-bar linkage: one motor, one output, a nonlinear transmission (paper §III-C, eqs. 5-8).

Links are numbered as in eq. (5): 0 the actuated input crank (length ``L_0``, angle ``θ_0``),
1 the coupler (``L_1``, ``θ_1``), 2 the output rocker (``L_2``, ``θ_2``) and 3 the ground link
(``L_3``, ``θ_3``), all angles absolute in the mechanism plane. The input pivot A is the origin and
the output pivot D sits at ``(L_3, 0)``; the loop closes through B = A + L_0 R(θ_0) e_1 and
C = B + L_1 R(θ_1) e_1 = D + L_2 R(θ_2) e_1. The rocker and the ground are both measured from
the output pivot D (rocker D -> C, ground D -> A, so ``θ_3 = π``). With this reading the printed
eq. (5) is exactly the input/output velocity ratio (the tests check it against a finite difference
of the closed form):

    ρ_4 = θ̇_0 / θ̇_2 = L_2 sin(θ_1 - θ_2) / (L_2 sin(θ_1 - θ_2) - L_3 sin(θ_1 - θ_3)),      (5)

and the output torque is ``tau_out = ρ_4 tau_in`` (the torque ratio is the reciprocal of the
velocity ratio).

Closed form: C lies on the circles (B, L_1) and (D, L_2); the two intersections are the two
assembly branches (``branch = +1``: C to the left of B -> D). The branch is chosen once, by
continuity from the nominal configuration, and kept while no singularity is crossed.
Singularities: the coupler collinear with the rocker (``θ_1 = θ_2 mod π``: the input reaches
a limit position, ρ_4 -> 0) or with the crank (``θ_1 = θ_0 mod π``: the output's dead centre,
ρ_4 -> ∞); the measure is ``min(|sin(θ_1 - θ_2)|, |sin(θ_1 - θ_0)|)``.

Polynomial representation (eqs. 6-8): ``y - y_0 = a^T φ(x - x_0)`` with ``x`` the motor and ``y``
the output angle, fitted by least squares over the feasible range at degree 4, the most that
MuJoCo's ``polycoef`` holds; the loop representation closes the chain with a point constraint
between the coupler tip and the rocker tip instead, and so keeps the singularities.
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np

from bruce_rl.mechanisms import mjcf, planar
from bruce_rl.mechanisms.backlash import ConstraintSoftness

POLY_DEGREE = 4  # MuJoCo's polycoef holds a_0..a_4.


@dataclasses.dataclass(frozen=True)
class FourBarParams:
    """Link lengths (m), nominal output angle and the output range the linkage must cover.

    ``output_nominal_rad`` is ``θ_2`` at the nominal pose; ``output_range_rad`` is the range of the
    output about it (rad, relative) over which the loop must close.
    """

    crank_m: float
    coupler_m: float
    rocker_m: float
    ground_m: float
    output_nominal_rad: float = np.pi / 2
    output_range_rad: tuple[float, float] = (-1.0, 1.0)
    branch: int = 1

    def __post_init__(self) -> None:
        for name in ("crank_m", "coupler_m", "rocker_m", "ground_m"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0.0:
                raise ValueError(f"four_bar.{name} must be a length > 0 m (valid range (0, inf)), got {value!r}")
        planar.branch_index(self.branch)
        lo, hi = self.output_range_rad
        if not lo < 0.0 < hi:
            raise ValueError(f"four_bar.output_range_rad must contain 0 (lo < 0 < hi), got {self.output_range_rad!r}")
        # The loop closes at output angle y iff |L_1 - L_0| <= |C(y) - A| <= L_1 + L_0.
        ys = self.output_nominal_rad + np.linspace(lo, hi, 201)
        spans = np.hypot(*(np.array([self.ground_m, 0.0])[:, None]
                           + self.rocker_m * np.stack([np.cos(ys), np.sin(ys)])))
        c_lo = float(spans.max() - self.crank_m)
        c_hi = float(spans.min() + self.crank_m)
        if not (c_lo <= self.coupler_m <= c_hi and spans.min() >= abs(self.coupler_m - self.crank_m) - 1e-12):
            valid = f"[{c_lo:.6g}, {c_hi:.6g}] m" if c_lo <= c_hi else "none (shorten the range or the rocker)"
            raise ValueError(
                f"four_bar.coupler_m={self.coupler_m:.6g} m cannot close the loop over output_range_rad="
                f"{self.output_range_rad} (crank {self.crank_m:.6g} m, rocker {self.rocker_m:.6g} m, ground "
                f"{self.ground_m:.6g} m); valid coupler_m for this range: {valid}")

    # ------------------------------------------------------------------ kinematics
    def _c_from_output(self, y: float) -> np.ndarray:
        return np.array([self.ground_m, 0.0]) + self.rocker_m * planar.unit(y)

    def forward_all(self, x: float) -> np.ndarray:
        """Output angle ``θ_2`` on both branches ``[+1, -1]`` for input ``θ_0 = x`` (NaN: no assembly)."""
        b = self.crank_m * planar.unit(x)
        pts = planar.circle_intersections(b, self.coupler_m, np.array([self.ground_m, 0.0]), self.rocker_m)
        if pts is None:
            return np.full(2, np.nan)
        return planar.angle_of(pts - np.array([self.ground_m, 0.0]))

    def coupler_angle(self, x: float, y: float) -> float:
        c = self._c_from_output(y)
        return float(planar.angle_of(c - self.crank_m * planar.unit(x)))

    def forward(self, x: float, branch: int | None = None) -> float:
        """Output angle on ``branch`` (default: the nominal branch)."""
        branch = self.branch if branch is None else branch
        return float(self.forward_all(x)[planar.branch_index(branch)])

    def inverse_all(self, y: float) -> np.ndarray:
        """Input angles ``θ_0`` that assemble output ``θ_2 = y`` (both B positions)."""
        pts = planar.circle_intersections(np.zeros(2), self.crank_m, self._c_from_output(y), self.coupler_m)
        if pts is None:
            return np.full(2, np.nan)
        return planar.angle_of(pts)

    @functools.cached_property
    def input_nominal_rad(self) -> float:
        """``θ_0`` at the nominal pose: the inverse solution that the nominal branch maps back to ``y_0``."""
        y0 = self.output_nominal_rad
        cands = [x for x in self.inverse_all(y0)
                 if np.isfinite(x) and abs(planar.wrap(self.forward(x) - y0)) < 1e-7]
        if not cands:
            raise ValueError(f"four_bar: output_nominal_rad={y0} is not reachable on branch {self.branch}; "
                             f"use branch={-self.branch}")
        return float(max(cands, key=self.singularity_measure))

    def _sweep(self, y_end: float, step: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """Continuation from the nominal pose to output ``y_end``: the inverse branch by continuity."""
        y0 = self.output_nominal_rad
        ys = np.linspace(y0, y_end, max(2, int(np.ceil(abs(y_end - y0) / step)) + 1))
        xs = np.full(ys.shape, np.nan)
        x = self.input_nominal_rad
        for i, y in enumerate(ys):
            cands = self.inverse_all(y)
            if not np.all(np.isfinite(cands)):
                break
            x = float(cands[np.argmin(np.abs(planar.wrap(cands - x)))])
            xs[i] = x
        return ys, xs

    @functools.cached_property
    def _inverse_table(self) -> tuple[np.ndarray, np.ndarray]:
        """One continuation over the whole output range (sorted output angles, their inputs)."""
        lo, hi = self.output_range_rad
        y_lo, x_lo = self._sweep(self.output_nominal_rad + lo)
        y_hi, x_hi = self._sweep(self.output_nominal_rad + hi)
        ys = np.concatenate([y_lo[::-1], y_hi[1:]])
        xs = np.concatenate([x_lo[::-1], x_hi[1:]])
        keep = np.isfinite(xs)
        return ys[keep], np.unwrap(xs[keep])

    def inverse(self, y: float) -> float:
        """Input angle for output ``y``, on the branch reached continuously from the nominal pose.

        Exact: the continuation (tabulated once over the output range) only picks which of the
        two closed-form solutions is the continuous one.
        """
        ys, xs = self._inverse_table
        if not ys[0] <= y <= ys[-1]:
            return float(self._sweep(y)[1][-1])
        guess = float(np.interp(y, ys, xs))
        cands = self.inverse_all(y)
        if not np.all(np.isfinite(cands)):
            return float("nan")
        return float(guess + planar.wrap(cands[np.argmin(np.abs(planar.wrap(cands - guess)))] - guess))

    def velocity_ratio(self, x: float) -> float:
        """``ρ_4 = θ̇_0 / θ̇_2`` by eq. (5), ground angle ``θ_3 = π`` (D -> A)."""
        y = self.forward(x)
        t1 = self.coupler_angle(x, y)
        num = self.rocker_m * np.sin(t1 - y)
        return float(num / (num - self.ground_m * np.sin(t1 - np.pi)))

    def jacobian(self, x: float) -> float:
        """``dθ_2/dθ_0 = 1/ρ_4``, also ``L_0 sin(θ_0 - θ_1) / (L_2 sin(θ_2 - θ_1))``."""
        y = self.forward(x)
        t1 = self.coupler_angle(x, y)
        return float(self.crank_m * np.sin(x - t1) / (self.rocker_m * np.sin(y - t1)))

    def output_torque(self, x: float, tau_in: float) -> float:
        """Static output torque for input torque ``tau_in`` (virtual work: ``tau_in = J tau_out``)."""
        return float(tau_in / self.jacobian(x))

    def singularity_measure(self, x: float) -> float:
        """``min(|sin(θ_1 - θ_2)|, |sin(θ_1 - θ_0)|)``: 0 at a singular (collinear) configuration."""
        y = self.forward(x)
        if not np.isfinite(y):
            return 0.0
        t1 = self.coupler_angle(x, y)
        return min(planar.sin_between(t1, y), planar.sin_between(t1, x))

    # ------------------------------------------------------------------ joint coordinates
    # The MuJoCo joints measure rotation from the nominal pose: q_motor = θ_0 - x_0,
    # q_out = θ_2 - y_0 (both hinges about +y, which turns the plane counter-clockwise).
    def output_from_motor(self, q_motor: float) -> float:
        return float(planar.wrap(self.forward(self.input_nominal_rad + q_motor) - self.output_nominal_rad))

    def motor_from_output(self, q_out: float) -> float:
        return float(planar.wrap(self.inverse(self.output_nominal_rad + q_out) - self.input_nominal_rad))

    @functools.lru_cache(maxsize=None)
    def motor_range(self) -> tuple[float, float]:
        """Motor joint range that moves the output over ``output_range_rad``."""
        lo, hi = self.output_range_rad
        xs = np.concatenate([self._sweep(self.output_nominal_rad + lo)[1], self._sweep(self.output_nominal_rad + hi)[1]])
        if not np.all(np.isfinite(xs)):
            raise ValueError(f"four_bar: the loop does not close over output_range_rad={self.output_range_rad}")
        qs = planar.wrap(xs - self.input_nominal_rad)
        return float(qs.min()), float(qs.max())

    def ratio_at_motor(self, q_motor: float) -> float:
        return self.velocity_ratio(self.input_nominal_rad + q_motor)

    def singularities(self, n: int = 401) -> list[float]:
        """Motor angles within the motor range where the singularity measure is below threshold."""
        qs = np.linspace(*self.motor_range(), n)
        return [float(q) for q in qs
                if self.singularity_measure(self.input_nominal_rad + q) < planar.SINGULARITY_THRESHOLD]

    def grashof_class(self) -> str:
        """Grashof classification with the input crank (link 0) as the driver and link 3 fixed."""
        lengths = {"crank": self.crank_m, "coupler": self.coupler_m, "rocker": self.rocker_m, "ground": self.ground_m}
        ordered = sorted(lengths.values())
        s, l = ordered[0], ordered[-1]
        p_q = ordered[1] + ordered[2]
        if abs(s + l - p_q) < 1e-9:
            return "change-point (s + l = p + q: all links can become collinear)"
        if s + l > p_q:
            return "non-Grashof triple rocker (no link turns fully)"
        shortest = min(lengths, key=lengths.get)
        return {"ground": "Grashof double crank (drag link)",
                "crank": "Grashof crank-rocker (the input crank turns fully)",
                "rocker": "Grashof rocker-crank (the output turns fully, the input rocks)",
                "coupler": "Grashof double rocker (the coupler turns fully)"}[shortest]

    @functools.lru_cache(maxsize=None)
    def fit_polynomial(self, n: int = 401, inverse: bool = False) -> tuple[np.ndarray, float, float]:
        """Least-squares fit of eqs. (6)-(8) in joint coordinates, degree 4 (MuJoCo's ``polycoef``).

        ``inverse=False``: ``q_out ~ sum_i a_i q_motor^i`` over the motor range, eq. (6) as printed.
        ``inverse=True``: ``q_motor ~ sum_i a_i q_out^i`` over the output range, eq. (6) with x and y
        exchanged. Near a dead centre ``dq_out/dq_motor`` grows without bound, which a polynomial of
        the motor angle cannot follow, while ``q_motor(q_out)`` stays smooth: the inverse fit errs
        four times less on BRUCE's four-bar. Returns ``(a, max_error_rad, rms_error_rad)`` with the
        errors in output radians either way (for the inverse fit: the output that solves
        ``P(q_out) = q_motor`` against the closed form).
        """
        if not inverse:
            qm = np.linspace(*self.motor_range(), n)
            qo = np.array([self.output_from_motor(q) for q in qm])
            basis = np.vander(qm, POLY_DEGREE + 1, increasing=True)  # φ(x - x0) of eq. (8)
            a, *_ = np.linalg.lstsq(basis, qo, rcond=None)
            err = basis @ a - qo
            return a, float(np.max(np.abs(err))), float(np.sqrt(np.mean(err**2)))
        qo = np.linspace(*self.output_range_rad, n)
        qm = np.array([self.motor_from_output(q) for q in qo])
        a, *_ = np.linalg.lstsq(np.vander(qo, POLY_DEGREE + 1, increasing=True), qm, rcond=None)
        err = np.array([polynomial_solve(a, m, q) - q for q, m in zip(qo, qm)])
        return a, float(np.max(np.abs(err))), float(np.sqrt(np.mean(err**2)))


def polynomial_solve(a: np.ndarray, value: float, guess: float) -> float:
    """The real root of ``sum_i a_i q^i = value`` nearest ``guess``."""
    roots = np.polynomial.Polynomial(np.asarray(a, dtype=float) - np.eye(len(a))[0] * value).roots()
    real = roots[np.abs(roots.imag) < 1e-9].real
    return float(real[np.argmin(np.abs(real - guess))]) if real.size else float("nan")


# ---------------------------------------------------------------------- MuJoCo elements
@dataclasses.dataclass(frozen=True)
class FourBarPlacement:
    """Where the linkage sits in the parent (ground-link) body, in that body's plane coordinates.

    ``input_pivot_uv`` is A and ``output_pivot_uv`` is D; their distance must equal ``ground_m``.
    """

    input_pivot_uv: np.ndarray
    output_pivot_uv: np.ndarray
    y_body: float

    def to_body(self, params: FourBarParams, p_mech: np.ndarray) -> np.ndarray:
        """Mechanism-frame point -> ground-body frame (x, y, z)."""
        d = np.asarray(self.output_pivot_uv) - np.asarray(self.input_pivot_uv)
        alpha = planar.angle_of(d)
        c, s = np.cos(alpha), np.sin(alpha)
        p = np.asarray(self.input_pivot_uv) + np.array([[c, -s], [s, c]]) @ np.asarray(p_mech)
        return planar.plane_to_body(p, self.y_body)


@dataclasses.dataclass(frozen=True)
class FourBarNames:
    motor: str
    output: str
    coupler: str
    coupler_tip_site: str
    rocker_tip_site: str
    equality: str


def nominal_points(params: FourBarParams) -> dict[str, np.ndarray]:
    x0, y0 = params.input_nominal_rad, params.output_nominal_rad
    b = params.crank_m * planar.unit(x0)
    c = np.array([params.ground_m, 0.0]) + params.rocker_m * planar.unit(y0)
    return {"A": np.zeros(2), "B": b, "C": c, "D": np.array([params.ground_m, 0.0])}


def add_closed(spec: mujoco.MjSpec, params: FourBarParams, names: FourBarNames, placement: FourBarPlacement,
               ground_body: mujoco.MjsBody, output_body: mujoco.MjsBody, motor_dyn: mjcf.JointDynamics,
               softness: ConstraintSoftness, representation: str, motor_range: tuple[float, float] | None = None) -> None:
    """Add the motor rotor and close the loop (``loop``: coupler + point constraint; ``rod``: the coupler
    as a distance constraint between B and C; ``poly``: eq. 6, inverted).

    ``output_body`` carries the output joint ``names.output`` with its origin at D.
    """
    pts = {k: placement.to_body(params, v) for k, v in nominal_points(params).items()}
    rotor = mjcf.add_link_body(ground_body, names.motor, pts["A"])
    mjcf.add_hinge(rotor, names.motor, (0, 1, 0), motor_dyn, motor_range)
    if representation == "loop":
        coupler = mjcf.add_rod_body(rotor, names.coupler, pts["B"] - pts["A"], pts["C"] - pts["B"])
        mjcf.add_hinge(coupler, names.coupler, (0, 1, 0), mjcf.PASSIVE_JOINT)
        coupler.add_site(name=names.coupler_tip_site, pos=list(pts["C"] - pts["B"]))
        output_body.add_site(name=names.rocker_tip_site, pos=list(pts["C"] - pts["D"]))
        mjcf.add_connect(spec, names.equality, names.coupler_tip_site, names.rocker_tip_site, softness)
    elif representation == "rod":
        pin = f"{names.equality}_crank_pin"  # B, on the motor's crank
        rotor.add_site(name=pin, pos=list(pts["B"] - pts["A"]))
        output_body.add_site(name=names.rocker_tip_site, pos=list(pts["C"] - pts["D"]))
        mjcf.add_rod(spec, names.equality, pin, names.rocker_tip_site, params.coupler_m,
                     float(np.linalg.norm(pts["C"] - pts["B"])), softness,
                     rgba=(0.2, 0.6, 0.9, 1.0))
    elif representation == "poly":
        # motor = P(output): the inverse fit (see FourBarParams.fit_polynomial).
        a, _, _ = params.fit_polynomial(inverse=True)
        mjcf.add_polynomial(spec, names.equality, "joint", names.motor, names.output, a, softness)
    else:
        raise ValueError(f"four-bar representation must be 'loop', 'rod' or 'poly', got {representation!r}")
