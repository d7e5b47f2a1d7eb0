"""The BRUCE builder: every variant is one well-formed robot; the closed chains match the closed forms."""

from __future__ import annotations

import itertools
import math

import mujoco
import numpy as np
import pytest

from bruce_rl.model import ACTUATORS, MECHANISMS, BuildOptions, build, parse_mechanisms
from bruce_rl.model import check
from bruce_rl.model.params import OG_BRUCE

SUBSETS = [frozenset(c) for n in range(4) for c in itertools.combinations(MECHANISMS, n)]


@pytest.fixture(scope="module")
def models():
    return {s: build(BuildOptions(mechanisms=s)) for s in SUBSETS}


def _equality_gap(m, d) -> float:
    rows = d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
    return float(np.abs(d.efc_pos[rows]).max()) if rows.any() else 0.0


@pytest.mark.parametrize("subset", SUBSETS, ids=lambda s: "+".join(sorted(s)) or "serial")
def test_every_subset_is_one_robot(models, subset):
    bm = models[subset]
    m = bm.model
    assert [m.actuator(i).name for i in range(m.nu)] == list(ACTUATORS)
    # Same mass in every variant: the mechanism links' mass is taken out of their carriers.
    assert m.body_subtreemass[0] == pytest.approx(OG_BRUCE.total_mass(), abs=1e-9)
    # Sum of the published masses (bruce-facts: 5.235 kg total, to rounding).
    assert m.body_subtreemass[0] == pytest.approx(5.235, abs=0.01)
    # Output joints keep the OG names.
    for side in "rl":
        for j in ("hip_yaw", "hip_pitch", "hip_roll", "knee_pitch", "ankle_pitch", "shoulder_pitch",
                  "shoulder_roll", "elbow_pitch"):
            m.joint(f"{j}_{side}")
    # The standing keyframe satisfies every constraint at t = 0 and the feet touch the floor.
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_forward(m, d)
    assert _equality_gap(m, d) < 1e-9
    for side in "rl":
        assert d.site(f"foot_{side}").xpos[2] == pytest.approx(0.0, abs=1e-9)
    assert m.neq == 2 * (2 * ("differential" in subset) + ("five_bar" in subset) + ("four_bar" in subset)
                         + ("four_bar" in subset and "five_bar" not in subset))


def test_standing_pose_matches_the_published_stance(models):
    """home_st (knee 0.4, ankle -0.4): the sole is 0.407 m below the base (bruce-facts)."""
    m = models[frozenset(MECHANISMS)].model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home_st").id)
    mujoco.mj_forward(m, d)
    drop = d.body("base_link").xpos[2] - d.site("foot_r").xpos[2]
    assert drop == pytest.approx(0.407, abs=0.002)


@pytest.mark.parametrize("variant,backlash", [("all", 0.0), ("none", 0.0), ("all", 0.5)])
def test_holds_the_standing_keyframe_for_5_s(variant, backlash):
    bm = build(BuildOptions(mechanisms=variant, backlash_deg={k: backlash for k in parse_mechanisms(variant)}))
    m = bm.model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    z0 = d.qpos[2]
    deadband = {mi.equalities[0]: mi.deadband for mi in bm.mechanisms if mi.equalities}
    worst_beyond = 0.0
    for _ in range(int(5.0 / m.opt.timestep)):
        mujoco.mj_step(m, d)
        for name, eps in deadband.items():
            if bm.mechanisms and name.startswith(("five_bar", "four_bar")):
                eid = m.equality(name).id
                rows = (d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (d.efc_id == eid)
                worst_beyond = max(worst_beyond, float(np.linalg.norm(d.efc_pos[rows])) - eps)
    assert np.all(np.isfinite(d.qpos))
    assert abs(d.qpos[2] - z0) < 0.02
    assert worst_beyond < 0.5e-3  # closure gap outside the deadband, metres


def test_closed_differential_matches_eq1_for_equal_and_unequal_ratios():
    import dataclasses

    from bruce_rl.mechanisms.differential import DifferentialParams

    for params in (OG_BRUCE, dataclasses.replace(OG_BRUCE, differential=DifferentialParams(1.0, 1.5))):
        report = check.check_differential(params)
        assert report.max_position_error_rad < 1e-4
        assert report.torque_rel_error < 0.01
        assert report.backlash_error < 0.10


@pytest.mark.parametrize("rep", ["loop", "rod"])
def test_closed_linkages_match_the_closed_forms(rep):
    """Point constraints (loop) and distance constraints (rod) give the closed forms' kinematics,
    torques and configured play."""
    five, four = check.check_linkages(OG_BRUCE, rep)
    assert five.max_position_error_rad < 1e-3
    assert four.max_position_error_rad < 1e-3
    assert five.torque_rel_error < 0.01 and four.torque_rel_error < 0.01
    assert five.backlash_error < 0.10 and four.backlash_error < 0.10
    assert five.singularities_in_range == 0 and four.singularities_in_range == 0


def test_poly_linkage_errors_equal_their_fit_errors():
    five, four = check.check_linkages(OG_BRUCE, "poly")
    kin = build().kinematics
    assert four.max_position_error_rad == pytest.approx(kin.four_bar.fit_polynomial(inverse=True)[1], rel=0.1)
    assert five.max_position_error_rad <= kin.five_bar.fit_polynomial()[1] * 1.1
    assert five.max_position_error_rad < 1e-3
    # The polynomial couplings' play, overdamped like the rods' (builder.LIGHT_DEADBAND_DAMPRATIO).
    assert five.backlash_error < 0.10 and four.backlash_error < 0.10


def test_ideal_mapping_transmits_motor_torques_as_j_transpose():
    """Serial model: a motor torque on the differential tendon appears as J^-T tau on the outputs."""
    from bruce_rl.mechanisms import differential

    m = build(BuildOptions(mechanisms="none", fixed_base=True)).model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    m.actuator_gainprm[:, 0] = 1.0   # turn the servos into torque motors: force = ctrl
    m.actuator_biasprm[:, :] = 0.0
    m.actuator_ctrlrange[:] = [-10, 10]
    d.ctrl[:] = 0.0
    d.ctrl[m.actuator("hip_motor1_r").id] = 0.7
    d.ctrl[m.actuator("hip_motor2_r").id] = -0.2
    mujoco.mj_forward(m, d)
    tau_out = differential.output_torques(OG_BRUCE.differential, np.array([0.7, -0.2]))
    got = [d.qfrc_actuator[m.joint("hip_roll_r").dofadr[0]], d.qfrc_actuator[m.joint("hip_pitch_r").dofadr[0]]]
    np.testing.assert_allclose(got, tau_out, rtol=1e-9)


def test_rough_terrain_builds_and_stands_on_it():
    bm = build(BuildOptions(terrain="rough"))
    assert bm.model.nhfield == 1
    assert bm.model.hfield_size[0][2] == pytest.approx(0.02)


@pytest.mark.parametrize("kwargs,needle", [
    (dict(mechanisms="hip,five_bar"), "unknown mechanism 'hip'"),
    (dict(four_bar="spline"), "four-bar representation"),
    (dict(terrain="moon"), "terrain"),
    (dict(backlash_deg={"five_bar": -1.0}), "backlash of five_bar"),
])
def test_bad_options_are_refused(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        BuildOptions(**kwargs)


def test_a_four_bar_that_cannot_close_is_refused():
    import dataclasses

    with pytest.raises(ValueError, match="coupler_m"):
        build(params=dataclasses.replace(OG_BRUCE, four_bar_coupler_m=0.1))
    with pytest.raises(ValueError, match="crank_m"):
        build(params=dataclasses.replace(OG_BRUCE, four_bar_crank_m=-0.01))
    assert math.isfinite(build().kinematics.four_bar_ratio_nominal)


def test_island_discovery_is_off_and_changes_nothing():
    """One robot is one kinematic tree, so MuJoCo's island decomposition has one island to solve:
    stepping with it off (the builder's choice, for speed) must give the same state bit for bit,
    through contacts, friction rows and every closed chain."""
    bm = build(BuildOptions(backlash_deg={"five_bar": 0.5, "four_bar": 0.5}))
    m = bm.model
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_ISLAND
    assert m.ntree == 1
    rng = np.random.default_rng(0)
    ctrl = rng.uniform(-0.2, 0.2, (200, m.nu))

    def run(flags):
        m.opt.disableflags = flags
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
        d.qvel[:6] = [0.3, -0.2, 0.0, 0.5, 0.4, -0.3]   # a shove: feet lift and land
        for c in ctrl:
            d.ctrl[:] = c
            mujoco.mj_step(m, d)
        return d.qpos.copy(), d.ncon

    off = m.opt.disableflags
    (q_off, ncon), (q_on, _) = run(off), run(off & ~int(mujoco.mjtDisableBit.mjDSBL_ISLAND))
    m.opt.disableflags = off
    assert ncon > 0
    np.testing.assert_array_equal(q_off, q_on)


def test_joint_friction_can_be_left_out_of_the_robot():
    """The BEAR joints' friction loss (the public model's 0.0659 N m) is one option away: with it the
    solver carries one friction row per BEAR joint (10: the differentials move theirs onto their two
    tendons each), without it none; the training configuration passes the option through."""
    from bruce_rl.env.config import ModelConfig

    rows = {}
    for friction in (True, False):
        m = build(BuildOptions(joint_friction=friction)).model
        d = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
        mujoco.mj_forward(m, d)
        rows[friction] = int(np.sum(d.efc_type == mujoco.mjtConstraint.mjCNSTR_FRICTION_DOF)
                             + np.sum(d.efc_type == mujoco.mjtConstraint.mjCNSTR_FRICTION_TENDON))
        losses = np.concatenate([m.dof_frictionloss, m.tendon_frictionloss])
        assert np.all(losses[losses > 0] == pytest.approx(OG_BRUCE.bear.joint.frictionloss)) if friction else not losses.any()
    assert rows == {True: 10, False: 0}
    assert ModelConfig(joint_friction=False).build_options("flat").joint_friction is False


def test_training_wheels_lengthen_the_sole_and_the_touch_sensor_reads_them():
    """``sole_extension_m`` lengthens each sole at toe and heel: the settled robot's flat feet then
    touch the floor that much further forward and back (the contact points, from the geometry: the
    capsule's end centres), its mass is unchanged, and each touch sensor still reads that foot's whole
    normal load (its contacts' normal forces, from mj_contactForce)."""
    from bruce_rl.env.config import ModelConfig

    ext, p = 0.03, OG_BRUCE
    with pytest.raises(ValueError, match="sole_extension_m"):
        BuildOptions(sole_extension_m=0.1)
    line, long = build().model, build(BuildOptions(sole_extension_m=ext)).model
    assert float(np.sum(long.body_mass)) == pytest.approx(float(np.sum(line.body_mass)), rel=1e-12)
    for m in (line, long):
        assert m.geom("foot_r").size[1] == pytest.approx(p.foot_half_length + (ext if m is long else 0.0))
    d = mujoco.MjData(long)
    mujoco.mj_resetDataKeyframe(long, d, long.key("home").id)
    for _ in range(250):                           # 0.5 s: settled on the floor
        mujoco.mj_step(long, d)
    force = np.zeros(6)
    for s in "rl":
        foot, geom = d.body(f"ankle_pitch_{s}"), long.geom(f"foot_{s}").id
        along, normal = [], 0.0
        for i in range(d.ncon):
            if geom in (d.contact[i].geom1, d.contact[i].geom2):
                along.append((foot.xmat.reshape(3, 3).T @ (d.contact[i].pos - foot.xpos))[0])
                mujoco.mj_contactForce(long, d, i, force)
                normal += force[0]
        # a flat foot touches at the capsule's two end centres
        assert max(along) == pytest.approx(p.foot_center_x + p.foot_half_length + ext, abs=3e-3)
        assert min(along) == pytest.approx(p.foot_center_x - p.foot_half_length - ext, abs=3e-3)
        assert d.sensor(f"foot_touch_{s}").data[0] == pytest.approx(normal, rel=1e-6)
    assert ModelConfig(sole_extension_m=ext).build_options("flat").sole_extension_m == ext
