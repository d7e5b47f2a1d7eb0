"""Five-bar linkage (paper §III-B, eqs. 2-4): closure, inverse, Jacobian, torques, singularities.

Expectations are independent of the module: an own law-of-cosines solution of the loop, link
lengths, finite differences, virtual work and hand-built singular geometries.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from bruce_rl.mechanisms import planar
from bruce_rl.mechanisms.five_bar import FiveBarParams


def u(theta: float) -> np.ndarray:
    return np.array([np.cos(theta), np.sin(theta)])


def ang(v: np.ndarray) -> float:
    return float(np.arctan2(v[1], v[0]))


def wrap(a: float) -> float:
    return float(np.arctan2(np.sin(a), np.cos(a)))


def build(l1: float, theta1_0: float, c0: np.ndarray, l4: float, l3: float, elbow: int,
          ground=(0.0, 0.0), q1_range=(-0.15, 0.15), q2_range=(-0.2, 0.2)) -> FiveBarParams:
    """A five-bar whose nominal pose closes exactly at end point ``c0`` (law of cosines at F)."""
    f = np.asarray(ground, dtype=float)
    p1 = l1 * u(theta1_0)
    l2 = float(np.hypot(*(c0 - p1)))
    d = float(np.hypot(*(c0 - f)))
    alpha = np.arccos((l4**2 + d**2 - l3**2) / (2 * l4 * d))
    theta4_0 = ang(c0 - f) + elbow * alpha
    return FiveBarParams(l1=l1, l2=l2, l3=l3, l4=l4, theta1_0=theta1_0, theta2_0=ang(c0 - p1),
                         theta4_0=float(theta4_0), ground=tuple(ground), q1_range=q1_range, q2_range=q2_range)


# Symmetric textbook five-bar: base pivots 1 m apart, unit cranks, end point above the middle.
SIMPLE_C0 = np.array([0.5, 1.6])
SIMPLE_L3 = float(np.hypot(*(SIMPLE_C0 - (np.array([1.0, 0.0]) + u(np.pi - 2.0)))))


def simple_params(**kw) -> FiveBarParams:
    args = dict(l1=1.0, theta1_0=2.0, c0=SIMPLE_C0, l4=1.0, l3=SIMPLE_L3, elbow=-1, ground=(1.0, 0.0))
    args.update(kw)
    return build(**args)


BRUCE = dict(l1=float(np.hypot(0.0503411, 0.1618)), l2=0.03, l3=0.1695, l4=0.03,
             theta1_0=float(np.arctan2(0.0503411, -0.1618)), theta2_0=float(np.arctan2(-0.03, 0.0)),
             theta4_0=-np.pi / 2, q1_range=(0.0, 2.4435), q2_range=(-1.2566, 1.0472))


@pytest.fixture(scope="module")
def simple() -> FiveBarParams:
    return simple_params()


@pytest.fixture(scope="module")
def bruce() -> FiveBarParams:
    return FiveBarParams(**BRUCE)


def exact_theta2(p: FiveBarParams, q1: float, p4: float, branch: int) -> float:
    """Own closed form: theta_2 by the law of cosines in triangle P1-C-P4 (+1: C left of P1 -> P4)."""
    p1 = p.l1 * u(p.theta1_0 + q1)
    pp4 = np.asarray(p.ground, float) + p.l4 * u(p.theta4_0 + p4)
    d = float(np.hypot(*(pp4 - p1)))
    cos_a = (p.l2**2 + d**2 - p.l3**2) / (2 * p.l2 * d)
    if abs(cos_a) > 1:
        return float("nan")
    return wrap(ang(pp4 - p1) + branch * np.arccos(cos_a))


def random_outputs(p: FiveBarParams, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(*p.q1_range, n), rng.uniform(*p.q2_range, n)])


def fd_jacobian(p: FiveBarParams, q1: float, p4: float, h: float = 1e-6) -> np.ndarray:
    cols = []
    for e in np.eye(2):
        plus = p.forward(q1 + h * e[0], p4 + h * e[1])
        minus = p.forward(q1 - h * e[0], p4 - h * e[1])
        cols.append((plus - minus) / (2 * h))
    return np.column_stack(cols)


# ---------------------------------------------------------------------------- geometry
def test_endpoint_hand_computed(bruce: FiveBarParams, simple: FiveBarParams) -> None:
    # BRUCE at q = 0: P1 = (-0.1618, 0.0503411), link 2 straight down by 0.03 in v.
    np.testing.assert_allclose(bruce.endpoint(0.0, 0.0), [-0.1618, 0.0503411 - 0.03], atol=1e-12)
    np.testing.assert_allclose(simple.endpoint(0.0, 0.0), SIMPLE_C0, atol=1e-12)
    # q2 turns link 2 about P1; q1 turns the whole chain 1 about A (q2 is relative to link 1).
    p1 = simple.l1 * u(2.0)
    np.testing.assert_allclose(simple.endpoint(0.0, 0.2), p1 + simple.l2 * u(simple.theta2_0 + 0.2), atol=1e-12)
    c = SIMPLE_C0
    rot = np.array([[np.cos(0.1), -np.sin(0.1)], [np.sin(0.1), np.cos(0.1)]])
    np.testing.assert_allclose(simple.endpoint(0.1, 0.0), rot @ c, atol=1e-12)


def test_simple_nominal_closes(simple: FiveBarParams) -> None:
    assert simple.forward(0.0, 0.0) == pytest.approx([0.0, 0.0], abs=1e-12)
    assert simple.inverse(0.0, 0.0) == pytest.approx([0.0, 0.0], abs=1e-12)


@pytest.mark.parametrize("name", ["simple", "bruce"])
def test_forward_closes_the_loop(name: str, request) -> None:
    p = request.getfixturevalue(name)
    f = np.asarray(p.ground, float)
    for q1, q2 in random_outputs(p, 40, seed=20):
        _, p4 = p.inverse(q1, q2)
        out = p.forward(q1, p4)
        t1, t2 = p.theta1_0 + q1, p.theta1_0 + q1 + (p.theta2_0 - p.theta1_0) + out[1]
        c = p.l1 * u(t1) + p.l2 * u(t2)                        # eq. (2)
        pp4 = f + p.l4 * u(p.theta4_0 + p4)
        t3 = ang(c - pp4)
        d = pp4 + p.l3 * u(t3)                                 # eq. (3)
        assert np.hypot(*(c - pp4)) == pytest.approx(p.l3, rel=1e-10)
        assert np.hypot(*(c - d)) == pytest.approx(0.0, abs=1e-12)  # eq. (4)
        # the branch and theta_2 agree with an own law-of-cosines solution
        assert wrap(t2 - exact_theta2(p, q1, p4, p.branch)) == pytest.approx(0.0, abs=1e-10)
        assert out[0] == q1


@pytest.mark.parametrize("name", ["simple", "bruce"])
def test_inverse_forward_round_trip(name: str, request) -> None:
    p = request.getfixturevalue(name)
    for q1, q2 in random_outputs(p, 40, seed=21):
        act = p.inverse(q1, q2)
        assert act[0] == q1
        np.testing.assert_allclose(p.forward(*act), [q1, q2], atol=1e-10)
        np.testing.assert_allclose(p.inverse(*p.forward(*act)), act, atol=1e-10)
        # the inverse places the crank so that the coupler spans exactly P4 -> C
        c = p.endpoint(q1, q2)
        pp4 = np.asarray(p.ground, float) + p.l4 * u(p.theta4_0 + act[1])
        assert np.hypot(*(c - pp4)) == pytest.approx(p.l3, rel=1e-10)


def test_inverse_all_two_working_modes(simple: FiveBarParams) -> None:
    for q1, q2 in random_outputs(simple, 10, seed=22):
        c = simple.endpoint(q1, q2)
        modes = simple.inverse_all(q1, q2)
        assert abs(wrap(modes[0] - modes[1])) > 1e-3
        for p4 in modes:
            pp4 = np.asarray(simple.ground, float) + simple.l4 * u(simple.theta4_0 + p4)
            assert np.hypot(*(c - pp4)) == pytest.approx(simple.l3, rel=1e-10)


def test_inverse_endpoint_four_solutions(simple: FiveBarParams, bruce: FiveBarParams) -> None:
    for p in (simple, bruce):
        f = np.asarray(p.ground, float)
        for q1, q2 in random_outputs(p, 10, seed=23):
            c = p.endpoint(q1, q2)
            sols = p.inverse_endpoint(c)
            assert len(sols) == 4
            assert len({(round(a, 9), round(b, 9)) for a, b in sols}) == 4  # distinct
            for t1, t4 in sols:
                assert np.hypot(*(c - p.l1 * u(t1))) == pytest.approx(p.l2, rel=1e-10)      # chain 1 end
                assert np.hypot(*(c - f - p.l4 * u(t4))) == pytest.approx(p.l3, rel=1e-10)  # chain 2 end
            # the nominal working mode is one of them
            p4 = p.inverse(q1, q2)[1]
            assert any(abs(wrap(t1 - p.theta1_0 - q1)) < 1e-9 and abs(wrap(t4 - p.theta4_0 - p4)) < 1e-9
                       for t1, t4 in sols)


def test_inverse_endpoint_unreachable_point(simple: FiveBarParams) -> None:
    assert simple.inverse_endpoint(np.array([10.0, 10.0])) == []


# ---------------------------------------------------------------------------- Jacobian and torques
@pytest.mark.parametrize("name", ["simple", "bruce"])
def test_jacobian_matches_finite_differences(name: str, request) -> None:
    p = request.getfixturevalue(name)
    for q1, q2 in random_outputs(p, 25, seed=24):
        _, p4 = p.inverse(q1, q2)
        j = p.jacobian(q1, p4)
        np.testing.assert_allclose(j, fd_jacobian(p, q1, p4), rtol=1e-6, atol=1e-7)
        assert j[0, 0] == 1.0 and j[0, 1] == 0.0  # q1 is itself an actuator


@pytest.mark.parametrize("name", ["simple", "bruce"])
def test_torque_map_satisfies_virtual_work(name: str, request) -> None:
    """tau_m . d(actuators) == tau_out . d(outputs) for small actuator displacements."""
    p = request.getfixturevalue(name)
    rng = np.random.default_rng(25)
    h = 1e-6
    for q1, q2 in random_outputs(p, 20, seed=26):
        act = p.inverse(q1, q2)
        tau_out = rng.normal(size=2)
        tau_m = p.motor_torques(act[0], act[1], tau_out)
        for _ in range(3):
            d = rng.normal(size=2)
            dq = (p.forward(*(act + h * d)) - p.forward(*(act - h * d))) / (2 * h)
            assert tau_m @ d == pytest.approx(tau_out @ dq, rel=1e-6, abs=1e-9)


def test_linear_inverse_is_nominal_inverse_jacobian(simple: FiveBarParams) -> None:
    j_inv = simple.linear_inverse()
    np.testing.assert_allclose(j_inv @ fd_jacobian(simple, 0.0, 0.0), np.eye(2), atol=1e-6)


# ---------------------------------------------------------------------------- singularities
def test_bruce_box_has_no_singularity(bruce: FiveBarParams) -> None:
    assert bruce.singularities() == []
    for q1, q2 in random_outputs(bruce, 30, seed=27):
        assert bruce.singularity_measure(q1, bruce.inverse(q1, q2)[1]) > planar.SINGULARITY_THRESHOLD
        assert abs(np.linalg.det(fd_jacobian(bruce, *bruce.inverse(q1, q2)))) > 1e-3


def test_simple_box_has_no_singularity(simple: FiveBarParams) -> None:
    assert simple.singularities(n=15) == []


def _box_distances(p: FiveBarParams, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q1s, q2s = np.meshgrid(np.linspace(*p.q1_range, n), np.linspace(*p.q2_range, n), indexing="ij")
    f = np.asarray(p.ground, float)
    dist = np.array([[np.hypot(*(p.l1 * u(p.theta1_0 + a) + p.l2 * u(p.theta2_0 + a + b) - f))
                      for a, b in zip(r1, r2)] for r1, r2 in zip(q1s, q2s)])
    return q1s, q2s, dist


def test_crank_coupler_collinear_box_is_singular() -> None:
    """l3 + l4 == the farthest end-point distance over the box: links 3 and 4 align there (type I)."""
    ref = simple_params()
    q1s, q2s, dist = _box_distances(ref, 41)
    i, k = np.unravel_index(np.argmax(dist), dist.shape)
    # the farthest point is a corner of the box, so every grid over the box contains it
    assert i in (0, 40) and k in (0, 40)
    l3 = float(dist.max() - ref.l4)
    p = simple_params(l3=l3)
    q1, q2 = float(q1s[i, k]), float(q2s[i, k])
    _, p4 = p.inverse(q1, q2)
    # F, P4 and C are collinear: the crank points straight at the end point
    f = np.asarray(p.ground, float)
    c, pp4 = p.endpoint(q1, q2), f + p.l4 * u(p.theta4_0 + p4)
    cross = (pp4 - f)[0] * (c - f)[1] - (pp4 - f)[1] * (c - f)[0]
    assert abs(cross) < 1e-6
    assert p.singularity_measure(q1, p4) < 1e-3
    found = p.singularities()
    assert (q1, q2) in [(pytest.approx(a, abs=1e-12), pytest.approx(b, abs=1e-12)) for a, b in found]
    # type I: the crank loses control of the output there, det J -> 0
    assert abs(np.linalg.det(p.jacobian(q1, p4))) < 1e-2 * abs(np.linalg.det(ref.jacobian(0.0, 0.0)))
    # a coupler slightly longer than needed leaves the box regular
    assert simple_params(l3=l3 + 0.1).singularities(n=15) == []


def test_distal_coupler_collinear_is_singular(simple: FiveBarParams) -> None:
    """Links 2 and 3 collinear (type II): at the crank angle where the circles about P1 and P4 touch."""
    # Bisection on the crank offset p4 where the own closed form stops assembling: turning the crank
    # clockwise from the nominal pose pulls P4 away from P1 until |P1 - P4| = l2 + l3.
    lo, hi = 0.0, -np.pi / 4
    assert np.isfinite(exact_theta2(simple, 0.0, lo, simple.branch))
    assert np.isnan(exact_theta2(simple, 0.0, hi, simple.branch))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if np.isfinite(exact_theta2(simple, 0.0, mid, simple.branch)):
            lo = mid
        else:
            hi = mid
    p1 = simple.l1 * u(simple.theta1_0)
    pp4 = np.asarray(simple.ground, float) + simple.l4 * u(simple.theta4_0 + lo)
    assert np.hypot(*(pp4 - p1)) == pytest.approx(simple.l2 + simple.l3, rel=1e-9)
    previous = np.inf
    for gap in (1e-2, 1e-4, 1e-6, 1e-8):
        m = simple.singularity_measure(0.0, lo + gap)
        assert m < previous
        previous = m
        assert m < 3.0 * np.sqrt(gap)
    # det J = l4 sin(t3 - t4) / (l2 sin(t3 - t2)) blows up
    assert abs(np.linalg.det(simple.jacobian(0.0, lo + 1e-8))) > 100.0
    assert simple.singularity_measure(0.0, hi - 1e-3) == 0.0  # beyond it: no assembly


# ---------------------------------------------------------------------------- validation
def test_unreachable_box_raises_with_valid_l3_interval(bruce: FiveBarParams) -> None:
    with pytest.raises(ValueError) as info:
        FiveBarParams(**dict(BRUCE, l3=0.12))
    msg = str(info.value)
    assert "q1_range" in msg and "q2_range" in msg
    match = re.search(r"valid l3 \(coupler\) for this box: \[([0-9.eE+-]+), ([0-9.eE+-]+)\] m", msg)
    assert match, msg
    lo, hi = float(match.group(1)), float(match.group(2))
    # independent interval: every end point of the box within l3 +- l4 of F
    _, _, dist = _box_distances(bruce, 25)
    assert lo == pytest.approx(dist.max() - BRUCE["l4"], rel=1e-4)
    assert hi == pytest.approx(dist.min() + BRUCE["l4"], rel=1e-4)
    assert lo < BRUCE["l3"] < hi
    ok = FiveBarParams(**dict(BRUCE, l3=0.5 * (lo + hi)))
    for q1, q2 in random_outputs(ok, 20, seed=28):
        assert np.all(np.isfinite(ok.inverse_all(q1, q2)))
    for bad in (lo - 1e-3, hi + 1e-3):
        with pytest.raises(ValueError, match="valid l3"):
            FiveBarParams(**dict(BRUCE, l3=bad))


def test_box_too_large_for_any_coupler() -> None:
    # |C - F| varies by up to 2 l2 over a full turn of link 2; with l2 > l4 no single coupler fits.
    with pytest.raises(ValueError, match="none for this box"):
        FiveBarParams(**dict(BRUCE, l2=0.06, q2_range=(-np.pi, np.pi)))


@pytest.mark.parametrize("name", ["l1", "l2", "l3", "l4"])
@pytest.mark.parametrize("bad", [-0.01, 0.0, float("nan")])
def test_invalid_length_raises_naming_parameter(name: str, bad: float) -> None:
    with pytest.raises(ValueError) as info:
        FiveBarParams(**dict(BRUCE, **{name: bad}))
    msg = str(info.value)
    assert f"five_bar.{name}" in msg and "(0, inf)" in msg


@pytest.mark.parametrize("name", ["q1_range", "q2_range"])
def test_inverted_range_raises(name: str) -> None:
    with pytest.raises(ValueError, match=name):
        FiveBarParams(**dict(BRUCE, **{name: (0.5, -0.5)}))
