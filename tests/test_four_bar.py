"""Four-bar linkage (paper §III-C, eqs. 5-8): closure, Jacobian, eq. (5), torques, Grashof, fit.

Expectations come from the loop geometry itself (link lengths), from an independent closed-form
solution of the loop written here (Freudenstein form, not the module's circle intersection),
from finite differences, virtual work and hand-computed textbook cases.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from bruce_rl.mechanisms import planar
from bruce_rl.mechanisms.four_bar import POLY_DEGREE, FourBarParams

BRUCE = dict(crank_m=0.0325, coupler_m=0.20479, rocker_m=0.0245, ground_m=0.204949,
             output_nominal_rad=-np.pi / 2, branch=-1, output_range_rad=(-0.9, 1.35))
# Textbook crank-rocker (s + l = 1 + 3 < p + q = 2.5 + 3, shortest link = input crank).
# |C - A|^2 = 15.25 + 15 cos(theta_2) must lie in [(3 - 1)^2, (3 + 1)^2]: the rocker swings over
# cos(theta_2) in [-0.75, 0.05], i.e. theta_2 in [1.5208, 2.4189] rad.
TEXTBOOK = dict(crank_m=1.0, coupler_m=3.0, rocker_m=2.5, ground_m=3.0,
                output_nominal_rad=2.0, output_range_rad=(-0.4, 0.4), branch=1)
ROCKER_MIN = float(np.arccos(0.05))   # extended dead centre: |AC| = L_1 + L_0 = 4
ROCKER_MAX = float(np.arccos(-0.75))  # folded dead centre: |AC| = L_1 - L_0 = 2


@pytest.fixture(scope="module")
def bruce() -> FourBarParams:
    return FourBarParams(**BRUCE)


@pytest.fixture(scope="module")
def textbook() -> FourBarParams:
    return FourBarParams(**TEXTBOOK)


def exact_output(p: FourBarParams, x: float, branch: int) -> float:
    """Independent closed form of the loop (Freudenstein): theta_2 for input theta_0 = x.

    |D + L_2 u(y) - B|^2 = L_1^2  <=>  (D - B) . u(y) = k,  k = (L_1^2 - |D - B|^2 - L_2^2) / (2 L_2),
    so y = phi +- arccos(k / |D - B|); the branch is the side of C relative to B -> D
    (+1: C to the left, i.e. cross(D - B, C - B) > 0).
    """
    b = p.crank_m * np.array([np.cos(x), np.sin(x)])
    d = np.array([p.ground_m, 0.0])
    db = d - b
    r = np.hypot(*db)
    k = (p.coupler_m**2 - r**2 - p.rocker_m**2) / (2.0 * p.rocker_m)
    if abs(k) > r:
        return float("nan")
    phi = np.arctan2(db[1], db[0])
    for y in (phi + np.arccos(k / r), phi - np.arccos(k / r)):
        c = d + p.rocker_m * np.array([np.cos(y), np.sin(y)])
        cross = db[0] * (c - b)[1] - db[1] * (c - b)[0]
        if np.sign(cross) == branch:
            return float(np.arctan2(np.sin(y), np.cos(y)))
    raise AssertionError("no root on the requested branch")


def random_inputs(p: FourBarParams, n: int, seed: int) -> np.ndarray:
    lo, hi = p.motor_range()
    return p.input_nominal_rad + np.random.default_rng(seed).uniform(lo, hi, n)


def fd(f, x: float, h: float = 1e-6) -> float:
    return (f(x + h) - f(x - h)) / (2.0 * h)


# ---------------------------------------------------------------------------- closure
@pytest.mark.parametrize("name", ["bruce", "textbook"])
def test_loop_closes_at_random_inputs(name: str, request) -> None:
    p = request.getfixturevalue(name)
    a, d = np.zeros(2), np.array([p.ground_m, 0.0])
    for x in random_inputs(p, 40, seed=10):
        y = p.forward(x)
        b = a + p.crank_m * np.array([np.cos(x), np.sin(x)])
        c = d + p.rocker_m * np.array([np.cos(y), np.sin(y)])
        assert np.hypot(*(b - a)) == pytest.approx(p.crank_m, rel=1e-12)
        assert np.hypot(*(c - b)) == pytest.approx(p.coupler_m, rel=1e-10)
        assert np.hypot(*(c - d)) == pytest.approx(p.rocker_m, rel=1e-12)
        # the chosen branch: C on the documented side of B -> D
        cross = (d - b)[0] * (c - b)[1] - (d - b)[1] * (c - b)[0]
        assert np.sign(cross) == p.branch
        # and the independent closed form agrees
        assert planar.wrap(y - exact_output(p, x, p.branch)) == pytest.approx(0.0, abs=1e-10)


def test_forward_all_returns_both_branches(textbook: FourBarParams) -> None:
    for x in random_inputs(textbook, 10, seed=11):
        both = textbook.forward_all(x)
        assert planar.wrap(both[0] - exact_output(textbook, x, +1)) == pytest.approx(0.0, abs=1e-10)
        assert planar.wrap(both[1] - exact_output(textbook, x, -1)) == pytest.approx(0.0, abs=1e-10)


def test_no_assembly_gives_nan(bruce: FourBarParams) -> None:
    # BRUCE's input only rocks (rocker-crank): |D - B|^2 = L3^2 + L0^2 - 2 L3 L0 cos(x) must lie in
    # [(L1 - L2)^2, (L1 + L2)^2], i.e. cos(x) in [-0.714, 0.790]: the crank along +-u cannot close.
    for x_bad in (0.0, 0.5, np.pi, -2.5):
        assert np.isnan(exact_output(bruce, x_bad, -1))
        assert np.all(np.isnan(bruce.forward_all(x_bad)))
        assert bruce.singularity_measure(x_bad) == 0.0
    for x_ok in (0.7, 2.3, -0.7, -2.3):
        assert np.all(np.isfinite(bruce.forward_all(x_ok)))


def test_nominal_pose(bruce: FourBarParams, textbook: FourBarParams) -> None:
    for p in (bruce, textbook):
        y = exact_output(p, p.input_nominal_rad, p.branch)
        assert planar.wrap(y - p.output_nominal_rad) == pytest.approx(0.0, abs=1e-9)
        assert p.output_from_motor(0.0) == pytest.approx(0.0, abs=1e-9)
        assert p.motor_from_output(0.0) == pytest.approx(0.0, abs=1e-9)


# ---------------------------------------------------------------------------- derivatives
@pytest.mark.parametrize("name", ["bruce", "textbook"])
def test_jacobian_matches_finite_difference(name: str, request) -> None:
    p = request.getfixturevalue(name)
    for x in random_inputs(p, 25, seed=12):
        num = fd(lambda t: exact_output(p, t, p.branch), x)
        assert p.jacobian(x) == pytest.approx(num, rel=1e-6)


@pytest.mark.parametrize("name", ["bruce", "textbook"])
def test_velocity_ratio_eq5_is_reciprocal_of_finite_difference(name: str, request) -> None:
    p = request.getfixturevalue(name)
    for x in random_inputs(p, 25, seed=13):
        num = fd(p.forward, x)
        assert p.velocity_ratio(x) == pytest.approx(1.0 / num, rel=1e-6)


@pytest.mark.parametrize("name", ["bruce", "textbook"])
def test_output_torque_satisfies_virtual_work(name: str, request) -> None:
    """tau_in dx == tau_out dy for a small input displacement dx (dy from the exact loop)."""
    p = request.getfixturevalue(name)
    rng = np.random.default_rng(14)
    for x in random_inputs(p, 20, seed=15):
        tau_in = rng.normal()
        h = 1e-6
        dy = exact_output(p, x + h, p.branch) - exact_output(p, x - h, p.branch)
        tau_out = p.output_torque(x, tau_in)
        assert tau_out * dy == pytest.approx(tau_in * 2 * h, rel=1e-6)
        # the torque ratio is the velocity ratio (eq. 5): tau_out = rho_4 tau_in
        assert tau_out == pytest.approx(p.velocity_ratio(x) * tau_in, rel=1e-9)


def test_bruce_transmission_hand_checks(bruce: FourBarParams) -> None:
    # The motor range moves the output exactly over output_range_rad (the output is monotonic).
    lo, hi = bruce.motor_range()
    assert lo < 0.0 < hi
    x0, y0 = bruce.input_nominal_rad, bruce.output_nominal_rad
    assert planar.wrap(exact_output(bruce, x0 + lo, -1) - y0) == pytest.approx(-0.9, abs=1e-6)
    assert planar.wrap(exact_output(bruce, x0 + hi, -1) - y0) == pytest.approx(1.35, abs=1e-6)
    # Near the nominal pose the ratio is about the crank/rocker length ratio (short links, long coupler).
    assert bruce.ratio_at_motor(0.0) == pytest.approx(bruce.rocker_m / bruce.crank_m, rel=0.05)
    assert bruce.singularities() == []


# ---------------------------------------------------------------------------- joint coordinates
@pytest.mark.parametrize("name", ["bruce", "textbook"])
def test_motor_output_round_trip(name: str, request) -> None:
    p = request.getfixturevalue(name)
    rng = np.random.default_rng(16)
    lo, hi = p.output_range_rad
    for q_out in rng.uniform(lo, hi, 12):
        q_m = p.motor_from_output(q_out)
        # independent: the exact loop at that motor angle gives the requested output
        y = exact_output(p, p.input_nominal_rad + q_m, p.branch)
        assert planar.wrap(y - p.output_nominal_rad) == pytest.approx(q_out, abs=1e-9)
        assert p.output_from_motor(q_m) == pytest.approx(q_out, abs=1e-9)
    m_lo, m_hi = p.motor_range()
    for q_m in rng.uniform(m_lo, m_hi, 12):
        assert p.motor_from_output(p.output_from_motor(q_m)) == pytest.approx(q_m, abs=1e-9)


# ---------------------------------------------------------------------------- parallelogram
def test_parallelogram_has_unit_ratio_on_open_branch() -> None:
    # crank == rocker, coupler == ground: on the open branch ABCD stays a parallelogram, theta_2 == theta_0.
    p = FourBarParams(crank_m=1.0, coupler_m=2.0, rocker_m=1.0, ground_m=2.0,
                      output_nominal_rad=np.pi / 2, output_range_rad=(-1.0, 1.0), branch=1)
    assert p.input_nominal_rad == pytest.approx(np.pi / 2, abs=1e-12)
    for x in np.random.default_rng(17).uniform(0.1, np.pi - 0.1, 30):
        assert p.forward(x) == pytest.approx(x, abs=1e-12)
        assert p.velocity_ratio(x) == pytest.approx(1.0, abs=1e-12)
        assert p.jacobian(x) == pytest.approx(1.0, abs=1e-12)
        assert p.output_torque(x, 2.5) == pytest.approx(2.5, abs=1e-12)
    for q in np.linspace(*p.motor_range(), 9):
        assert p.output_from_motor(q) == pytest.approx(q, abs=1e-12)
    # for theta_0 in (0, pi) the other intersection (branch -1) is the crossed anti-parallelogram
    for x in (0.5, 1.5, 2.5):
        assert abs(planar.wrap(p.forward(x, branch=-1) - x)) > 0.1


# ---------------------------------------------------------------------------- Grashof
@pytest.mark.parametrize("lengths, nominal, rng_rad, expected", [
    # (crank, coupler, rocker, ground)
    ((1.0, 3.0, 2.5, 3.0), 2.0, (-0.4, 0.4), "crank-rocker"),        # s = crank, 1 + 3 < 2.5 + 3
    ((2.0, 3.0, 2.5, 1.0), np.pi / 2, (-1.0, 1.0), "double crank"),  # s = ground, 1 + 3 < 2 + 2.5
    ((3.0, 1.2, 2.5, 3.0), np.pi / 2, (-0.1, 0.1), "double rocker"),  # s = coupler, 1.2 + 3 < 3 + 2.5
    ((0.0325, 0.20479, 0.0245, 0.204949), -np.pi / 2, (-0.9, 1.35), "rocker-crank"),  # s = rocker (BRUCE)
    ((2.0, 4.0, 2.5, 3.0), np.pi / 2, (-0.2, 0.2), "non-Grashof"),   # 2 + 4 > 2.5 + 3
    ((1.0, 2.0, 1.0, 2.0), np.pi / 2, (-1.0, 1.0), "change-point"),  # 1 + 2 == 1 + 2
])
def test_grashof_classification(lengths, nominal, rng_rad, expected) -> None:
    crank, coupler, rocker, ground = lengths
    branch = -1 if expected == "rocker-crank" else 1
    p = FourBarParams(crank, coupler, rocker, ground, output_nominal_rad=nominal,
                      output_range_rad=rng_rad, branch=branch)
    assert expected in p.grashof_class()
    if expected.startswith("non"):
        assert "Grashof" in p.grashof_class()
    elif expected != "change-point":
        assert p.grashof_class().startswith("Grashof")


def test_grashof_behaviour_matches_classification() -> None:
    """Check the class against the motion itself: which links make full turns."""
    full_turn = np.linspace(-np.pi, np.pi, 721)
    crank_rocker = FourBarParams(**TEXTBOOK)
    ys = np.array([exact_output(crank_rocker, x, 1) for x in full_turn])
    assert np.all(np.isfinite(ys))  # the input crank turns fully ...
    assert ys.min() == pytest.approx(ROCKER_MIN, abs=1e-3) and ys.max() == pytest.approx(ROCKER_MAX, abs=1e-3)
    drag = FourBarParams(2.0, 3.0, 2.5, 1.0, output_nominal_rad=np.pi / 2, output_range_rad=(-1.0, 1.0))
    ys = np.unwrap([exact_output(drag, x, 1) for x in full_turn])
    assert np.all(np.isfinite(ys)) and ys[-1] - ys[0] == pytest.approx(2 * np.pi, abs=1e-6)  # both turn fully
    triple = FourBarParams(2.0, 4.0, 2.5, 3.0, output_nominal_rad=np.pi / 2, output_range_rad=(-0.2, 0.2))
    assert not np.all(np.isfinite([exact_output(triple, x, 1) for x in full_turn]))  # the input cannot


def test_grashof_change_point_tolerance() -> None:
    p = FourBarParams(1.0, 2.0, 1.0 + 1e-6, 2.0, output_nominal_rad=np.pi / 2, output_range_rad=(-1.0, 1.0))
    assert "change-point" not in p.grashof_class()


# ---------------------------------------------------------------------------- singularities
def test_measure_vanishes_at_the_input_limits(bruce: FourBarParams) -> None:
    """BRUCE's input rocks: its limit positions (coupler collinear with the rocker) have rho_4 -> 0."""
    x0 = bruce.input_nominal_rad
    for direction in (+1.0, -1.0):
        lo, hi = 0.0, np.pi  # bisection on whether the independent loop closes
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if np.isfinite(exact_output(bruce, x0 + direction * mid, -1)):
                lo = mid
            else:
                hi = mid
        m_lo, m_hi = bruce.motor_range()
        assert lo > (m_hi if direction > 0 else -m_lo)  # the limit lies outside the motor range
        previous = np.inf
        for gap in (1e-2, 1e-4, 1e-6, 1e-8):
            x = x0 + direction * (lo - gap)
            measure = bruce.singularity_measure(x)
            assert measure < previous
            previous = measure
            # at the limit B, C, D are collinear: sin(theta_1 - theta_2) -> 0, ~ sqrt(gap)
            assert measure < 2.0 * np.sqrt(gap)
            assert abs(bruce.velocity_ratio(x)) < 2.5 * np.sqrt(gap)
        assert previous < 1e-3


def test_measure_vanishes_at_output_dead_centres(textbook: FourBarParams) -> None:
    """Crank-rocker: the rocker's extremes are the dead centres (crank and coupler collinear)."""
    d = np.array([textbook.ground_m, 0.0])
    # extended: A, B, C collinear with B between A and C
    c = d + textbook.rocker_m * np.array([np.cos(ROCKER_MIN), np.sin(ROCKER_MIN)])
    x_ext = float(np.arctan2(c[1], c[0]))
    # folded: B beyond A on the line C -> A
    c = d + textbook.rocker_m * np.array([np.cos(ROCKER_MAX), np.sin(ROCKER_MAX)])
    x_fold = float(np.arctan2(c[1], c[0]) + np.pi)
    for x, y in ((x_ext, ROCKER_MIN), (x_fold, ROCKER_MAX)):
        assert textbook.forward(x) == pytest.approx(y, abs=1e-6)
        assert textbook.singularity_measure(x) < 1e-6
        assert abs(textbook.jacobian(x)) < 1e-5  # rho_4 -> infinity
        for gap in (1e-2, 1e-4):
            assert textbook.singularity_measure(x + gap) < 2.0 * gap


def test_singularities_found_when_range_reaches_a_dead_centre() -> None:
    near = dict(TEXTBOOK, output_range_rad=(ROCKER_MIN - TEXTBOOK["output_nominal_rad"] + 1e-4, 0.4))
    p = FourBarParams(**near)
    found = p.singularities()
    assert found, "the range touches the extended dead centre"
    lo, _ = p.motor_range()
    assert min(found) == pytest.approx(lo, abs=1e-9)  # at the end of the motor range that reaches it
    assert all(p.singularity_measure(p.input_nominal_rad + q) < planar.SINGULARITY_THRESHOLD for q in found)
    assert FourBarParams(**TEXTBOOK).singularities() == []


# ---------------------------------------------------------------------------- validation
def test_coupler_that_cannot_close_raises_with_valid_range() -> None:
    with pytest.raises(ValueError) as info:
        FourBarParams(**dict(BRUCE, coupler_m=0.3))
    msg = str(info.value)
    assert "coupler_m" in msg
    match = re.search(r"valid coupler_m for this range: \[([0-9.eE+-]+), ([0-9.eE+-]+)\] m", msg)
    assert match, msg
    c_lo, c_hi = float(match.group(1)), float(match.group(2))
    assert c_lo < BRUCE["coupler_m"] < c_hi
    # Independent check of the interval: the loop closes at output y iff |L1 - L0| <= |C(y) - A| <= L1 + L0.
    ys = BRUCE["output_nominal_rad"] + np.linspace(*BRUCE["output_range_rad"], 2001)
    spans = np.hypot(BRUCE["ground_m"] + BRUCE["rocker_m"] * np.cos(ys), BRUCE["rocker_m"] * np.sin(ys))
    assert c_lo == pytest.approx(spans.max() - BRUCE["crank_m"], rel=1e-4)
    assert c_hi == pytest.approx(spans.min() + BRUCE["crank_m"], rel=1e-4)
    # inside the reported interval the mechanism builds and closes over the whole range
    inside = FourBarParams(**dict(BRUCE, coupler_m=0.5 * (c_lo + c_hi)))
    lo, hi = inside.motor_range()
    for q in np.linspace(lo, hi, 25):
        assert np.isfinite(exact_output(inside, inside.input_nominal_rad + q, -1))
    for bad in (c_lo * 0.99, c_hi * 1.01):
        with pytest.raises(ValueError, match="coupler_m"):
            FourBarParams(**dict(BRUCE, coupler_m=bad))


def test_range_with_no_valid_coupler_says_none() -> None:
    # A rocker longer than the ground swept over a wide range: no single coupler can close.
    with pytest.raises(ValueError, match="valid coupler_m for this range: none"):
        FourBarParams(1.0, 3.0, 2.5, 3.0, output_nominal_rad=2.0, output_range_rad=(-3.0, 3.0))


@pytest.mark.parametrize("name", ["crank_m", "coupler_m", "rocker_m", "ground_m"])
@pytest.mark.parametrize("bad", [-0.01, 0.0, float("nan")])
def test_invalid_length_raises_naming_parameter(name: str, bad: float) -> None:
    with pytest.raises(ValueError) as info:
        FourBarParams(**dict(BRUCE, **{name: bad}))
    msg = str(info.value)
    assert f"four_bar.{name}" in msg and "(0, inf)" in msg


def test_invalid_branch_and_range_raise() -> None:
    with pytest.raises(ValueError, match="branch"):
        FourBarParams(**dict(BRUCE, branch=0))
    with pytest.raises(ValueError, match="output_range_rad"):
        FourBarParams(**dict(BRUCE, output_range_rad=(0.1, 0.5)))


def test_unreachable_nominal_branch_raises() -> None:
    p = FourBarParams(**dict(TEXTBOOK, branch=-1))
    with pytest.raises(ValueError, match="branch=1"):
        _ = p.input_nominal_rad


# ---------------------------------------------------------------------------- polynomial fit (eqs. 6-8)
@pytest.mark.parametrize("name", ["bruce", "textbook"])
def test_fit_polynomial_reports_its_true_error(name: str, request) -> None:
    p = request.getfixturevalue(name)
    a, max_err, rms_err = p.fit_polynomial()
    assert a.shape == (POLY_DEGREE + 1,) == (5,)
    lo, hi = p.motor_range()
    q = np.linspace(lo, hi, 4001)
    exact = np.array([planar.wrap(exact_output(p, p.input_nominal_rad + qq, p.branch) - p.output_nominal_rad)
                      for qq in q])
    poly = sum(a[i] * q**i for i in range(5))  # q_out ~ sum_i a_i q_motor^i
    err = np.abs(poly - exact)
    assert max_err == pytest.approx(err.max(), rel=0.10)
    assert rms_err == pytest.approx(np.sqrt(np.mean(err**2)), rel=0.10)
    assert rms_err <= max_err
    # q = 0 is the nominal pose, so the constant term is small and the linear term ~ 1/rho_4(0)
    assert abs(a[0]) <= max_err + 1e-12
    assert a[1] == pytest.approx(1.0 / p.ratio_at_motor(0.0), rel=0.15)
    # A least-squares degree-4 fit of the exact curve on the same grid has no smaller max error
    # by more than a few percent (the module's fit is a genuine best fit).
    ref = np.polynomial.polynomial.polyfit(q, exact, 4)
    ref_err = np.abs(np.polynomial.polynomial.polyval(q, ref) - exact)
    assert err.max() <= 1.1 * ref_err.max()


def test_fit_polynomial_exact_for_parallelogram() -> None:
    p = FourBarParams(crank_m=1.0, coupler_m=2.0, rocker_m=1.0, ground_m=2.0,
                      output_nominal_rad=np.pi / 2, output_range_rad=(-1.0, 1.0))
    a, max_err, rms_err = p.fit_polynomial()
    np.testing.assert_allclose(a, [0.0, 1.0, 0.0, 0.0, 0.0], atol=1e-9)
    assert max_err < 1e-9 and rms_err < 1e-9
