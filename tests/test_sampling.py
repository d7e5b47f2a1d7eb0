"""The predictive-sampling oracle (control/sampling.py): its spline, its cost against hand-computed
values, and that it does what the servos holding still cannot."""

import mujoco
import numpy as np
import pytest

from bruce_rl.control.sampling import GRAVITY, PredictiveSampler, SamplingConfig, spline
from bruce_rl.files import UserError
from bruce_rl.model import build


@pytest.fixture(scope="module")
def bruce():
    return build()


def test_spline_interpolates_linearly_and_holds_the_last_knot():
    knots = np.array([[[0.0, 2.0], [1.0, 0.0], [3.0, 0.0]]])          # [P=1, K=3, nu=2], knots 0.1 s apart
    out = spline(knots, np.array([0.0, 0.05, 0.1, 0.175, 0.2, 0.5]), 0.1)
    np.testing.assert_allclose(out[0, :, 0], [0.0, 0.5, 1.0, 2.5, 3.0, 3.0])
    np.testing.assert_allclose(out[0, :, 1], [2.0, 1.0, 0.0, 0.0, 0.0, 0.0])


def _sensordata(sampler, model, h, quat, com, v, feet_l, feet_r, steps=3):
    sd = np.zeros((1, steps, model.nsensordata))
    for name, value in (("base_pos", (0.0, 0.0, h)), ("imu_quat", quat), ("com_pos", com),
                        ("com_linvel", (*v, 0.0)), ("foot_pos_l", feet_l), ("foot_pos_r", feet_r)):
        a, k = sampler._adr[name]
        sd[..., a:a + k] = value
    state = np.zeros((1, steps, 1))
    state[..., 0] = np.arange(steps) * model.opt.timestep
    return state, sd


def test_cost_matches_hand_computed_terms(bruce):
    m = bruce.model
    c = SamplingConfig(nthread=1)
    s = PredictiveSampler(m, bruce.q_nom, 0.02, c)
    s.h0 = 0.40
    u = np.tile(bruce.q_nom, (1, 3, 1))
    upright = (1.0, 0.0, 0.0, 0.0)
    # standing still on the reference height, CoM over the feet's midpoint: nothing to pay
    st, sd = _sensordata(s, m, 0.40, upright, (0.01, 0.0, 0.3), (0.0, 0.0), (0.0, 0.08, 0), (0.02, -0.08, 0))
    assert s.cost(st, sd, u)[0] == pytest.approx(0.0, abs=1e-12)
    # moving at 0.1 m/s forward 1 cm low: the capture point 0.1 sqrt(0.3 / g) ahead of the feet
    st, sd = _sensordata(s, m, 0.39, upright, (0.01, 0.0, 0.3), (0.1, 0.0), (0.0, 0.08, 0), (0.02, -0.08, 0))
    cp = 0.1 * np.sqrt(0.3 / GRAVITY)
    want = c.w_height * 0.01 ** 2 + c.w_capture_point * cp ** 2 + c.w_velocity * 0.1 ** 2
    assert s.cost(st, sd, u)[0] == pytest.approx(want, rel=1e-9)
    # pitched by 0.3 rad: 1 + g_z = 1 - cos(0.3)
    pitched = (np.cos(0.15), 0.0, np.sin(0.15), 0.0)
    st, sd = _sensordata(s, m, 0.40, pitched, (0.01, 0.0, 0.3), (0.0, 0.0), (0.0, 0.08, 0), (0.02, -0.08, 0))
    assert s.cost(st, sd, u)[0] == pytest.approx(c.w_tilt * (1 - np.cos(0.3)), rel=1e-9)
    # fallen (tilted past fall_tilt_rad) or diverged (MuJoCo reset the time): the fall's cost
    fallen = (np.cos(0.35), np.sin(0.35), 0.0, 0.0)
    st, sd = _sensordata(s, m, 0.40, fallen, (0.01, 0.0, 0.3), (0.0, 0.0), (0.0, 0.08, 0), (0.02, -0.08, 0))
    assert s.cost(st, sd, u)[0] == pytest.approx(c.w_fall)
    st, sd = _sensordata(s, m, 0.40, upright, (0.01, 0.0, 0.3), (0.0, 0.0), (0.0, 0.08, 0), (0.02, -0.08, 0))
    st[0, 2, 0] = 0.0
    assert s.cost(st, sd, u)[0] == pytest.approx(c.w_fall / 3)
    s.close()


def test_bad_config_is_refused():
    with pytest.raises(UserError, match="population"):
        SamplingConfig(population=1)
    with pytest.raises(UserError, match="knot_s"):
        SamplingConfig(knot_s=1.0, horizon_s=0.5)


def _push_run(model, q_nom, dv, sampler=None, seconds=2.0):
    """Stand 0.3 s, push the base by ``dv`` m/s, run to ``seconds``; True if it stays up."""
    d = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, d, model.key("home").id)
    if sampler is not None:
        sampler.reset(d)
    root = model.joint("floating_base").dofadr[0]
    per = int(round(0.02 / model.opt.timestep))
    for k in range(int(round(seconds / 0.02))):
        d.ctrl[:] = q_nom if sampler is None else sampler.act(d)
        for _ in range(per):
            mujoco.mj_step(model, d)
        if k == 15:
            d.qvel[root:root + 2] += dv
        if d.sensor("base_pos").data[2] < 0.2 or d.time < (k + 1) * 0.02 - 1e-6:
            return False
    return True


def test_oracle_recovers_a_sideways_push_the_servos_alone_do_not(bruce):
    m = bruce.model
    dv = np.array([0.0, 0.6])
    assert not _push_run(m, bruce.q_nom, dv)          # holding the pose: down within 1.7 s
    s = PredictiveSampler(m, bruce.q_nom, 0.02, SamplingConfig(population=24, horizon_s=0.6))
    try:
        assert _push_run(m, bruce.q_nom, dv, s)
    finally:
        s.close()
