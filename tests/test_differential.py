"""Cable/bevel differential (paper §III-A, eq. 1): kinematics, torque map, determinant, validation.

Every expectation is computed independently of the module: by hand, from eq. (1) written out in
scalar form, from finite differences, or from the principle of virtual work.
"""

from __future__ import annotations

import numpy as np
import pytest

from bruce_rl.mechanisms import differential as diff
from bruce_rl.mechanisms.differential import DifferentialParams

RATIOS = [(1.0, 1.0), (1.3, 0.7), (0.45, 2.2), (3.0, 1.0)]


def eq1_scalar(rho_l: float, rho_r: float, q_l: float, q_r: float) -> tuple[float, float]:
    """Eq. (1) written out by hand, one output at a time."""
    s = rho_l + rho_r
    return (rho_l * q_l + rho_r * q_r) / s, (rho_l * q_l - rho_r * q_r) / s


@pytest.mark.parametrize("rho_l, rho_r", RATIOS)
def test_forward_matches_eq1_scalar_form(rho_l: float, rho_r: float) -> None:
    rng = np.random.default_rng(1)
    params = DifferentialParams(rho_l, rho_r)
    q_m = rng.uniform(-2.0, 2.0, size=(50, 2))
    out = diff.forward(params, q_m)
    assert out.shape == (50, 2)
    for (q_l, q_r), (roll, pitch) in zip(q_m, out):
        exp_roll, exp_pitch = eq1_scalar(rho_l, rho_r, q_l, q_r)
        assert roll == pytest.approx(exp_roll, abs=1e-13)
        assert pitch == pytest.approx(exp_pitch, abs=1e-13)


@pytest.mark.parametrize("rho_l, rho_r", RATIOS)
def test_forward_inverse_round_trip(rho_l: float, rho_r: float) -> None:
    rng = np.random.default_rng(2)
    params = DifferentialParams(rho_l, rho_r)
    q_m = rng.uniform(-3.0, 3.0, size=(100, 2))
    np.testing.assert_allclose(diff.inverse(params, diff.forward(params, q_m)), q_m, atol=1e-12)
    q_out = rng.uniform(-1.5, 1.5, size=(100, 2))
    np.testing.assert_allclose(diff.forward(params, diff.inverse(params, q_out)), q_out, atol=1e-12)


@pytest.mark.parametrize("rho_l, rho_r", RATIOS)
def test_inverse_closed_form(rho_l: float, rho_r: float) -> None:
    """Solving eq. (1) by hand: q_L = s (roll + pitch) / (2 rho_L), q_R = s (roll - pitch) / (2 rho_R)."""
    rng = np.random.default_rng(3)
    params = DifferentialParams(rho_l, rho_r)
    s = rho_l + rho_r
    for roll, pitch in rng.uniform(-1.0, 1.0, size=(20, 2)):
        q_l, q_r = diff.inverse(params, np.array([roll, pitch]))
        assert q_l == pytest.approx(s * (roll + pitch) / (2 * rho_l), abs=1e-12)
        assert q_r == pytest.approx(s * (roll - pitch) / (2 * rho_r), abs=1e-12)


def test_equal_ratio_hand_computed() -> None:
    params = DifferentialParams(1.0, 1.0)
    # rho = 1: roll = (qL + qR) / 2, pitch = (qL - qR) / 2.
    cases = {(0.0, 0.0): (0.0, 0.0), (1.0, 1.0): (1.0, 0.0), (1.0, -1.0): (0.0, 1.0),
             (0.4, 0.2): (0.3, 0.1), (-0.6, 0.2): (-0.2, -0.4)}
    for q_m, expected in cases.items():
        np.testing.assert_allclose(diff.forward(params, np.array(q_m)), expected, atol=1e-15)
        np.testing.assert_allclose(diff.inverse(params, np.array(expected)), q_m, atol=1e-15)
    np.testing.assert_allclose(diff.jacobian(params), [[0.5, 0.5], [0.5, -0.5]], atol=0.0)


def test_unequal_ratio_hand_computed() -> None:
    # rho_L = 3, rho_R = 1: roll = (3 qL + qR) / 4, pitch = (3 qL - qR) / 4.
    params = DifferentialParams(3.0, 1.0)
    np.testing.assert_allclose(diff.forward(params, np.array([1.0, 0.0])), [0.75, 0.75], atol=1e-15)
    np.testing.assert_allclose(diff.forward(params, np.array([0.0, 1.0])), [0.25, -0.25], atol=1e-15)
    np.testing.assert_allclose(diff.forward(params, np.array([0.4, 0.8])), [0.5, 0.1], atol=1e-15)


@pytest.mark.parametrize("rho_l, rho_r", RATIOS)
def test_jacobian_is_finite_difference_of_forward(rho_l: float, rho_r: float) -> None:
    rng = np.random.default_rng(4)
    params = DifferentialParams(rho_l, rho_r)
    q0 = rng.uniform(-1.0, 1.0, size=2)
    h = 1e-6
    fd = np.column_stack([(diff.forward(params, q0 + h * e) - diff.forward(params, q0 - h * e)) / (2 * h)
                          for e in np.eye(2)])
    np.testing.assert_allclose(diff.jacobian(params), fd, atol=1e-9)


@pytest.mark.parametrize("rho_l, rho_r", RATIOS)
def test_torque_maps_satisfy_virtual_work(rho_l: float, rho_r: float) -> None:
    """tau_m . dq_m == tau_out . dq_out for every motor displacement dq_m (dq_out from forward())."""
    rng = np.random.default_rng(5)
    params = DifferentialParams(rho_l, rho_r)
    for _ in range(30):
        tau_out = rng.normal(size=2)
        dq_m = rng.normal(size=2)
        dq_out = diff.forward(params, dq_m)  # linear map: displacement in -> displacement out
        tau_m = diff.motor_torques(params, tau_out)
        assert tau_m @ dq_m == pytest.approx(tau_out @ dq_out, rel=1e-12, abs=1e-12)
        # and the reverse map: motor torques -> output torques does the same work
        tau_m2 = rng.normal(size=2)
        tau_out2 = diff.output_torques(params, tau_m2)
        assert tau_m2 @ dq_m == pytest.approx(tau_out2 @ dq_out, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(diff.output_torques(params, tau_m), tau_out, atol=1e-12)


def test_torque_map_hand_computed() -> None:
    # rho = 1: tau_L = (tau_roll + tau_pitch) / 2, tau_R = (tau_roll - tau_pitch) / 2.
    params = DifferentialParams(1.0, 1.0)
    np.testing.assert_allclose(diff.motor_torques(params, np.array([2.0, 0.0])), [1.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(diff.motor_torques(params, np.array([0.0, 2.0])), [1.0, -1.0], atol=1e-15)
    np.testing.assert_allclose(diff.output_torques(params, np.array([1.0, 1.0])), [2.0, 0.0], atol=1e-14)
    # batched inputs keep their shape
    assert diff.motor_torques(params, np.zeros((7, 2))).shape == (7, 2)


@pytest.mark.parametrize("rho_l, rho_r", RATIOS + [(1e-3, 1e3)])
def test_determinant_formula(rho_l: float, rho_r: float) -> None:
    params = DifferentialParams(rho_l, rho_r)
    j = diff.jacobian(params)
    det = j[0, 0] * j[1, 1] - j[0, 1] * j[1, 0]
    expected = -2.0 * rho_l * rho_r / (rho_l + rho_r) ** 2
    assert det == pytest.approx(expected, rel=1e-12)
    # normalised |det J| (1 for equal ratios) never vanishes for positive ratios
    measure = diff.singularity_measure(params)
    assert measure == pytest.approx(abs(expected) / 0.5, rel=1e-12)
    assert 0.0 < measure <= 1.0 + 1e-12


def test_singularity_measure_is_one_for_equal_ratios() -> None:
    assert diff.singularity_measure(DifferentialParams(2.5, 2.5)) == pytest.approx(1.0, rel=1e-14)


@pytest.mark.parametrize("name", ["rho_l", "rho_r"])
@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf"), -float("inf")])
def test_invalid_ratio_raises_naming_parameter_and_range(name: str, bad: float) -> None:
    with pytest.raises(ValueError) as info:
        DifferentialParams(**{name: bad})
    msg = str(info.value)
    assert name in msg
    assert "(0, inf)" in msg
    other = "rho_r" if name == "rho_l" else "rho_l"
    assert other not in msg


def test_valid_ratios_accepted() -> None:
    params = DifferentialParams(1e-6, 1e6)
    assert params.rho_l == 1e-6 and params.rho_r == 1e6
