"""Backlash as a deadband of MuJoCo's constraint impedance (paper eq. 9).

The impedance is checked against values of MuJoCo's documented polynomial sigmoid worked out by
hand, and against MuJoCo itself: the impedance it reports for a violated equality constraint, and
the static play it settles at when the constraint carries the reference load.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from bruce_rl.mechanisms.backlash import ConstraintSoftness, rigid_softness, softness_for_deadband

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

# ---------------------------------------------------------------------------- against MuJoCo itself
DT = 0.002


def _hinge_xml(softness: ConstraintSoftness, mass: float = 1.0) -> str:
    """A lever (point mass ``mass`` at 0.2 m) on a hinge held at q = 0 by a joint equality."""
    solimp = " ".join(repr(float(v)) for v in softness.solimp)
    solref = " ".join(repr(float(v)) for v in softness.solref)
    return f"""<mujoco><option timestep="{DT}" gravity="0 0 0"/><worldbody><body>
      <joint name="j" type="hinge" damping="0.5"/><geom type="sphere" size="0.01" mass="{mass}" pos="0.2 0 0"/>
      </body></worldbody><equality><joint joint1="j" polycoef="0 0 0 0 0" solimp="{solimp}" solref="{solref}"/>
      </equality></mujoco>"""


def _mujoco_impedance(softness: ConstraintSoftness, violations) -> np.ndarray:
    """Impedance MuJoCo reports (efc_KBIP[:, 2]) for the equality ``q = 0`` violated by r."""
    model = mujoco.MjModel.from_xml_string(_hinge_xml(softness))
    data = mujoco.MjData(model)
    out = []
    for r in violations:
        data.qpos[0] = r
        mujoco.mj_forward(model, data)
        assert data.nefc == 1 and data.efc_pos[0] == pytest.approx(r)
        out.append(data.efc_KBIP[0, 2])
    return np.array(out)


def _inverse_weight(mass: float) -> float:
    """MuJoCo's diagonal approximation of the constraint's inverse inertia (R = (1 - d) / d * A)."""
    model = mujoco.MjModel.from_xml_string(_hinge_xml(rigid_softness(DT), mass))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    imp = data.efc_KBIP[0, 2]
    return float(data.efc_R[0] * imp / (1.0 - imp))


# MuJoCo clamps d0/d_width to [1e-4, 0.9999] before evaluating, so compare within that range.
SKEWED_LEGAL = ConstraintSoftness(0.02, 1.0, d0=0.05, d_width=0.95, width=0.3, midpoint=0.8, power=3.0)


@pytest.mark.parametrize("softness", [SIMPLE, SKEWED_LEGAL, "deadband", "rigid"])
def test_impedance_matches_mujoco(softness) -> None:
    if softness == "deadband":
        softness = softness_for_deadband(0.01, DT, inv_weight=_inverse_weight(1.0), load=1.0)
    elif softness == "rigid":
        softness = rigid_softness(DT)
    r = np.array([0.05, 0.3, 0.6, 0.85, 0.9, 0.95, 1.2]) * softness.width
    np.testing.assert_allclose(softness.impedance(r), _mujoco_impedance(softness, r), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("mass, eps, load", [(1.0, 0.01, 1.0), (1.0, 0.004, 3.0), (0.01, 0.01, 2.0)])
def test_deadband_is_the_static_play_under_the_reference_load(mass: float, eps: float, load: float) -> None:
    """Hold the reference load on the constraint in MuJoCo: the lever settles at |r| = eps."""
    softness = softness_for_deadband(eps, DT, inv_weight=_inverse_weight(mass), load=load)
    model = mujoco.MjModel.from_xml_string(_hinge_xml(softness, mass))
    data = mujoco.MjData(model)
    for sign in (1.0, -1.0):
        mujoco.mj_resetData(model, data)
        data.qfrc_applied[0] = sign * load
        for _ in range(3000):
            mujoco.mj_step(model, data)
        assert abs(data.qvel[0]) < 1e-6  # settled
        assert data.qpos[0] == pytest.approx(sign * eps, rel=0.01)
        # MuJoCo's documented static equilibrium (module docstring): r = (1 - D) A f / (K D^2)
        imp = softness.impedance(data.qpos[0])
        k = 1.0 / (softness.d_width**2 * softness.timeconst_s**2 * softness.dampratio**2)
        assert abs(data.qpos[0]) == pytest.approx((1 - imp) * _inverse_weight(mass) * load / (k * imp**2), rel=0.01)
    # a smaller load leaves less play, a larger one more: the band is where the stiffness rises
    for frac, cmp in ((0.25, np.less), (4.0, np.greater)):
        mujoco.mj_resetData(model, data)
        data.qfrc_applied[0] = frac * load
        for _ in range(3000):
            mujoco.mj_step(model, data)
        assert cmp(abs(data.qpos[0]), eps)


# ---------------------------------------------------------------------------- deadband -> solimp
@pytest.mark.parametrize("eps", [1e-3, np.deg2rad(0.5), 0.02])
def test_softness_for_deadband_shape(eps: float) -> None:
    s = softness_for_deadband(eps, timestep_s=DT, inv_weight=_inverse_weight(1.0), load=1.0)
    assert s.solref == [2 * DT, 1.0]  # timeconst = 2 timestep
    assert s.solimp == [s.d0, s.d_width, s.width, s.midpoint, s.power]
    assert 1e-4 <= s.d0 < s.d_width <= 0.9999  # within MuJoCo's clamps, a real deadband
    assert s.width > eps  # the band ends inside the sigmoid: D(eps) < d_width
    assert float(s.impedance(0.0)) == pytest.approx(s.d0, abs=1e-15)
    assert s.d0 < float(s.impedance(eps)) < s.d_width
    assert float(s.impedance(s.width)) == pytest.approx(s.d_width, abs=1e-15)
    # the constraint is much softer inside the band than at its edge
    assert float(s.impedance(0.25 * eps)) < 0.2 * float(s.impedance(eps))


def test_deadband_scales_with_play_and_load() -> None:
    a = softness_for_deadband(0.003, DT, inv_weight=10.0, load=1.0)
    b = softness_for_deadband(0.006, DT, inv_weight=10.0, load=2.0)  # same D*, twice the band
    assert b.width == pytest.approx(2 * a.width, rel=1e-12)
    for frac in (0.3, 0.7, 1.0, 1.5):
        assert float(a.impedance(frac * 0.003)) == pytest.approx(float(b.impedance(frac * 0.006)), rel=1e-12)


def test_rigid_constraint() -> None:
    for s in (softness_for_deadband(0.0, timestep_s=0.001, dampratio=0.8), rigid_softness(0.001, 0.8)):
        assert s.d0 == s.d_width == 0.9999
        assert s.solref == [0.002, 0.8]  # timeconst = 2 timestep: the smallest MuJoCo's refsafe accepts
        np.testing.assert_allclose(s.impedance(np.array([0.0, 1e-4, 1e-2, 1.0])), 0.9999, atol=1e-15)


@pytest.mark.parametrize("bad", [-1e-6, -1.0, float("nan"), float("inf")])
def test_invalid_deadband_raises(bad: float) -> None:
    with pytest.raises(ValueError, match="deadband"):
        softness_for_deadband(bad, timestep_s=DT, inv_weight=10.0, load=1.0)


@pytest.mark.parametrize("bad", [0.0, -0.001])
def test_invalid_timestep_raises(bad: float) -> None:
    with pytest.raises(ValueError, match="timestep"):
        softness_for_deadband(0.01, timestep_s=bad, inv_weight=10.0, load=1.0)


@pytest.mark.parametrize("kw", [{}, {"inv_weight": 10.0}, {"load": 1.0}, {"inv_weight": 0.0, "load": 1.0},
                                {"inv_weight": 10.0, "load": -1.0}])
def test_deadband_needs_inverse_weight_and_load(kw) -> None:
    with pytest.raises(ValueError):
        softness_for_deadband(0.01, DT, **kw)


def test_load_too_large_for_the_band_raises() -> None:
    # A featherweight link under a huge load would need an impedance above MuJoCo's clamp.
    with pytest.raises(ValueError, match="deadband"):
        softness_for_deadband(1e-6, DT, inv_weight=1e6, load=1e6)
