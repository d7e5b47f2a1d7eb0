"""Model-based baseline (src/bruce_rl/control): torque maps, footstep QP, whole-body QP, a short walk.

Every expectation is independent of the code under test: finite differences of the closed-form
position kinematics, static equilibrium in MuJoCo, hand-computed LIPM/DCM numbers, the friction
cone and the motor torque limits as stated physical bounds.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest

from bruce_rl.control.controller import Controller, ControllerConfig, torque_actuated
from bruce_rl.control.planner import FootstepPlanner, PlannerConfig
from bruce_rl.control.robot_state import SIDES, RobotIndex, Workspace, motor_jacobian_mujoco, reduced_state
from bruce_rl.control.torque_map import leg_torque_matrix, torque_matrix
from bruce_rl.control.wbc import POINTS, WbcConfig, WholeBodyQP, force_slice
from bruce_rl.model import BuildOptions, build


@pytest.fixture(scope="module")
def bruce():
    return build(BuildOptions())


# ------------------------------------------------------------------ torque maps
@pytest.mark.parametrize("pose", [(0.0, 0.5, 1.2, -0.7), (0.15, 0.2, 0.6, -0.3), (-0.1, 0.9, 1.7, -1.0)])
def test_leg_torque_map_is_virtual_work_of_closed_form_kinematics(bruce, pose):
    """u = (dq_out/dq_motor)^T tau_out, with the Jacobian from finite differences of positions."""
    kin = bruce.kinematics
    roll, pitch, knee, ankle = pose
    names = ("hip_motor1", "hip_motor2", "knee_motor", "ankle_motor")

    def motors(x):
        m = kin.motors_from_outputs(*x)
        return np.array([m[n] for n in names])

    x0 = np.array(pose)
    h = 1e-6
    D = np.column_stack([(motors(x0 + h * e) - motors(x0 - h * e)) / (2 * h) for e in np.eye(4)])
    expected = np.linalg.inv(D).T                       # u = D^{-T} tau  (virtual work)
    m0 = kin.motors_from_outputs(*pose)
    T = leg_torque_matrix(kin, knee, m0["ankle_crank"], m0["ankle_motor"])
    np.testing.assert_allclose(T[1:, 1:], expected, atol=1e-6)
    assert T[0, 0] == 1.0 and np.all(T[0, 1:] == 0) and np.all(T[1:, 0] == 0)  # yaw: direct drive


def test_motor_torques_reproduce_output_torques_in_static_simulation(bruce):
    """Apply u = J^T tau_out on the motors and -tau_out on the output joints: nothing may move.

    Fixed base, no gravity, no dry friction (it would hold an imbalance): the closed chains are the
    only path between the motors and the outputs, so equilibrium means the chains deliver tau_out.
    The serial shortcut (motor torque = output torque) must visibly fail the same check.
    """
    bm = build(BuildOptions(fixed_base=True))
    m = torque_actuated(bm.model)
    m.opt.gravity[:] = 0.0
    m.dof_frictionloss[:] = 0.0
    d = mujoco.MjData(m)
    outputs = ("hip_yaw", "hip_roll", "hip_pitch", "knee_pitch", "ankle_pitch")
    tau_leg = np.array([0.2, -0.6, 0.8, 1.5, -0.7])   # N m at the outputs (hand-picked, all joints loaded)
    out_dofs = [m.jnt_dofadr[m.joint(f"{j}_{s}").id] for s in SIDES for j in outputs]
    out_qpos = [m.jnt_qposadr[m.joint(f"{j}_{s}").id] for s in SIDES for j in outputs]
    act = [m.actuator(f"{n}_{s}").id for s in SIDES for n in ("hip_yaw", "hip_motor1", "hip_motor2",
                                                                "knee_motor", "ankle_motor")]
    qadr = {m.joint(j).name: int(m.jnt_qposadr[j]) for j in range(m.njnt)}

    def drift(serial: bool) -> float:
        mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
        q0 = d.qpos[out_qpos].copy()
        for _ in range(250):  # 0.5 s
            T = np.eye(10) if serial else torque_matrix(bm.kinematics, d.qpos, qadr)[:10, :10]
            d.ctrl[:] = 0.0
            d.ctrl[act] = T @ np.tile(tau_leg, 2)
            d.qfrc_applied[:] = 0.0
            d.qfrc_applied[out_dofs] = -np.tile(tau_leg, 2)
            mujoco.mj_step(m, d)
        return float(np.abs(d.qpos[out_qpos] - q0).max())

    assert drift(serial=False) < 2e-3          # rad after 0.5 s (constraint softness only)
    assert drift(serial=True) > 5e-2           # the shortcut is not an equilibrium


def test_library_map_matches_model_transmissions(bruce):
    """Controller.reset cross-checks the library's J^T against MuJoCo's moment arms; a wrong map must fail."""
    m = torque_actuated(bruce.model)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    Controller().reset(m, d)  # passes on the real model
    bad = torque_actuated(bruce.model)
    bad.actuator_gear[bad.actuator("knee_motor_r").id, 0] = 2.0   # a transmission the library does not know
    db = mujoco.MjData(bad)
    mujoco.mj_resetDataKeyframe(bad, db, bad.key("home").id)
    with pytest.raises(ValueError, match="torque map disagrees"):
        Controller().reset(bad, db)


# ------------------------------------------------------------------ footstep planner
# The periodic LIPM/DCM gait of the planner's inputs (com height h, step time T, width W), in closed
# form: omega = sqrt(g / h), E = exp(omega T); at vx the step is L = vx T, and the DCM offsets from
# the stance foot at touchdown are b_x = L / (E - 1), b_y = W / (E + 1). For the defaults (0.33 m,
# 0.24 s, 0.152 m): omega = 5.45227 1/s, E = 3.70079, b_x = 0.0088863 m, b_y = 0.0323350 m.
def _periodic_gait(cfg: PlannerConfig, vx: float):
    E = np.exp(np.sqrt(9.81 / cfg.com_height_m) * cfg.step_time_s)
    length = vx * cfg.step_time_s
    return length / (E - 1.0), cfg.step_width_m / (E + 1.0), length, cfg.step_width_m


_BX, _BY, _L, _W = _periodic_gait(PlannerConfig(), 0.1)
assert abs(_BX - 0.0088863) < 1e-6 and abs(_BY - 0.0323350) < 1e-6   # the hand figures above


def test_plan_for_constant_command_is_periodic_and_symmetric():
    cfg = PlannerConfig()
    planner = FootstepPlanner(cfg)
    u0 = np.array([0.3, -_W / 2])                         # right stance foot
    xi = u0 + np.array([_BX, _BY])                        # DCM at touchdown of a right step, periodic gait
    plan = planner.plan(u0, False, xi, 0.0, np.array([0.1, 0.0, 0.0]), 0.0)
    assert plan.duration == pytest.approx(0.24, abs=1e-4)
    expected_steps = np.array([[0.3 + _L, _W / 2], [0.3 + 2 * _L, -_W / 2], [0.3 + 3 * _L, _W / 2]])
    np.testing.assert_allclose(plan.steps, expected_steps, atol=1e-4)
    np.testing.assert_allclose(plan.offsets, [[_BX, -_BY], [_BX, _BY], [_BX, -_BY]], atol=1e-4)
    # mirror: left stance at +W/2 with the mirrored DCM gives the mirrored plan
    mirror = np.array([1.0, -1.0])
    plan_l = FootstepPlanner(cfg).plan(u0 * mirror, True, xi * mirror, 0.0, np.array([0.1, 0.0, 0.0]), 0.0)
    np.testing.assert_allclose(plan_l.steps, expected_steps * mirror, atol=1e-4)
    np.testing.assert_allclose(plan_l.offsets, plan.offsets * mirror, atol=1e-4)
    # mid-step, on the LIPM trajectory: the DCM has moved as e^{omega t}; the plan must not change
    t = 0.1
    xi_t = u0 + (xi - u0) * np.exp(cfg.omega * t)
    plan_t = planner.plan(u0, False, xi_t, t, np.array([0.1, 0.0, 0.0]), 0.0)
    np.testing.assert_allclose(plan_t.steps, expected_steps, atol=1e-4)
    assert plan_t.duration == pytest.approx(0.24, abs=1e-4)


def test_planner_reacts_to_a_push_with_a_longer_step():
    planner = FootstepPlanner()
    u0 = np.array([0.0, -_W / 2])
    xi = u0 + np.array([0.05, _BY])                      # pushed forward, in-place command
    plan = planner.plan(u0, False, xi, 0.0, np.zeros(3), 0.0)
    assert plan.steps[0, 0] > 0.03                       # steps forward to catch the DCM
    assert abs(plan.steps[0, 0]) <= PlannerConfig().step_length_max_m + 1e-6


def test_plan_turns_with_the_heading():
    """Turning the whole problem (stance foot, DCM, heading) by an angle turns the plan by it, with
    and without a yaw rate: the reach boxes and nominal steps live in each step's heading frame."""
    def rot(a):
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    u0 = np.array([0.3, -_W / 2])
    xi = u0 + np.array([_BX + 0.01, _BY])
    for yaw_rate in (0.0, 0.4):
        cmd = np.array([0.15, 0.05, yaw_rate])
        ref = FootstepPlanner().plan(u0, False, xi, 0.05, cmd, 0.0)
        for angle in (0.7, -2.2):
            R = rot(angle)
            turned = FootstepPlanner().plan(R @ u0, False, R @ xi, 0.05, cmd, angle)
            np.testing.assert_allclose(turned.steps, ref.steps @ R.T, atol=1e-7)
            np.testing.assert_allclose(turned.offsets, ref.offsets @ R.T, atol=1e-7)
            np.testing.assert_allclose(turned.yaws, ref.yaws + angle, atol=1e-12)
            assert turned.duration == pytest.approx(ref.duration, abs=1e-7)


# ------------------------------------------------------------------ whole-body QP
@pytest.fixture(scope="module")
def recorded(bruce):
    """States of a short run (stand, weight shift, four steps in place) and the controller's tasks."""
    m = torque_actuated(bruce.model)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    ctl = Controller(ControllerConfig()).reset(m, d)
    states = []
    for k in range(int(2.0 / m.opt.timestep)):
        d.ctrl[:] = ctl.control(m, d, (0.0, 0.0, 0.0))
        if k % 20 == 0:
            states.append((d.qpos.copy(), d.qvel.copy(), ctl.last["tasks"]))
        mujoco.mj_step(m, d)
    assert ctl.steps_taken >= 3 and d.qpos[2] > 0.3
    return m, ctl, states


@pytest.mark.parametrize("solver", ["daqp", "osqp"])
@pytest.mark.parametrize("u_scale", [1.0, 0.35])
def test_wbc_solution_satisfies_friction_cones_and_torque_limits(recorded, u_scale, solver):
    m, ctl, states = recorded
    d = mujoco.MjData(m)
    idx = RobotIndex.from_model(m)
    u_max = m.actuator_forcerange[idx.actuators, 1] * u_scale   # 0.35: the limits bind (2.8 N m BEARs)
    cfg = WbcConfig(solver=solver)
    qp = WholeBodyQP(idx.n_red, idx.act_red, u_max, cfg)
    binding = 0
    for qpos, qvel, tasks in states:
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_forward(m, d)
        rs = reduced_state(m, d, idx)
        T = torque_matrix(ctl.kin, d.qpos, idx.qposadr)
        sol = qp.solve(rs, tasks, T)
        if sol.status.startswith("fallback"):   # another state's torques (test below): nothing to check here
            continue
        tol = 1e-4
        for s in SIDES:
            for p in POINTS:
                f = sol.forces[force_slice(s, p)]
                if tasks.stance[s]:
                    assert -tol <= f[2] <= 100.0 + tol
                    assert np.hypot(f[0], f[1]) <= 0.5 * f[2] + tol      # friction 0.5 (stock)
                else:
                    assert np.all(np.abs(f) <= tol)
        u = sol.u
        assert np.all(np.abs(u) <= u_max + 1e-3)
        binding += int(np.any(np.abs(u) > u_max - 1e-2))
        # Newton-Euler of the base: the QP's accelerations and forces obey the unactuated dynamics
        Jc = np.vstack([rs.J_point[s][p] for s in SIDES for p in POINTS])
        np.testing.assert_allclose(rs.M[:6] @ sol.qdd + rs.h[:6], Jc[:, :6].T @ sol.forces, atol=1e-3)
    assert sum(qp.fallbacks.values()) <= len(states) // 10, qp.fallbacks
    if u_scale < 1.0:
        assert binding > 0   # the tightened limits were actually active somewhere


def _reference_wbc_torques(m, qpos, qvel, tasks, idx, u_max, cfg: WbcConfig) -> np.ndarray:
    """The whole-body QP's motor torques computed plainly from its definition (wbc.py's docstring):
    mj_forward; G by an SVD least squares on the equality rows; each Jacobian from its own mj_jac*
    call; the torque map ``u = D^{-T} tau_out`` from the actuators' moment arms (robot_state.py's
    docstring); the QP's matrices stacked afresh; DAQP called directly."""
    import daqp

    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = qpos, qvel
    mujoco.mj_forward(m, d)
    nv, nr, act = m.nv, idx.n_red, idx.act_red
    assert not mujoco.mj_isSparse(m)
    efc_J = d.efc_J[:d.nefc * nv].reshape(d.nefc, nv)
    J_eq = efc_J[d.efc_type[:d.nefc] == mujoco.mjtConstraint.mjCNSTR_EQUALITY]
    G = np.zeros((nv, nr))
    G[idx.red_dofs, np.arange(nr)] = 1.0
    G[idx.dep_dofs] = np.linalg.lstsq(J_eq[:, idx.dep_dofs], -J_eq[:, idx.red_dofs], rcond=None)[0]
    M_full = np.zeros((nv, nv))
    mujoco.mj_fullM(m, d, M_full)
    M, h = G.T @ M_full @ G, G.T @ (d.qfrc_bias - d.qfrc_passive)

    def site(sid):
        jp = np.zeros((3, nv))
        mujoco.mj_jacSite(m, d, jp, None, sid)
        return jp @ G

    def body_rot(bid):
        jr = np.zeros((3, nv))
        mujoco.mj_jacBody(m, d, None, jr, bid)
        return jr @ G

    jc = np.zeros((3, nv))
    mujoco.mj_jacSubtreeCom(m, d, jc, idx.base_body)
    point_site = {"toe": idx.toe_site, "heel": idx.heel_site}
    # cost rows: CoM, base rotation, stance points, swing foot (sole position; foot pitch and yaw in its frame)
    rows, targets, weights = [jc @ G, body_rot(idx.base_body)], [tasks.com_acc, tasks.base_ang_acc], \
        [np.asarray(cfg.w_com, float), np.full(3, cfg.w_base)]
    for s in SIDES:
        if tasks.stance[s]:
            for p in POINTS:
                rows.append(site(point_site[p][s]))
                targets.append(tasks.stance_acc[force_slice(s, p)])
                weights.append(np.full(3, cfg.w_stance))
        else:
            Rf = d.xmat[idx.foot_body[s]].reshape(3, 3)
            rows += [site(idx.foot_site[s]), Rf.T @ body_rot(idx.foot_body[s])]
            targets += [tasks.swing_acc[s][:3], Rf.T @ tasks.swing_acc[s][3:]]
            weights += [np.full(3, cfg.w_swing_pos), np.array([0.0, 1.0, 1.0]) * cfg.w_swing_rot]
    A, b, w = np.vstack(rows), np.concatenate(targets), np.concatenate(weights)
    n = nr + 12
    P, q = np.zeros((n, n)), np.zeros(n)
    P[:nr, :nr] = A.T @ np.diag(w) @ A
    q[:nr] = -A.T @ (w * b)
    w_post = np.array([cfg.w_posture_leg] * 10 + [cfg.w_posture_arm] * 6)
    P[act, act] += w_post
    q[act] -= w_post * tasks.posture_acc
    Jc = np.vstack([site(point_site[p][s]) for s in SIDES for p in POINTS])     # toe_r, heel_r, toe_l, heel_l
    if tasks.cop is not None:       # sum_i f_z,i (p_i - cop) = 0 over the standing points
        row = np.zeros((2, 12))
        for k, (s, p) in enumerate((s, p) for s in SIDES for p in POINTS):
            if tasks.stance[s]:
                row[:, 3 * k + 2] = d.site_xpos[point_site[p][s]][:2] - tasks.cop[:2]
        P[nr:, nr:] += cfg.w_cop * row.T @ row
    P += np.diag([cfg.w_qdd] * nr + [cfg.w_force] * 12)
    # constraints: base dynamics, friction pyramids, normal-force bounds (zero force on a swing foot),
    # motor torques through D = d q_motor / d q_out = (moment G)[:, actuated]. (Not the library's
    # closed forms: off the constraint manifold, as the soft closures of a walking state are, the two
    # maps differ by up to 2e-4, measured; at reset they agree to 1e-14.)
    moment = np.zeros((m.nu, nv))
    mujoco.mju_sparse2dense(moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
    T = np.linalg.inv((moment[idx.actuators] @ G)[:, act]).T
    mu = cfg.friction / np.sqrt(2.0)
    fric = np.zeros((16, 12))
    for k in range(4):
        for j, (axis, sign) in enumerate(((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0))):   # +-f_x, +-f_y <= mu f_z
            fric[4 * k + j, 3 * k + axis], fric[4 * k + j, 3 * k + 2] = sign, -mu
    A_c = np.vstack([np.hstack([M[:6], -Jc[:, :6].T]), np.hstack([np.zeros((16, nr)), fric]),
                     np.hstack([np.zeros((12, nr)), np.eye(12)]), np.hstack([T @ M[act], -T @ Jc[:, act].T])])
    f_lo, f_hi = np.zeros(12), np.zeros(12)
    for k, s in enumerate(s for s in SIDES for _ in POINTS):
        if tasks.stance[s]:
            f_lo[3 * k:3 * k + 3], f_hi[3 * k:3 * k + 3] = (-np.inf, -np.inf, 0.0), (np.inf, np.inf, cfg.normal_force_max_n)
    Th = T @ h[act]
    lo = np.concatenate([-h[:6], np.full(16, -np.inf), f_lo, -u_max - Th])
    hi = np.concatenate([-h[:6], np.zeros(16), f_hi, u_max - Th])
    sense = np.where(lo == hi, 5, 0).astype(np.intc)
    x, _, flag, _ = daqp.solve(P, q, A_c, hi, lo, sense, primal_tol=cfg.eps, iter_limit=cfg.max_iter)
    assert flag > 0
    x = np.asarray(x)
    qdd, f = x[:nr], x[nr:]
    return T @ (M[act] @ qdd + h[act] - Jc[:, act].T @ f)


def test_the_fast_path_gives_the_torques_of_a_plain_reference(recorded):
    """The real-time path (MuJoCo's position and velocity stages only, the task Jacobians stacked
    through G in one product, the WBC's matrices updated in place in buffers that one QP instance
    carries across stance patterns, MuJoCo's moment arms for the torque map) against the plain
    computation of ``_reference_wbc_torques`` on the recorded states: the same motor torques."""
    m, ctl, states = recorded
    idx = RobotIndex.from_model(m)
    cfg = WbcConfig()
    u_max = m.actuator_forcerange[idx.actuators, 1]
    fast, ws, d = WholeBodyQP(idx.n_red, idx.act_red, u_max, cfg), Workspace(m, idx), mujoco.MjData(m)
    patterns, worst = set(), 0.0
    # in a shuffled order: the buffers go from each stance pattern to every other (and back)
    for k in np.random.default_rng(0).permutation(len(states)):
        qpos, qvel, tasks = states[k]
        d.qpos[:], d.qvel[:] = qpos, qvel
        mujoco.mj_fwdPosition(m, d)
        mujoco.mj_fwdVelocity(m, d)
        rs = reduced_state(m, d, idx, ws=ws)
        T = np.linalg.inv(motor_jacobian_mujoco(m, d, idx, rs.G, ws.moment)).T
        sol = fast.solve(rs, tasks, T)
        assert not sol.status.startswith("fallback")
        ref = _reference_wbc_torques(m, qpos, qvel, tasks, idx, u_max, cfg)
        worst = max(worst, float(np.abs(sol.u - ref).max()))
        patterns.add(tuple(tasks.stance[s] for s in SIDES))
    assert patterns == {(True, True), (True, False), (False, True)}    # every buffer layout, in turn
    # N m (measured 1.4e-9: the force null space, weighted 1e-4 alone, amplifies the rounding)
    assert worst < 1e-6, worst


def test_the_controller_needs_only_the_position_and_velocity_stages(bruce):
    """Given the feet's contact (the estimator's way), the controller runs MuJoCo's position and
    velocity stages only; with the touch sensors it runs the whole mj_forward. From the same states,
    with the touch values of a plain mj_forward, both give the same motor torques, tick by tick,
    through standing, the weight shift and the first steps."""
    m = torque_actuated(bruce.model)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    full, fast = Controller().reset(m, d), Controller().reset(m, d)
    d_full, d_fast = mujoco.MjData(m), mujoco.MjData(m)
    touch_adr = [full.idx.touch_sensor[s] for s in SIDES]
    for _ in range(int(1.3 / m.opt.timestep)):
        for x in (d_full, d_fast):
            x.qpos[:], x.qvel[:], x.qacc_warmstart[:] = d.qpos, d.qvel, d.qacc_warmstart
        u_full = full.control(m, d_full, (0.1, 0.0, 0.0))      # mj_forward, the touch sensors
        touch = dict(zip(SIDES, d_full.sensordata[touch_adr].tolist()))
        u_fast = fast.control(m, d_fast, (0.1, 0.0, 0.0), touch=touch)
        np.testing.assert_array_equal(u_fast, u_full)
        d.ctrl[:] = u_full
        mujoco.mj_step(m, d)
    assert fast.steps_taken >= 1 and fast.steps_taken == full.steps_taken


@pytest.mark.parametrize("solver,cap,capped", [("daqp", 0, "iteration limit"), ("osqp", 1, "maximum iterations reached")])
def test_an_infeasible_wbc_qp_falls_back_on_the_last_torques_and_is_counted(recorded, solver, cap, capped):
    """Normal forces bounded to [0, -1] N (bounds OSQP refuses, silently solving the previous
    problem again) and an iteration cap below what it needs: the QP holds its last solution's torques, counts each
    tick, and solves again once the problem is sound."""
    m, ctl, states = recorded
    d = mujoco.MjData(m)
    idx = RobotIndex.from_model(m)
    cfg = WbcConfig(solver=solver)
    u_max = 0.35 * m.actuator_forcerange[idx.actuators, 1]     # binding limits: an active set to find
    qp = WholeBodyQP(idx.n_red, idx.act_red, u_max, cfg)

    def solve(k):
        d.qpos[:], d.qvel[:] = states[k][:2]
        mujoco.mj_forward(m, d)
        return qp.solve(reduced_state(m, d, idx), states[k][2], torque_matrix(ctl.kin, d.qpos, idx.qposadr))

    first = solve(30)          # walking (a state every 40 ms; the walk starts at 1 s)
    assert not first.status.startswith("fallback") and qp.fallbacks == {}
    qp.cfg = dataclasses.replace(cfg, normal_force_max_n=-1.0)
    held = [solve(k) for k in (31, 32)]
    assert all(h.status == "fallback: invalid bounds (lower > upper)" for h in held)
    qp.cfg = dataclasses.replace(cfg, max_iter=cap)
    held.append(solve(33))
    assert held[-1].status == f"fallback: {capped}"
    assert qp.fallbacks == {"invalid bounds (lower > upper)": 2, capped: 1}
    for h in held:
        np.testing.assert_array_equal(h.u, first.u)
    qp.cfg = cfg
    again = solve(34)
    assert not again.status.startswith("fallback") and not np.array_equal(again.u, first.u)
    # before any solution, the fallback is zero torque
    fresh = WholeBodyQP(idx.n_red, idx.act_red, u_max, dataclasses.replace(cfg, normal_force_max_n=-1.0))
    d.qpos[:], d.qvel[:] = states[0][:2]
    mujoco.mj_forward(m, d)
    sol = fresh.solve(reduced_state(m, d, idx), states[0][2], torque_matrix(ctl.kin, d.qpos, idx.qposadr))
    assert sol.status.startswith("fallback") and np.all(sol.u == 0.0)


def test_an_infeasible_footstep_qp_keeps_the_steps_plan_or_the_nominal_steps():
    """A negative step-length bound leaves no foothold: the planner keeps the step's last plan
    (the same stance foot), or with none the command's nominal steps (hand-computed), counted."""
    cfg = PlannerConfig()
    u0, xi = np.array([0.0, -_W / 2]), np.array([0.0, -_W / 2 + _BY])
    planner = FootstepPlanner(cfg)
    good = planner.plan(u0, False, xi, 0.0, np.array([0.1, 0.0, 0.0]), 0.0)
    planner.cfg = dataclasses.replace(cfg, step_length_max_m=-0.05)
    held = planner.plan(u0, False, xi, 0.01, np.array([0.1, 0.0, 0.0]), 0.0)
    assert held.status.startswith("fallback") and planner.fallbacks and sum(planner.fallbacks.values()) == 1
    np.testing.assert_array_equal(held.steps, good.steps)
    # another stance foot, no plan of its own: the nominal steps of 0.1 m/s from it
    u1 = good.steps[0]
    nominal = planner.plan(u1, True, u1, 0.0, np.array([0.1, 0.0, 0.0]), 0.0)
    T, W = cfg.step_time_s, cfg.step_width_m
    expected = u1 + np.cumsum([[0.1 * T, -W], [0.1 * T, W], [0.1 * T, -W]], axis=0)  # right, left, right
    np.testing.assert_allclose(nominal.steps, expected, atol=1e-12)
    assert nominal.duration == pytest.approx(T) and sum(planner.fallbacks.values()) == 2


# ------------------------------------------------------------------ closed loop
def test_walks_in_place_for_three_seconds(bruce):
    m = torque_actuated(bruce.model)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    ctl = Controller(dataclasses.replace(ControllerConfig())).reset(m, d)
    for _ in range(int(3.0 / m.opt.timestep)):
        d.ctrl[:] = ctl.control(m, d, (0.0, 0.0, 0.0))
        mujoco.mj_step(m, d)
    assert d.qpos[2] > 0.33                 # base still up (0.377 m at home)
    assert ctl.steps_taken >= 6             # it stepped (0.24 s steps after 1 s of standing/shift)
    assert np.linalg.norm(d.qpos[:2]) < 0.3


def test_the_evaluation_runs_several_mpc_jobs_one_after_another():
    """Each job gets its own copy of the model (its floor); the second must not fail on the first's state."""
    from bruce_rl.env.config import paper_stage
    from bruce_rl.evaluation import rollout, surfaces
    from bruce_rl.evaluation.scenarios import Job

    jobs = [Job("surfaces", f"surfaces/{s.name}", 0, 0.1, surface=s) for s in (surfaces.FOAM, surfaces.CONCRETE)]
    trajs = rollout.run_mpc(jobs, 1.0, paper_stage("stand"), progress=lambda _m: None)
    assert [t.job.label for t in trajs] == [j.label for j in jobs]
    assert all(t.fell_at is None and len(t.qpos) == 6 for t in trajs)


def test_a_randomised_mpc_job_meets_the_policys_robot_of_its_seed():
    """The MPC's model of a randomised job carries the draw the policy's evaluation makes for the
    same seed (the environment's own ``randomize``, independently called here): masses, CoM,
    constraint stiffness and backlash; two seeds differ; a nominal job keeps the nominal robot.
    And the controller runs on it."""
    import jax

    from bruce_rl.control.closed_loop import make_sim
    from bruce_rl.env.config import stage
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.evaluation import rollout
    from bruce_rl.evaluation.scenarios import Job

    cfg = stage("kicks")
    nominal, _ = make_sim()
    env = LocomotionEnv.from_config(rollout.eval_config(cfg, 0))
    models = {}
    for seed in (3, 4):
        job = Job("robustness", "robustness/x", seed, 0.2, randomized=True, seed=seed)
        models[seed] = rollout.mpc_model(job, cfg, nominal)
        drawn = env.randomize(jax.random.split(jax.random.PRNGKey(seed))[0])
        np.testing.assert_allclose(models[seed].body_mass, np.asarray(drawn.body_mass), rtol=1e-6)
        np.testing.assert_allclose(models[seed].eq_solimp, np.asarray(drawn.eq_solimp), rtol=1e-6)
        assert np.abs(models[seed].body_mass - nominal.body_mass).max() > 1e-3
    assert np.abs(models[3].body_mass - models[4].body_mass).max() > 1e-3
    plain = rollout.mpc_model(Job("walking", "walking", 0, 0.2), cfg, nominal)
    np.testing.assert_array_equal(plain.body_mass, nominal.body_mass)
    np.testing.assert_array_equal(plain.actuator_gainprm, nominal.actuator_gainprm)   # torque sources stay
    (traj,) = rollout.run_mpc([Job("robustness", "robustness/x", 3, 0.2, randomized=True, seed=3)], 1.0, cfg,
                              progress=lambda _m: None)
    assert traj.fell_at is None and len(traj.qpos) == 11


# ------------------------------------------------------------------ state estimator
@pytest.fixture(scope="module")
def walked(bruce):
    """1.5 s of the true-state controller stepping in place: each tick's exact sensor readings,
    the simulator's state they came from, the controller's stance feet and the touch sensors."""
    from bruce_rl.control.estimator import SensorNoise, SimSensors

    m = torque_actuated(bruce.model)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    mujoco.mj_forward(m, d)
    ctl = Controller(ControllerConfig()).reset(m, d)
    sensors = SimSensors(m, SensorNoise(uniform=0.0, imu_tilt_rad=0.0))
    ticks = []
    for _ in range(int(1.5 / m.opt.timestep)):
        d.ctrl[:] = ctl.control(m, d, (0.0, 0.0, 0.0))
        mujoco.mj_step(m, d)
        mujoco.mj_forward(m, d)     # the sensors of the state after the step
        touch = {s: d.sensordata[ctl.idx.touch_sensor[s]] > 5.0 for s in SIDES}
        ticks.append((sensors.read(d), d.qpos.copy(), d.qvel.copy(),
                      ctl.stance_feet, touch, d.qacc.copy()))
    assert ctl.steps_taken >= 1
    return m, ticks


def test_the_estimator_recovers_the_simulated_state_from_imu_and_encoders(walked):
    """Against the simulator's truth on a recorded run: the loop-closed joints from the motor
    encoders alone (to the soft constraints' own violation), the base tilt, its velocity, and the
    feet's contact against the touch sensors."""
    from bruce_rl.control.estimator import StateEstimator

    m, ticks = walked
    start = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, start, m.key("home").id)
    est = StateEstimator(m)
    est.reset(start, ticks[0][0], np.eye(3))
    free = m.joint("floating_base")
    qa, da = int(free.qposadr[0]), int(free.dofadr[0])
    hinges = np.array([j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE])
    hq, hv = m.jnt_qposadr[hinges], m.jnt_dofadr[hinges]
    joint_err, joint_vel_err, tilt, vel, agree = [], [], [], [], []
    for readings, qpos, qvel, stance, touch, _ in ticks:
        e = est.update(readings, stance)
        joint_err.append(np.abs(e.qpos[hq] - qpos[hq]).max())
        joint_vel_err.append(np.abs(e.qvel[hv] - qvel[hv]).max())
        z = [np.asarray(mat).reshape(3, 3)[:, 2] for mat in
             (_quat_mat(e.qpos[qa + 3:qa + 7]), _quat_mat(qpos[qa + 3:qa + 7]))]
        tilt.append(np.degrees(np.arccos(np.clip(z[0] @ z[1], -1, 1))))
        vel.append(np.linalg.norm(e.qvel[da:da + 3] - qvel[da:da + 3]))
        agree.append(all(est.contact[s] == touch[s] for s in SIDES))
    # measured: 1.5e-4 rad, 0.019 rad/s; tilt 1.6 deg (Madgwick's lag while stepping); 0.008 m/s; 0.895
    assert max(joint_err) < 1e-3 and max(joint_vel_err) < 0.05
    assert max(tilt) < 2.5
    assert np.sqrt(np.mean(np.square(vel))) < 0.03
    assert np.mean(agree) > 0.85


@pytest.mark.parametrize("mode", ["timestamp", "mean"])
def test_the_delay_compensation_predicts_the_state_of_now_from_late_readings(walked, mode):
    """The recorded run's exact readings seen 20 ms late (10 ticks, timestamped): the estimate
    predicted forward is closer to the simulator's state of now than the estimate without
    compensation, by a stated margin: the loop-closed joints' error to a third or less (measured
    0.058 -> 0.017 rad RMS of each tick's largest), the base velocity's by a fifth or more (0.047 ->
    0.034 m/s RMS), the tilt no worse; with the true accelerations (``qacc``) given as the
    commanded ones, the joints' rates closer too. "mean" predicts over the expected delay, here the
    same 20 ms: the same estimate."""
    from bruce_rl.control.estimator import EstimatorConfig, StateEstimator

    m, ticks = walked
    n, dt = 10, m.opt.timestep
    free = m.joint("floating_base")
    qa, da = int(free.qposadr[0]), int(free.dofadr[0])
    hinges = np.array([j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE])
    hq, hv = m.jnt_qposadr[hinges], m.jnt_dofadr[hinges]

    def errors(cfg, commands):
        start = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, start, m.key("home").id)
        est = StateEstimator(m, cfg)
        est.reset(start, dataclasses.replace(ticks[0][0], age_s=0.0), np.eye(3))
        joint, rate, vel, tilt = [], [], [], []
        for k, (_, qpos, qvel, stance, _, _) in enumerate(ticks):
            j = max(0, k - n)
            e = est.update(dataclasses.replace(ticks[j][0], age_s=(k - j) * dt), stance)
            if commands:
                est.applied(ticks[k][5])     # the acceleration of the step after this tick
            if k < 250:                      # past the start-up (the first 10 ticks have no past)
                continue
            joint.append(np.abs(e.qpos[hq] - qpos[hq]).max())
            rate.append(np.abs(e.qvel[hv] - qvel[hv]).max())
            vel.append(np.linalg.norm(e.qvel[da:da + 3] - qvel[da:da + 3]))
            z = [np.asarray(_quat_mat(q)).reshape(3, 3)[:, 2] for q in (e.qpos[qa + 3:qa + 7], qpos[qa + 3:qa + 7])]
            tilt.append(np.degrees(np.arccos(np.clip(z[0] @ z[1], -1, 1))))
        return {key: float(np.sqrt(np.mean(np.square(x)))) for key, x in
                (("joint", joint), ("rate", rate), ("vel", vel), ("tilt", tilt))}

    late = errors(EstimatorConfig(delay_compensation="none"), False)
    comp = errors(EstimatorConfig(delay_compensation=mode, expected_delay_s=n * dt), False)
    assert comp["joint"] < late["joint"] / 3
    assert comp["vel"] < 0.8 * late["vel"]
    assert comp["tilt"] <= late["tilt"] + 0.01
    told = errors(EstimatorConfig(delay_compensation=mode, expected_delay_s=n * dt), True)
    assert told["rate"] < 0.5 * comp["rate"]


def test_the_delay_compensation_says_what_it_needs():
    """A mode it does not know, a negative delay, and timestamp mode on readings without a
    timestamp are refused, each naming the fix."""
    from bruce_rl.control.estimator import EstimatorConfig, Readings, StateEstimator
    from bruce_rl.control.closed_loop import make_sim

    with pytest.raises(ValueError, match="none, mean, timestamp"):
        EstimatorConfig(delay_compensation="smith")
    with pytest.raises(ValueError, match=">= 0"):
        EstimatorConfig(expected_delay_s=-0.01)
    m, d = make_sim()
    est = StateEstimator(m, EstimatorConfig(delay_compensation="timestamp"))
    bare = Readings(gyro=np.zeros(3), acc=np.array([0.0, 0.0, 9.81]), motor_pos=np.zeros(16), motor_vel=np.zeros(16))
    with pytest.raises(ValueError, match="delay_compensation='mean'"):
        est.reset(d, bare, np.eye(3))


def _quat_mat(q):
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, float))
    return out


@pytest.mark.parametrize("state", ["true", "estimated"])
def test_the_real_time_benchmark_times_every_tick_and_its_parts(state):
    """``bruce-rl bench mpc``'s protocol at a tiny size: every tick after the warm-up timed, the
    parts of a tick adding up to no more than the tick, the real-time share consistent with the
    ticks, and the markdown naming the figures."""
    from bruce_rl.benchmarks import mpc

    import os

    core = min(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    before = os.sched_getaffinity(0) if core is not None else None
    result = mpc.run(mpc.MpcBenchConfig(seconds=0.3, warmup_ticks=10, core=core, state=state), progress=lambda _m: None)
    if core is not None:   # pinned while it ran, and this process's affinity given back after
        assert result["pinned"] == f"core {core}" and os.sched_getaffinity(0) == before
    assert result["ticks"] == 150 - 10 and result["fell_at"] is None
    parts = result["parts_ms"]
    assert {"model", "wbc", "torque_map"} <= set(parts) and (state == "estimated") == ("estimator" in parts)
    assert sum(p["median"] for p in parts.values()) <= result["tick_ms"]["max"] + 1e-6
    assert result["tick_ms"]["median"] <= result["tick_ms"]["p99"] <= result["tick_ms"]["max"]
    assert 0.0 <= result["real_time_share"] <= 1.0
    table = mpc.markdown(result)
    assert "p99" in table and "| wbc |" in table and "QP fallbacks" in table


# ------------------------------------------------------------------ the evaluation on the estimated state
def test_the_sensors_carry_the_given_tilt_and_the_policys_observation_delay(bruce):
    """A given mounting rotation turns the gyro as a hand-made rotation about x does; a delay
    clipped to one period (the policy's 20 ms step, env/latency.py) shows each tick the exact
    reading of 10 ticks (20 ms at 500 Hz) earlier, the first reading before that."""
    from bruce_rl.control.estimator import SensorNoise, SimSensors
    from bruce_rl.model import ACTUATORS

    m = torque_actuated(bruce.model)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
    a = 0.05
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    tilted = SimSensors(m, SensorNoise(uniform=0.0, tilt=(a, 0.0, 0.0)))
    late = SimSensors(m, SensorNoise(uniform=0.0, tilt=(0.0, 0.0, 0.0), delay_std_s=1e3, delay_period_s=0.02))
    pos = [int(m.sensor(f"{name}_pos").adr[0]) for name in ACTUATORS]
    exact, seen = [], []
    for _ in range(30):                 # unpowered: the robot sags, every reading moves
        mujoco.mj_step(m, d)
        gyro = d.sensor("imu_gyro").data.copy()
        np.testing.assert_allclose(tilted.read(d).gyro, rx.T @ gyro, atol=1e-12)
        exact.append((gyro, d.sensordata[pos].copy()))
        r = late.read(d)
        seen.append((r.gyro, r.motor_pos, r.age_s))
    assert np.ptp([e[1] for e in exact], axis=0).max() > 1e-3
    for k in range(30):
        want = exact[max(0, k - 10)]
        np.testing.assert_allclose(seen[k][0], want[0], atol=1e-12)
        np.testing.assert_allclose(seen[k][1], want[1], atol=1e-12)
        assert seen[k][2] == pytest.approx(min(k, 10) * m.opt.timestep, abs=1e-12)    # its timestamp: the age
    assert tilted.read(d).age_s == 0.0


def test_the_estimate_error_is_the_tilt_and_velocity_difference(bruce):
    """A base tilted by 2 deg about x and 0.1 m/s off in y against the truth: 2 deg and 0.1 m/s."""
    from bruce_rl.control.estimator import EstimateError

    m = bruce.model
    truth, seen = mujoco.MjData(m), mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, truth, m.key("home").id)
    mujoco.mj_resetDataKeyframe(m, seen, m.key("home").id)
    free = m.joint("floating_base")
    qa, da = int(free.qposadr[0]), int(free.dofadr[0])
    h = np.radians(2.0) / 2
    seen.qpos[qa + 3:qa + 7] = [np.cos(h), np.sin(h), 0.0, 0.0]
    truth.qpos[qa + 3:qa + 7] = [1.0, 0.0, 0.0, 0.0]
    seen.qvel[da + 1] = truth.qvel[da + 1] + 0.1
    err = EstimateError(m)
    err.add(seen, truth)
    err.add(truth, truth)
    s = err.summary()
    assert s["estimate_tilt_deg_max"] == pytest.approx(2.0, abs=1e-9)
    assert s["estimate_tilt_deg_rms"] == pytest.approx(np.sqrt(2.0), abs=1e-6)     # sqrt((4 + 0) / 2)
    assert s["estimate_velocity_max"] == pytest.approx(0.1, abs=1e-12)


def test_the_evaluations_mpc_runs_on_the_estimated_state_and_says_so(tmp_path):
    """``run_suite(controller="mpc", mpc_state=...)`` on one pushed second: the estimated run
    follows another path than the true-state run (which repeats itself exactly), so the controller
    read something other than the truth; the estimator's error is there, non-zero (the sensors are
    noisy) and small while standing, and its velocity error right after the push is most of the
    push (an instantaneous push, which the accelerometer never sees); runs.csv, results.json and
    results.md name the state."""
    import csv
    import json

    from bruce_rl.env.config import stage
    from bruce_rl.evaluation import rollout, scenarios
    from bruce_rl.evaluation.suite import run_suite

    push = scenarios.Push("forward", (0.3, 0.0), 0.5, 1.0)
    s = dataclasses.replace(scenarios.suite("quick"), pushes=(push,), mpc_max_s=1.0, videos=False)
    trajs, results = {}, {}
    for state in ("true", "estimated"):
        trajs[state] = []
        results[state] = run_suite(controller="mpc", suite_name=s, out=tmp_path / state, only=("push",),
                                   mpc_state=state, progress=lambda _m: None, trajectories=trajs[state])
    (tr_true,), (tr_est,) = trajs["true"], trajs["estimated"]
    (again,) = rollout.run_mpc([tr_true.job], 1.0, stage("stand"), progress=lambda _m: None)
    np.testing.assert_array_equal(again.qpos, tr_true.qpos)
    n = min(len(tr_true.qpos), len(tr_est.qpos))
    assert np.abs(tr_est.qpos[:n] - tr_true.qpos[:n]).max() > 1e-4
    rows = {state: next(csv.DictReader(open(tmp_path / state / "runs.csv"))) for state in trajs}
    assert rows["true"]["state"] == "true" and rows["true"]["estimate_tilt_deg_rms"] == ""
    assert rows["estimated"]["state"] == "estimated"
    est = rows["estimated"]
    assert 0.01 < float(est["estimate_tilt_deg_rms"]) < 3.0
    assert 0.001 < float(est["estimate_velocity_mps_rms"]) < 0.1
    assert float(est["estimate_velocity_mps_max"]) > 0.5 * push.velocity_mps[0]
    for state in trajs:
        saved = json.loads((tmp_path / state / "results.json").read_text())
        assert saved["mpc_state"] == state and (saved["estimator"] is None) == (state == "true")
        md = (tmp_path / state / "results.md").read_text()
        assert f"(mpc, {state} state" in md.splitlines()[0]
    assert "push/forward" in results["estimated"]["estimator"]
    assert "State estimator error" in (tmp_path / "estimated" / "results.md").read_text()
