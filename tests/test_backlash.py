"""Backlash as a deadband of MuJoCo's constraint impedance (paper eq. 9).

The impedance is checked against values of MuJoCo's documented polynomial sigmoid worked out by
hand, and against MuJoCo itself (the impedance it reports for a violated equality constraint).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from bruce_rl.mechanisms.backlash import (ENGAGED_IMPEDANCE, MIN_IMPEDANCE, ConstraintSoftness,
                                          softness_for_deadband)

# d0 = 0.1, d_width = 0.9, width = 2, midpoint = 0.5, power = 2: with x = |r| / 2,
#   y = x^2 / 0.5 for x <= 0.5,  y = 1 - (1 - x)^2 / 0.5 above,  D = 0.1 + 0.8 y.
SIMPLE = ConstraintSoftness(timeconst_s=0.02, dampratio=1.0, d0=0.1, d_width=0.9, width=2.0, midpoint=0.5, power=2.0)
SIMPLE_CASES = [
    (0.0, 0.1),    # x = 0: d0
    (0.5, 0.2),    # x = 0.25: y = 0.0625 / 0.5 = 0.125 -> 0.1 + 0.1
    (1.0, 0.5),    # x = 0.5 = midpoint: y = 0.5, half-way between d0 and d_width
    (1.5, 0.8),    # x = 0.75: y = 1 - 0.0625 / 0.5 = 0.875 -> 0.1 + 0.7
    (2.0, 0.9),    # x = 1: d_width
    (7.0, 0.9),    # x > 1 is clipped: d_width
]
# Off-centre midpoint: d0 = 0, d_width = 1, width = 1, midpoint = 0.8, power = 3.
SKEWED = ConstraintSoftness(timeconst_s=0.02, dampratio=1.0, d0=0.0, d_width=1.0, width=1.0, midpoint=0.8, power=3.0)
SKEWED_CASES = [
    (0.4, 0.1),    # 0.4^3 / 0.8^2 = 0.064 / 0.64
    (0.8, 0.8),    # at the midpoint y = m^p / m^(p-1) = m (not 0.5 unless m = 0.5)
    (0.9, 0.975),  # 1 - 0.1^3 / 0.2^2 = 1 - 0.001 / 0.04
    (1.0, 1.0),
]


@pytest.mark.parametrize("softness, cases", [(SIMPLE, SIMPLE_CASES), (SKEWED, SKEWED_CASES)])
def test_impedance_hand_computed(softness: ConstraintSoftness, cases) -> None:
    for r, expected in cases:
        assert float(softness.impedance(r)) == pytest.approx(expected, abs=1e-12)
        assert float(softness.impedance(-r)) == pytest.approx(expected, abs=1e-12)  # symmetric in r


def test_impedance_vectorised_and_monotonic() -> None:
    r = np.linspace(-3.0, 3.0, 601)
    d = SIMPLE.impedance(r)
    assert d.shape == r.shape
    np.testing.assert_allclose(d, d[::-1], atol=1e-15)
    assert np.all(np.diff(d[300:]) >= -1e-15)
    assert d.min() == pytest.approx(0.1) and d.max() == pytest.approx(0.9)
    # continuous at the midpoint where the two pieces meet
    assert float(SKEWED.impedance(0.8 - 1e-9)) == pytest.approx(float(SKEWED.impedance(0.8 + 1e-9)), abs=1e-7)


def test_linear_power() -> None:
    lin = ConstraintSoftness(0.02, 1.0, d0=0.2, d_width=0.6, width=4.0, midpoint=0.3, power=1.0)
    assert float(lin.impedance(1.0)) == pytest.approx(0.2 + 0.25 * 0.4, abs=1e-12)
    assert float(lin.impedance(3.0)) == pytest.approx(0.2 + 0.75 * 0.4, abs=1e-12)


def _mujoco_impedance(softness: ConstraintSoftness, violations) -> np.ndarray:
    """Impedance MuJoCo reports (efc_KBIP[:, 2]) for a 1-joint equality ``q = 0`` violated by r."""
    solimp = " ".join(repr(float(v)) for v in softness.solimp)
    solref = " ".join(repr(float(v)) for v in softness.solref)
    xml = f"""<mujoco><worldbody><body><joint name="j" type="hinge"/><geom size="0.1" mass="1"/></body>
      </worldbody><equality><joint joint1="j" polycoef="0 0 0 0 0" solimp="{solimp}" solref="{solref}"/>
      </equality></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    out = []
    for r in violations:
        data.qpos[0] = r
        mujoco.mj_forward(model, data)
        assert data.nefc == 1 and data.efc_pos[0] == pytest.approx(r)
        out.append(data.efc_KBIP[0, 2])
    return np.array(out)


# MuJoCo clamps d0/d_width to [1e-4, 0.9999] before evaluating, so compare within that range.
SKEWED_LEGAL = ConstraintSoftness(0.02, 1.0, d0=0.05, d_width=0.95, width=0.3, midpoint=0.8, power=3.0)


@pytest.mark.parametrize("softness", [SIMPLE, SKEWED_LEGAL, softness_for_deadband(0.01, 0.002),
                                      softness_for_deadband(0.0, 0.002)], ids=["simple", "skewed", "deadband", "rigid"])
def test_impedance_matches_mujoco(softness: ConstraintSoftness) -> None:
    width = softness.width
    r = np.array([0.05, 0.3, 0.6, 0.85, 0.9, 0.95, 1.2]) * width
    np.testing.assert_allclose(softness.impedance(r), _mujoco_impedance(softness, r), rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------------------- deadband -> solimp
@pytest.mark.parametrize("eps", [1e-3, np.deg2rad(0.5), 0.02])
def test_softness_for_deadband(eps: float) -> None:
    s = softness_for_deadband(eps, timestep_s=0.002)
    assert s.deadband == pytest.approx(eps, rel=1e-12)
    assert s.d0 == MIN_IMPEDANCE == 1e-4 and s.d_width == ENGAGED_IMPEDANCE == 0.9999
    assert s.solref == [0.004, 1.0]
    assert s.solimp == [s.d0, s.d_width, s.width, s.midpoint, s.power]
    m, p = s.midpoint, s.power
    assert (m, p) == (0.9, 6.0)
    span = 0.9999 - 1e-4
    # inside the band D stays at its floor: at 0.6 eps, x = 0.54, y = 0.54^6 / 0.9^5 = 0.0420
    assert float(s.impedance(0.0)) == pytest.approx(1e-4, abs=1e-15)
    assert float(s.impedance(0.6 * eps)) == pytest.approx(1e-4 + 0.54**6 / 0.9**5 * span, rel=1e-9)
    assert float(s.impedance(0.6 * eps)) < 0.05 * s.d_width
    # at the deadband (the sigmoid midpoint, x = 0.9) y = 0.9: D = 1e-4 + 0.9 * 0.9998 = 0.89992
    assert float(s.impedance(eps)) == pytest.approx(0.89992, rel=1e-12)
    # half-way between d0 and d_width: x^6 / 0.9^5 = 0.5 -> x = 0.81602, |r| = x width = 0.90669 eps
    x_half = (0.5 * 0.9**5) ** (1.0 / 6.0)
    assert x_half == pytest.approx(0.81602, abs=1e-5)
    r_half = x_half * eps / 0.9
    assert float(s.impedance(r_half)) == pytest.approx(0.5 * (1e-4 + 0.9999), rel=1e-9)
    assert 0.6 * eps < r_half < eps
    # fully engaged from |r| = width = eps / 0.9 = 1.11 eps on
    assert float(s.impedance(eps / 0.9)) == pytest.approx(0.9999, abs=1e-15)
    assert float(s.impedance(3.0 * eps)) == pytest.approx(0.9999, abs=1e-15)
    # static stiffness ~ D^2 / (1 - D) rises by about four orders of magnitude from 0.6 eps to 1.1 eps
    k = lambda r: float(s.impedance(r)) ** 2 / (1.0 - float(s.impedance(r)))  # noqa: E731
    assert k(1.1 * eps) / k(0.6 * eps) > 1e4


def test_deadband_scales_linearly() -> None:
    a, b = softness_for_deadband(0.003, 0.001), softness_for_deadband(0.006, 0.001)
    assert b.width == pytest.approx(2 * a.width)
    for frac in (0.3, 0.7, 0.9, 1.05):
        assert float(a.impedance(frac * 0.003)) == pytest.approx(float(b.impedance(frac * 0.006)), rel=1e-12)


def test_rigid_constraint() -> None:
    s = softness_for_deadband(0.0, timestep_s=0.001, dampratio=0.8)
    assert s.d0 == s.d_width == 0.9999
    assert s.deadband == 0.0
    assert s.solref == [0.002, 0.8]  # timeconst = 2 timestep: the smallest MuJoCo's refsafe accepts
    r = np.array([0.0, 1e-4, 1e-2, 1.0])
    np.testing.assert_allclose(s.impedance(r), 0.9999, atol=1e-15)


@pytest.mark.parametrize("bad", [-1e-6, -1.0, float("nan"), float("inf")])
def test_invalid_deadband_raises(bad: float) -> None:
    with pytest.raises(ValueError, match="deadband"):
        softness_for_deadband(bad, timestep_s=0.002)


@pytest.mark.parametrize("bad", [0.0, -0.001])
def test_invalid_timestep_raises(bad: float) -> None:
    with pytest.raises(ValueError, match="timestep"):
        softness_for_deadband(0.01, timestep_s=bad)
