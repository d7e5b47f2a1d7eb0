"""``bruce-rl model check``: drive every mechanism in MuJoCo C and compare with the closed forms.

The robot hangs from a fixed base (so the legs move freely) and its position servos drive the
motors through targets across each mechanism's range. Per mechanism we report:

* position error: output joint angle in simulation vs the closed form evaluated at the simulated
  motor angles (steady state at each target);
* velocity error: ``|q̇_out - J(q) q̇_motor| / |J q̇_motor|`` over a sinusoidal drive;
* torque error: with an external torque ``tau`` on the outputs and the motors held, the change of
  the motor (or linkage-input) torques vs ``-J^T tau`` (virtual work), gravity and dry friction off;
* closure gap: the largest violation of the mechanism's equality constraints during the drive;
* backlash: the output play measured by loading the output both ways with the motors held (minus
  the same measurement on the backlash-free model), against the configured deadband;
* singularities: configurations of the target range where the singularity measure (|sin| between
  links) falls below the threshold, from the closed form; and the smallest measure met in simulation.

Both legs are checked; the leg numbers are the worse of the two.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import mujoco
import numpy as np

from bruce_rl.mechanisms import differential, planar
from bruce_rl.mechanisms.differential import DifferentialParams
from bruce_rl.model.builder import SIDES, BruceModel, BuildOptions, build
from bruce_rl.model.params import OG_BRUCE, BruceParams

SETTLE_S = 0.5
MOVE_S = 0.5
N_TARGETS = 12
VELOCITY_S = 1.5
TEST_TORQUE_NM = 1.0
CHECK_BACKLASH_DEG = 0.5


@dataclasses.dataclass
class MechanismReport:
    mechanism: str
    variant: str
    max_position_error_rad: float
    velocity_rel_error: float
    torque_rel_error: float
    max_closure_gap: float
    closure_gap_unit: str
    backlash_configured_rad: float | None = None
    backlash_measured_rad: float | None = None
    singularities_in_range: int = 0
    min_singularity_measure_sim: float | None = None
    notes: str = ""

    @property
    def backlash_error(self) -> float | None:
        if not self.backlash_configured_rad:
            return None
        return abs(self.backlash_measured_rad - self.backlash_configured_rad) / self.backlash_configured_rad


# ---------------------------------------------------------------------- simulation helpers
class _Rig:
    """A fixed-base model at its ``home`` keyframe with name lookups and stepping helpers."""

    def __init__(self, bm: BruceModel, gravity: bool = True, friction: bool = True):
        self.bm = bm
        self.m = bm.model
        self.m.opt.jacobian = mujoco.mjtJacobian.mjJAC_DENSE
        # Contacts off: the check is about the mechanisms, and a hanging foot must not touch the
        # floor or the other leg.
        self.m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        if not gravity:
            self.m.opt.gravity[:] = 0.0
        if not friction:
            self.m.dof_frictionloss[:] = 0.0
            self.m.tendon_frictionloss[:] = 0.0
        self.d = mujoco.MjData(self.m)
        mujoco.mj_resetDataKeyframe(self.m, self.d, self.m.key("home").id)
        mujoco.mj_forward(self.m, self.d)
        self.ctrl0 = self.d.ctrl.copy()

    def q(self, joint: str) -> float:
        return float(self.d.joint(joint).qpos[0])

    def v(self, joint: str) -> float:
        return float(self.d.joint(joint).qvel[0])

    def act_force(self, name: str) -> float:
        return float(self.d.actuator(name).force[0])

    def set_ctrl(self, targets: dict[str, float]) -> None:
        for name, value in targets.items():
            self.d.actuator(name).ctrl[0] = value

    def move_to(self, targets: dict[str, float], seconds: float = MOVE_S, hold: float = SETTLE_S) -> None:
        """Ramp the servo targets smoothly (cosine profile), then hold: a quasi-static move.

        The servos are underdamped on a hanging leg (kp 65, kv 0.9), so a step in the target would
        overshoot and could throw a linkage through a singularity.
        """
        start = {name: float(self.d.actuator(name).ctrl[0]) for name in targets}
        n = max(1, int(round(seconds / self.m.opt.timestep)))
        for i in range(1, n + 1):
            w = 0.5 - 0.5 * math.cos(math.pi * i / n)
            self.set_ctrl({k: start[k] + w * (v - start[k]) for k, v in targets.items()})
            mujoco.mj_step(self.m, self.d)
        self.step(hold)

    def step(self, seconds: float, callback=None) -> None:
        for _ in range(int(round(seconds / self.m.opt.timestep))):
            mujoco.mj_step(self.m, self.d)
            if callback is not None:
                callback()

    def eq_gap(self, names: list[str]) -> float:
        """Largest violation norm over the named equality constraints (m or rad)."""
        gap = 0.0
        for name in names:
            eid = self.m.equality(name).id
            rows = (self.d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (self.d.efc_id == eid)
            gap = max(gap, float(np.linalg.norm(self.d.efc_pos[rows])))
        return gap

    def eq_generalized_force(self, names: list[str], joint: str) -> float:
        """Generalised force that the named equality constraints apply on one joint's dof."""
        dof = self.m.joint(joint).dofadr[0]
        jac = self.d.efc_J.reshape(self.d.nefc, self.m.nv)
        total = 0.0
        for name in names:
            eid = self.m.equality(name).id
            rows = (self.d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (self.d.efc_id == eid)
            total += float(jac[rows, dof] @ self.d.efc_force[rows])
        return total


def _mech(bm: BruceModel, kind: str, side: str):
    return next(mi for mi in bm.mechanisms if mi.kind == kind and mi.side == side)


# ---------------------------------------------------------------------- differential
def check_differential(params: BruceParams = OG_BRUCE, seed: int = 0) -> MechanismReport:
    rng = np.random.default_rng(seed)
    opts = BuildOptions(mechanisms={"differential"}, fixed_base=True)
    bm = build(opts, params)
    dp = params.differential
    jac = differential.jacobian(dp)
    pos_err = vel_num = vel_den = gap = 0.0
    rig = _Rig(bm)
    for s in SIDES:
        eqs = _mech(bm, "differential", s).equalities
        m1, m2, roll, pitch = f"hip_motor1_{s}", f"hip_motor2_{s}", f"hip_roll_{s}", f"hip_pitch_{s}"
        for _ in range(N_TARGETS):
            out = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.2, 1.0)])
            mot = differential.inverse(dp, out)
            rig.move_to({m1: mot[0], m2: mot[1]})
            expect = differential.forward(dp, np.array([rig.q(m1), rig.q(m2)]))
            pos_err = max(pos_err, float(np.max(np.abs(expect - [rig.q(roll), rig.q(pitch)]))))
            gap = max(gap, rig.eq_gap(eqs))
        start = differential.inverse(dp, np.array([0.0, 0.4]))  # where the sinusoidal drive begins
        rig.move_to({m1: start[0], m2: start[1]})
        t0 = rig.d.time

        def sample():
            nonlocal vel_num, vel_den, gap
            if rig.d.time - t0 < 0.2:
                return
            vm = np.array([rig.v(m1), rig.v(m2)])
            vo = np.array([rig.v(roll), rig.v(pitch)])
            vel_num += float(np.sum((vo - jac @ vm) ** 2))
            vel_den += float(np.sum((jac @ vm) ** 2))
            gap = max(gap, rig.eq_gap(eqs))

        for i in range(int(VELOCITY_S / rig.m.opt.timestep)):
            t = i * rig.m.opt.timestep
            out = np.array([0.3 * math.sin(2 * math.pi * 1.3 * t), 0.4 + 0.4 * math.sin(2 * math.pi * 0.9 * t)])
            mot = differential.inverse(dp, out)
            rig.set_ctrl({m1: mot[0], m2: mot[1]})
            rig.step(rig.m.opt.timestep, sample)
    torque_err = _differential_torque(bm, jac)
    conf, meas = _backlash_differential(params)
    return MechanismReport("differential", f"rho_l={dp.rho_l:g}, rho_r={dp.rho_r:g}", pos_err,
                           math.sqrt(vel_num / max(vel_den, 1e-30)), torque_err, gap, "rad", conf, meas,
                           0, differential.singularity_measure(dp))


def _differential_torque(bm: BruceModel, jac: np.ndarray) -> float:
    rig = _Rig(bm, gravity=False, friction=False)
    err = 0.0
    rng = np.random.default_rng(1)
    for s in SIDES:
        motors = [f"hip_motor1_{s}", f"hip_motor2_{s}"]
        outs = [f"hip_roll_{s}", f"hip_pitch_{s}"]
        rig.step(SETTLE_S)
        base = np.array([rig.act_force(a) for a in motors])
        tau = rng.uniform(-1, 1, 2) * TEST_TORQUE_NM
        for j, t in zip(outs, tau):
            rig.d.qfrc_applied[rig.m.joint(j).dofadr[0]] = t
        rig.step(1.0)
        delta = np.array([rig.act_force(a) for a in motors]) - base
        expect = -jac.T @ tau
        err = max(err, float(np.linalg.norm(delta - expect) / np.linalg.norm(expect)))
        rig.d.qfrc_applied[:] = 0.0
    return err


def _play(bm: BruceModel, joint: str, torque: float) -> float:
    """Half the output travel between +torque and -torque with the motors held (rad).

    The position is averaged over the last 0.3 s of each hold: a link resting against the end of
    its deadband may jitter by ~1e-3 rad at a 2 ms step.
    """
    rig = _Rig(bm, gravity=False, friction=False)
    dof = rig.m.joint(joint).dofadr[0]
    rig.step(SETTLE_S)
    ends = []
    for sign in (1.0, -1.0):
        rig.d.qfrc_applied[dof] = sign * torque
        rig.step(0.7)
        samples: list[float] = []
        rig.step(0.3, lambda: samples.append(rig.q(joint)))
        ends.append(float(np.mean(samples)))
    return 0.5 * abs(ends[0] - ends[1])


def _backlash_differential(params: BruceParams) -> tuple[float, float]:
    deg = CHECK_BACKLASH_DEG
    loose = build(BuildOptions(mechanisms={"differential"}, fixed_base=True, backlash_deg={"differential": deg}), params)
    rigid = build(BuildOptions(mechanisms={"differential"}, fixed_base=True), params)
    load = params.backlash_reference_torque_nm
    measured = _play(loose, "hip_roll_r", load) - _play(rigid, "hip_roll_r", load)
    return math.radians(deg), measured


# ---------------------------------------------------------------------- five-bar and four-bar
def _linkage_targets(bm: BruceModel, rng: np.random.Generator, n: int) -> list[dict[str, float]]:
    """Random (knee, ankle) inside the joint limits whose crank stays inside the four-bar's range."""
    kin = bm.kinematics
    lo, hi = bm.params.four_bar_output_range
    out = []
    while len(out) < n:
        knee = rng.uniform(0.2, 1.8)
        ankle = rng.uniform(-1.0, 0.8)
        crank = float(kin.five_bar.inverse(knee, ankle)[1])
        if not lo + 0.1 < crank < hi - 0.1:
            continue
        out.append({"knee": knee, "crank": crank, "ankle": ankle, "motor": kin.four_bar.motor_from_output(crank)})
    return out


def check_linkages(params: BruceParams = OG_BRUCE, rep: str = "loop", seed: int = 0) -> list[MechanismReport]:
    """Five-bar (knee, crank -> knee, ankle) and four-bar (motor -> crank) on the all-closed leg.

    ``rep``: both linkages as point constraints (``loop``), distance constraints (``rod``) or polynomial couplings (``poly``).
    """
    rng = np.random.default_rng(seed)
    bm = build(BuildOptions(mechanisms="all", four_bar=rep, five_bar=rep, fixed_base=True), params)
    rig = _Rig(bm)
    stats = {k: dict(pos=0.0, vn=0.0, vd=0.0, gap=0.0, meas=1.0) for k in ("five_bar", "four_bar")}
    for s in SIDES:
        _linkage_at_targets(bm, rig, rng, s, stats)
        _four_bar_sweep(bm, rig, s, stats)
        _linkage_velocity(bm, rig, s, stats)
    return _linkage_reports(bm, params, rep, stats)


def _linkage_at_targets(bm: BruceModel, rig: _Rig, rng: np.random.Generator, s: str, stats: dict) -> None:
    """Position error, closure gap and singularity measure at random (knee, crank) targets of side ``s``."""
    kin = bm.kinematics
    eq5, eq4 = _mech(bm, "five_bar", s).equalities, _mech(bm, "four_bar", s).equalities
    knee, ankle, crank, motor = f"knee_pitch_{s}", f"ankle_pitch_{s}", f"ankle_crank_{s}", f"ankle_motor_{s}"
    for tgt in _linkage_targets(bm, rng, N_TARGETS):
        rig.move_to({f"knee_motor_{s}": tgt["knee"], f"ankle_motor_{s}": tgt["motor"]})
        q_knee, q_crank, q_motor = rig.q(knee), rig.q(crank), rig.q(motor)
        ankle_cf = kin.five_bar.forward(q_knee, q_crank)[1]
        crank_cf = kin.four_bar.output_from_motor(q_motor)
        stats["five_bar"]["pos"] = max(stats["five_bar"]["pos"], abs(planar.wrap(ankle_cf - rig.q(ankle))))
        stats["four_bar"]["pos"] = max(stats["four_bar"]["pos"], abs(planar.wrap(crank_cf - q_crank)))
        stats["five_bar"]["gap"] = max(stats["five_bar"]["gap"], rig.eq_gap(eq5))
        stats["four_bar"]["gap"] = max(stats["four_bar"]["gap"], rig.eq_gap(eq4))
        stats["five_bar"]["meas"] = min(stats["five_bar"]["meas"], kin.five_bar.singularity_measure(q_knee, q_crank))
        stats["four_bar"]["meas"] = min(stats["four_bar"]["meas"],
                                        kin.four_bar.singularity_measure(kin.four_bar.input_nominal_rad + q_motor))


def _four_bar_sweep(bm: BruceModel, rig: _Rig, s: str, stats: dict) -> None:
    """The four-bar across its whole motor range (the knee follows so the ankle stays inside its limits)."""
    kin = bm.kinematics
    eq4 = _mech(bm, "four_bar", s).equalities
    crank, motor = f"ankle_crank_{s}", f"ankle_motor_{s}"
    m_lo, m_hi = kin.four_bar.motor_range()
    for q_m in np.linspace(m_lo, m_hi, 25):
        c = kin.four_bar.output_from_motor(q_m)
        rig.move_to({f"knee_motor_{s}": float(np.clip(c + 0.2, 0.05, 2.3)), f"ankle_motor_{s}": q_m},
                    seconds=0.2, hold=0.3)
        crank_cf = kin.four_bar.output_from_motor(rig.q(motor))
        stats["four_bar"]["pos"] = max(stats["four_bar"]["pos"], abs(planar.wrap(crank_cf - rig.q(crank))))
        stats["four_bar"]["gap"] = max(stats["four_bar"]["gap"], rig.eq_gap(eq4))
        stats["four_bar"]["meas"] = min(stats["four_bar"]["meas"],
                                        kin.four_bar.singularity_measure(kin.four_bar.input_nominal_rad + rig.q(motor)))


def _linkage_velocity(bm: BruceModel, rig: _Rig, s: str, stats: dict) -> None:
    """Velocity error of both linkages of side ``s`` over a sinusoidal drive of knee and crank."""
    kin = bm.kinematics
    knee, ankle, crank, motor = f"knee_pitch_{s}", f"ankle_pitch_{s}", f"ankle_crank_{s}", f"ankle_motor_{s}"
    rig.move_to({f"knee_motor_{s}": 1.0, f"ankle_motor_{s}": kin.four_bar.motor_from_output(0.3)})
    t0 = rig.d.time

    def sample():
        if rig.d.time - t0 < 0.2:
            return
        q_knee, q_crank, q_motor = rig.q(knee), rig.q(crank), rig.q(motor)
        j5 = kin.five_bar.jacobian(q_knee, q_crank)
        v5 = j5 @ np.array([rig.v(knee), rig.v(crank)])
        stats["five_bar"]["vn"] += float((rig.v(ankle) - v5[1]) ** 2)
        stats["five_bar"]["vd"] += float(v5[1] ** 2)
        v4 = kin.four_bar.jacobian(kin.four_bar.input_nominal_rad + q_motor) * rig.v(motor)
        stats["four_bar"]["vn"] += float((rig.v(crank) - v4) ** 2)
        stats["four_bar"]["vd"] += float(v4**2)

    for i in range(int(VELOCITY_S / rig.m.opt.timestep)):
        t = i * rig.m.opt.timestep
        k = 1.0 + 0.5 * math.sin(2 * math.pi * 1.1 * t)
        c = 0.3 + 0.5 * math.sin(2 * math.pi * 0.8 * t)
        rig.set_ctrl({f"knee_motor_{s}": k, f"ankle_motor_{s}": kin.four_bar.motor_from_output(c)})
        rig.step(rig.m.opt.timestep, sample)


def _linkage_reports(bm: BruceModel, params: BruceParams, rep: str, stats: dict) -> list[MechanismReport]:
    """The two linkages' reports from the drive's ``stats``, with their torque and backlash checks."""
    kin = bm.kinematics
    t5, t4 = _linkage_torque(bm)
    conf5, meas5 = _backlash_linkage(params, "five_bar", "ankle_pitch_r", rep)
    conf4, meas4 = _backlash_linkage(params, "four_bar", "ankle_crank_r", rep)
    variant = "all mechanisms closed"
    fb_sing = len(kin.five_bar.singularities(21))
    fo_sing = len(kin.four_bar.singularities())
    note5 = note4 = ""
    if rep == "poly":
        caveat = "; its play is that of the fitted map's slope (docs/model.md)"
        note5 = f"poly representation: fit error reported {kin.five_bar.fit_polynomial()[1]:.2e} rad{caveat}"
        note4 = f"poly representation: fit error reported {kin.four_bar.fit_polynomial(inverse=True)[1]:.2e} rad{caveat}"
    units = {"five_bar": "rad" if rep == "poly" else "m", "four_bar": "rad (motor)" if rep == "poly" else "m"}
    return [
        MechanismReport(f"five_bar ({rep})", variant, stats["five_bar"]["pos"],
                        math.sqrt(stats["five_bar"]["vn"] / max(stats["five_bar"]["vd"], 1e-30)), t5,
                        stats["five_bar"]["gap"], units["five_bar"], conf5, meas5, fb_sing, stats["five_bar"]["meas"],
                        note5),
        MechanismReport(f"four_bar ({rep})", variant, stats["four_bar"]["pos"],
                        math.sqrt(stats["four_bar"]["vn"] / max(stats["four_bar"]["vd"], 1e-30)), t4,
                        stats["four_bar"]["gap"], units["four_bar"], conf4, meas4, fo_sing,
                        stats["four_bar"]["meas"], note4),
    ]


def _linkage_torque(bm: BruceModel) -> tuple[float, float]:
    """External knee/ankle torques vs the five-bar's J^T and the four-bar's ratio (motors held)."""
    kin = bm.kinematics
    rig = _Rig(bm, gravity=False, friction=False)
    rng = np.random.default_rng(2)
    err5 = err4 = 0.0
    for s in SIDES:
        knee, ankle, crank, motor = f"knee_pitch_{s}", f"ankle_pitch_{s}", f"ankle_crank_{s}", f"ankle_motor_{s}"
        eq5 = _mech(bm, "five_bar", s).equalities
        rig.step(SETTLE_S)
        base_knee = rig.act_force(f"knee_motor_{s}")
        base_crank = -rig.eq_generalized_force(eq5, crank)
        base_motor = rig.act_force(f"ankle_motor_{s}")
        tau = rng.uniform(-1, 1, 2) * TEST_TORQUE_NM
        rig.d.qfrc_applied[rig.m.joint(knee).dofadr[0]] = tau[0]
        rig.d.qfrc_applied[rig.m.joint(ankle).dofadr[0]] = tau[1]
        rig.step(1.0)
        q_knee, q_crank, q_motor = rig.q(knee), rig.q(crank), rig.q(motor)
        j5 = kin.five_bar.jacobian(q_knee, q_crank)
        # Torques the mechanism needs at its inputs: knee motor and crank (what the four-bar supplies).
        meas5 = np.array([rig.act_force(f"knee_motor_{s}") - base_knee, -rig.eq_generalized_force(eq5, crank) - base_crank])
        expect5 = -j5.T @ tau
        err5 = max(err5, float(np.linalg.norm(meas5 - expect5) / np.linalg.norm(expect5)))
        # Four-bar: the crank load is meas5[1]; the motor must supply J4 * (that) (virtual work).
        j4 = kin.four_bar.jacobian(kin.four_bar.input_nominal_rad + q_motor)
        expect4 = j4 * meas5[1]
        err4 = max(err4, abs((rig.act_force(motor) - base_motor) - expect4) / abs(expect4))
        rig.d.qfrc_applied[:] = 0.0
    return err5, err4


def _backlash_linkage(params: BruceParams, mech: str, joint: str, rep: str) -> tuple[float, float]:
    deg = CHECK_BACKLASH_DEG
    loose = build(BuildOptions(mechanisms="all", four_bar=rep, five_bar=rep, fixed_base=True,
                               backlash_deg={mech: deg}), params)
    rigid = build(BuildOptions(mechanisms="all", four_bar=rep, five_bar=rep, fixed_base=True), params)
    load = params.backlash_reference_torque_nm
    measured = _play(loose, joint, load) - _play(rigid, joint, load)
    return math.radians(deg), measured


# ---------------------------------------------------------------------- driver
def run_checks(params: BruceParams = OG_BRUCE, representations: tuple[str, ...] = ("loop", "rod", "poly"),
               unequal_rho: float = 1.5, progress=print) -> list[MechanismReport]:
    reports = []
    progress("checking the differential (rho_L = rho_R) ...")
    reports.append(check_differential(params))
    progress(f"checking the differential (rho_R = {unequal_rho}) ...")
    reports.append(check_differential(dataclasses.replace(params, differential=DifferentialParams(1.0, unequal_rho))))
    for rep in representations:
        progress(f"checking the five-bar and the four-bar ({rep}) ...")
        reports.extend(check_linkages(params, rep))
    return reports


def format_table(reports: list[MechanismReport]) -> str:
    head = (f"{'mechanism':<18} {'variant':<24} {'pos err':>9} {'vel err':>8} {'torque err':>10} "
            f"{'closure gap':<22} {'play cfg':>9} {'play meas':>9} {'sing.':>5} {'min meas':>8}")
    lines = [head, "-" * len(head)]
    for r in reports:
        cfg = f"{math.degrees(r.backlash_configured_rad):.3f}°" if r.backlash_configured_rad else "-"
        meas = f"{math.degrees(r.backlash_measured_rad):.3f}°" if r.backlash_measured_rad is not None else "-"
        minm = f"{r.min_singularity_measure_sim:.3f}" if r.min_singularity_measure_sim is not None else "-"
        lines.append(f"{r.mechanism:<18} {r.variant:<24} {r.max_position_error_rad:9.2e} {r.velocity_rel_error:8.2%} "
                     f"{r.torque_rel_error:10.2%} {r.max_closure_gap:10.2e} {r.closure_gap_unit:<11} {cfg:>9} "
                     f"{meas:>9} {r.singularities_in_range:5d} {minm:>8}")
        if r.notes:
            lines.append(f"    {r.notes}")
    return "\n".join(lines)


def write_json(reports: list[MechanismReport], path: str | Path) -> None:
    """Write atomically (a temporary file renamed into place): no partial file is left behind."""
    from bruce_rl.files import atomic_write

    rows = [dict(dataclasses.asdict(r), backlash_rel_error=r.backlash_error) for r in reports]
    atomic_write(path, json.dumps({"mechanisms": rows, "singularity_threshold": planar.SINGULARITY_THRESHOLD}, indent=2))
