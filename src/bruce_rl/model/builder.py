"""Build BRUCE with ``mujoco.MjSpec``: any subset of its parallel mechanisms as closed chains.

Every variant is the same robot with the same 16 motors (actuator space) and the same masses:

* a **closed** mechanism gets its motor rotor joints, passive joints and links, and equality
  constraints (differential: tendon couplings of eq. 1; five-bar: a point constraint, eq. 4;
  four-bar: a point constraint (``loop``) or the polynomial coupling of eq. 6 (``poly``)), with
  the backlash deadband in the constraints' impedance (eq. 9);
* an **open** mechanism is replaced by its ideal serial mapping: its motors' position actuators
  act on fixed tendons that express each motor angle as a linear function of the output joints
  (exact for the differential, the five-bar's and four-bar's Jacobians at the nominal pose
  otherwise), so the actuators apply exactly ``tau_out = J^{-T} tau_motor`` to the output joints,
  and the rotor inertia, damping and friction move onto those tendons (reflected through J).
  With no mechanism closed the model is the serial "simplified" robot in kinematic joint space.

The mechanisms compose along the leg: ankle motor -> four-bar (thigh) -> ankle crank -> five-bar
(with the knee motor) -> knee and ankle. If only the four-bar is closed, the crank drives the
ankle through the five-bar's ideal mapping, a tendon coupling; if only the five-bar is closed, the
ankle motor drives the crank through the four-bar's nominal ratio.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping

import mujoco
import numpy as np

from bruce_rl.files import UserError
from bruce_rl.mechanisms import differential, five_bar, four_bar, mjcf, planar
from bruce_rl.mechanisms.backlash import ConstraintSoftness, rigid_softness, softness_for_deadband
from bruce_rl.model.params import OG_BRUCE, BruceParams, mirror

MECHANISMS = ("differential", "five_bar", "four_bar")
# loop: coupler body + point constraint (eq. 4); rod: the coupler as a distance constraint (the
# same kinematics, one row, no coupler dof); poly: a polynomial coupling (eq. 6).
FOUR_BAR_REPRESENTATIONS = ("loop", "rod", "poly")
FIVE_BAR_REPRESENTATIONS = ("loop", "rod", "poly")
#: A rod's or polynomial coupling's deadband joins two light links (no coupler mass between them):
#: critically damped, its engaged impedance chatters at a 2 ms step (the output jitters +-0.14 to
#: 0.24 deg under the reference load, and the play reads 0.64-0.71 deg for 0.5); damping ratio 2:
#: +-0.01 deg, 4: none, the play within 3 % of the configured (measured: docs/model.md). The point
#: constraints keep 1: their coupler's mass damps them.
LIGHT_DEADBAND_DAMPRATIO = 4.0
TERRAINS = ("flat", "rough")
SIDES = ("r", "l")
LEG_MOTORS = ("hip_yaw", "hip_motor1", "hip_motor2", "knee_motor", "ankle_motor")
ARM_MOTORS = ("shoulder_pitch", "shoulder_roll", "elbow_pitch")
#: Actuator order of every variant: right leg, left leg, right arm, left arm.
ACTUATORS = tuple(f"{m}_{s}" for s in SIDES for m in LEG_MOTORS) + tuple(f"{m}_{s}" for s in SIDES for m in ARM_MOTORS)

# Collision filtering: feet touch the ground and each other (bit 0); other links touch only the
# ground (bit 1) so that overlapping neighbours never collide.
_FLOOR = dict(contype=1, conaffinity=3)
_FOOT = dict(contype=1, conaffinity=1)
_LINK = dict(contype=2, conaffinity=0)
_VISUAL = dict(contype=0, conaffinity=0, group=2)


def parse_mechanisms(value: str | Iterable[str]) -> frozenset[str]:
    """``"all"``, ``"none"`` or a comma list of mechanism names -> a validated set."""
    if isinstance(value, str):
        text = value.strip().lower()
        if text == "all":
            return frozenset(MECHANISMS)
        if text in ("none", "", "serial"):
            return frozenset()
        items = [v.strip() for v in text.split(",") if v.strip()]
    else:
        items = list(value)
    unknown = [v for v in items if v not in MECHANISMS]
    if unknown:
        raise UserError(f"unknown mechanism {', '.join(map(repr, unknown))}: valid names are "
                        f"{', '.join(MECHANISMS)} (or 'all' / 'none')")
    return frozenset(items)


@dataclasses.dataclass(frozen=True)
class BuildOptions:
    """Which model to build. ``backlash_deg`` maps mechanism -> one-sided play in degrees of output."""

    mechanisms: frozenset[str] = frozenset(MECHANISMS)
    four_bar: str = "loop"
    five_bar: str = "loop"
    backlash_deg: Mapping[str, float] = dataclasses.field(default_factory=dict)
    terrain: str = "flat"
    terrain_seed: int = 0
    terrain_max_height_m: float = 0.02  # [paper] Table "Parameter specifications": Δh in [0, 0.02] m
    fixed_base: bool = False
    # The BEAR joints' friction loss ([og] 0.0659 N m, BruceParams.bear): there it sits in a default
    # class only the actuators use, so the public model applies none; here it is on unless this is
    # False. Its 10 friction rows cost 7-12 % of a step (docs/benchmarks.md).
    joint_friction: bool = True
    # Training wheels (not BRUCE's): > 0 lengthens each sole by this much (m) at the toe and at
    # the heel, a longer fore-aft support for exploration, which a policy must then lose (trained
    # policies run on BRUCE's sole; docs/training.md). Mass and inertia unchanged (explicit inertial).
    sole_extension_m: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "mechanisms", parse_mechanisms(self.mechanisms))
        if self.four_bar not in FOUR_BAR_REPRESENTATIONS:
            raise UserError(f"four-bar representation must be one of {FOUR_BAR_REPRESENTATIONS}, got {self.four_bar!r}")
        if self.five_bar not in FIVE_BAR_REPRESENTATIONS:
            raise UserError(f"five-bar representation must be one of {FIVE_BAR_REPRESENTATIONS}, got {self.five_bar!r}")
        if self.terrain not in TERRAINS:
            raise UserError(f"terrain must be one of {TERRAINS}, got {self.terrain!r}")
        for name, value in self.backlash_deg.items():
            parse_mechanisms([name])
            if not np.isfinite(value) or value < 0.0 or value > 10.0:
                raise UserError(f"backlash of {name} must be in [0, 10] deg, got {value!r}")
        if not 0.0 <= self.sole_extension_m <= 0.06:
            raise UserError(f"sole_extension_m must be in [0, 0.06] m (0: BRUCE's sole; more: training wheels "
                            f"at toe and heel), got {self.sole_extension_m!r}")
        if not 0.0 <= self.terrain_max_height_m <= 0.2:
            raise UserError(f"terrain_max_height_m must be in [0, 0.2] m, got {self.terrain_max_height_m!r}")

    def closed(self, mechanism: str) -> bool:
        return mechanism in self.mechanisms

    @property
    def variant(self) -> str:
        if not self.mechanisms:
            return "serial"
        if self.mechanisms == frozenset(MECHANISMS):
            return "all"
        return "+".join(m for m in MECHANISMS if m in self.mechanisms)


@dataclasses.dataclass
class MechanismInstance:
    """One mechanism in one leg, as built: names of its MuJoCo elements and its parameters."""

    kind: str
    side: str
    closed: bool
    actuators: list[str]
    outputs: list[str]
    passive_joints: list[str]
    equalities: list[str]
    deadband: float
    deadband_unit: str
    parameters: dict


@dataclasses.dataclass
class BruceModel:
    """A built BRUCE: the spec, the compiled model and what the builder knows about it."""

    spec: mujoco.MjSpec
    model: mujoco.MjModel
    options: BuildOptions
    params: BruceParams
    mechanisms: list[MechanismInstance]
    kinematics: LegKinematics
    #: Motor-space nominal pose (``home``), actuator order :data:`ACTUATORS`.
    q_nom: np.ndarray

    def to_xml(self) -> str:
        return self.spec.to_xml()


# ---------------------------------------------------------------------- leg kinematics
class LegKinematics:
    """The leg's mechanisms as analytic objects (one geometry for both legs: the left mirrors y)."""

    def __init__(self, p: BruceParams):
        self.p = p
        self.differential = p.differential
        # Five-bar in the thigh plane, origin at the knee. Chain 1: shank (knee -> ankle) then the
        # foot lever (ankle -> attachment); chain 2: the ankle crank then the coupler.
        shank_uv = planar.body_to_plane(p.ankle_pos)
        lever_uv = planar.body_to_plane((-p.five_bar_lever_m, 0.0, 0.0))
        crank_uv = planar.body_to_plane((-p.five_bar_crank_m, 0.0, 0.0))
        q_knee_span = (p.knee_range[0], p.knee_range[1])
        self.five_bar = five_bar.FiveBarParams(
            l1=float(np.hypot(*shank_uv)), l2=p.five_bar_lever_m, l3=p.five_bar_coupler_m, l4=p.five_bar_crank_m,
            theta1_0=float(planar.angle_of(shank_uv)), theta2_0=float(planar.angle_of(lever_uv)),
            theta4_0=float(planar.angle_of(crank_uv)), q1_range=q_knee_span, q2_range=p.ankle_range)
        # Four-bar: motor pivot A up the thigh from the knee D, rocker pointing forward at nominal.
        knee_uv = planar.body_to_plane(p.knee_pos)
        hip_dir = -knee_uv / np.linalg.norm(knee_uv)
        self.four_bar_placement = four_bar.FourBarPlacement(
            input_pivot_uv=knee_uv + p.four_bar_ground_m * hip_dir, output_pivot_uv=knee_uv, y_body=0.0)
        self.four_bar = four_bar.FourBarParams(
            crank_m=p.four_bar_crank_m, coupler_m=p.four_bar_coupler_m, rocker_m=p.four_bar_rocker_m,
            ground_m=p.four_bar_ground_m, output_nominal_rad=-np.pi / 2, output_range_rad=p.four_bar_output_range,
            branch=-1)
        self.four_bar_ratio_nominal = self.four_bar.ratio_at_motor(0.0)

    def deadband_levers(self) -> dict[str, float]:
        """Metres of point-constraint gap per radian of output play, at the standing pose ``home``.

        A point constraint's gap grows only along the link it closes: for an output rotation δ it
        is ``lever * |sin(angle between lever and closing link)| * δ``. Converting a deadband in
        degrees of output with this factor makes the configured play the play at the pose.
        """
        home = dict(self.p.home)
        knee, ankle = home.get("knee_pitch", 0.0), home.get("ankle_pitch", 0.0)
        crank = self.five_bar.inverse(knee, ankle)[1]
        _, t2, t3, _ = self.five_bar._angles(knee, crank)
        fb = self.four_bar
        x = fb.input_nominal_rad + fb.motor_from_output(crank)
        y = fb.forward(x)
        t1 = fb.coupler_angle(x, y)
        return {"five_bar": self.five_bar.l2 * planar.sin_between(t3, t2),
                "four_bar": fb.rocker_m * planar.sin_between(t1, y),
                # the inverted polynomial coupling's residual is in motor radians: rho_4 per output radian
                "four_bar_poly": fb.velocity_ratio(x)}

    # Motor <-> output maps of one leg (exact closed forms). Outputs: hip_roll, hip_pitch, knee, ankle.
    def motors_from_outputs(self, roll: float, pitch: float, knee: float, ankle: float,
                            five_bar_map: str = "exact", four_bar_map: str = "exact") -> dict[str, float]:
        """Outputs -> motors. ``five_bar_map``: ``exact`` (closed form), ``poly`` (the polynomial
        coupling) or ``ideal`` (the open five-bar's nominal-Jacobian map); ``four_bar_map``: ``exact``
        or ``poly`` (so that a keyframe satisfies whichever representation the model uses)."""
        m1, m2 = differential.inverse(self.differential, np.array([roll, pitch]))
        if five_bar_map == "exact":
            crank = float(self.five_bar.inverse(knee, ankle)[1])
        elif five_bar_map == "poly":
            a, _, _ = self.five_bar.fit_polynomial()
            crank = knee + four_bar.polynomial_solve(a, ankle, self.five_bar.inverse(knee, ankle)[1] - knee)
        else:
            crank = float(self.five_bar.linear_inverse()[1] @ np.array([knee, ankle]))
        if four_bar_map == "poly":
            a, _, _ = self.four_bar.fit_polynomial(inverse=True)
            motor = float(np.polynomial.Polynomial(a)(crank))
        else:
            motor = self.four_bar.motor_from_output(crank)
        return {"hip_motor1": float(m1), "hip_motor2": float(m2), "knee_motor": knee,
                "ankle_motor": motor, "ankle_crank": float(crank)}

    def passive_angles(self, knee: float, crank: float, ankle_motor: float) -> dict[str, float]:
        """Coupler joint angles of both linkages at a configuration (relative to their nominal)."""
        fourb = self.four_bar
        x = fourb.input_nominal_rad + ankle_motor
        y = fourb.forward(x)
        c = fourb.coupler_angle(x, y)
        c0 = fourb.coupler_angle(fourb.input_nominal_rad, fourb.output_nominal_rad)
        return {"ankle_5bar_coupler": self.five_bar.coupler_joint(knee, crank),
                "ankle_4bar_coupler": float(planar.wrap((c - x) - (c0 - fourb.input_nominal_rad)))}


# ---------------------------------------------------------------------- builder
def _add_geom(body: mujoco.MjsBody, gtype: mujoco.mjtGeom, size, pos=None, fromto=None, rgba=None, **kw):
    geom = body.add_geom(type=gtype, size=list(size) + [0.0] * (3 - len(size)))
    if fromto is not None:
        geom.fromto = list(map(float, fromto))
    if pos is not None:
        geom.pos = list(map(float, pos))
    if rgba is not None:
        geom.rgba = list(rgba)
    for key, value in kw.items():
        setattr(geom, key, value)
    if geom.contype == 0 and geom.conaffinity == 0:
        geom.mass = 0.0
    return geom


def _inertial(body: mujoco.MjsBody, inertial, side: str, mass: float | None = None) -> None:
    body.mass = inertial.mass if mass is None else mass
    body.ipos = list(mirror(inertial.com, side))
    body.inertia = list(inertial.diaginertia)
    body.explicitinertial = True


def _capsule(body, a, b, radius, rgba=(0.7, 0.72, 0.8, 1.0)):
    return _add_geom(body, mujoco.mjtGeom.mjGEOM_CAPSULE, [radius], fromto=list(a) + list(b), rgba=rgba, **_VISUAL)


class _Builder:
    def __init__(self, params: BruceParams, options: BuildOptions):
        self.p = params
        self.o = options
        self.kin = LegKinematics(params)
        self.levers = self.kin.deadband_levers()
        self.backlash_targets: dict[str, tuple[float, float, float]] = {}  # equality -> (deadband, load, dampratio)
        self.spec = mujoco.MjSpec()
        self.spec.modelname = f"bruce_{options.variant}"
        self.mechanisms: list[MechanismInstance] = []
        self.transmissions: dict[str, tuple[str, str]] = {}  # actuator -> (kind, target)

    # -- helpers
    def deadband_deg(self, mechanism: str) -> float:
        return float(self.o.backlash_deg.get(mechanism, 0.0))

    def softness(self, mechanism: str, lever_m: float | None = None, equality: str | None = None,
                 dampratio: float = 1.0) -> ConstraintSoftness:
        """Rigid constraint parameters; a deadband is set after the first compile (:meth:`_tune_backlash`).

        ``lever_m`` converts the deadband (degrees of output) and the reference torque into the
        units of a point constraint (m, N); ``equality`` names the constraint to tune; ``dampratio``
        is its deadband's (:data:`LIGHT_DEADBAND_DAMPRATIO`).
        """
        if self.deadband_deg(mechanism) > 0.0 and equality is not None:
            lever = 1.0 if lever_m is None else lever_m
            self.backlash_targets[equality] = (np.deg2rad(self.deadband_deg(mechanism)) * lever,
                                               self.p.backlash_reference_torque_nm / lever, dampratio)
        return rigid_softness(self.p.timestep_s)

    def _tune_backlash(self, model: mujoco.MjModel) -> None:
        """Derive each loose constraint's solimp from its deadband, inverse weight and reference load."""
        if not self.backlash_targets:
            return
        data = mujoco.MjData(model)
        mujoco.mj_resetDataKeyframe(model, data, model.key("home").id)
        mujoco.mj_forward(model, data)
        for name, (eps, load, dampratio) in self.backlash_targets.items():
            eid = model.equality(name).id
            row = int(np.flatnonzero((data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (data.efc_id == eid))[0])
            imp = data.efc_KBIP[row, 2]
            inv_weight = float(data.efc_R[row] * imp / (1.0 - imp))  # R = (1 - d) / d * diagApprox
            soft = softness_for_deadband(eps, self.p.timestep_s, inv_weight, load, dampratio)
            eq = self.spec.equality(name)
            eq.solref = soft.solref
            eq.solimp = soft.solimp

    # -- top level
    def build(self) -> BruceModel:
        p, spec = self.p, self.spec
        spec.compiler.degree = False
        spec.option.timestep = p.timestep_s
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.iterations = p.solver_iterations
        spec.option.ls_iterations = p.solver_ls_iterations
        spec.option.impratio = p.impratio
        spec.option.solver = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG,
                              "pgs": mujoco.mjtSolver.mjSOL_PGS}[p.solver]
        spec.option.jacobian = {"auto": mujoco.mjtJacobian.mjJAC_AUTO, "dense": mujoco.mjtJacobian.mjJAC_DENSE,
                                "sparse": mujoco.mjtJacobian.mjJAC_SPARSE}[p.jacobian]
        if not p.warmstart:
            spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_WARMSTART
        if not p.islands:
            spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_ISLAND
        spec.visual.global_.offwidth = 1280
        spec.visual.global_.offheight = 720
        self._world()
        base = self._base()
        for side in SIDES:
            self._leg(base, side)
        for side in SIDES:
            self._arm(base, side)
        self._actuators_and_sensors()
        model = spec.compile()
        q_nom = self._keyframes(model)
        model = spec.compile()
        if self.backlash_targets:
            self._tune_backlash(model)
            model = spec.compile()
        return BruceModel(spec, model, self.o, p, self.mechanisms, self.kin, q_nom)

    def _world(self) -> None:
        spec, o = self.spec, self.o
        world = spec.worldbody
        light = world.add_light(name="sun", pos=[0, 0, 3], dir=[0, 0, -1])
        light.castshadow = False
        tex = spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                               builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=256, height=256,
                               rgb1=[0.2, 0.3, 0.4], rgb2=[0.3, 0.4, 0.5])
        del tex
        mat = spec.add_material(name="grid", texrepeat=[8, 8])
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
        if o.terrain == "flat":
            _add_geom(world, mujoco.mjtGeom.mjGEOM_PLANE, [10, 10, 0.05], material="grid", name="floor", **_FLOOR)
        else:
            nrow = ncol = 161
            heights = _rough_terrain(nrow, ncol, o.terrain_seed)
            # A flat floor at z = 0 with the bumps of a height field rising through it: lowering the
            # height field by d (its geom's z, a per-environment model field) leaves bumps of
            # max_height - d above the floor, and shifting it in x, y gives another patch, so each
            # episode draws its own terrain without rebuilding the model (env.locomotion), through
            # the position of the field's body.
            _add_geom(world, mujoco.mjtGeom.mjGEOM_PLANE, [10, 10, 0.05], material="grid", name="floor", **_FLOOR)
            spec.add_hfield(name="terrain", size=[4.0, 4.0, max(o.terrain_max_height_m, 1e-4), 0.05],
                            nrow=nrow, ncol=ncol, userdata=heights.ravel().tolist())
            # On a body of its own: MuJoCo places the geoms of static bodies once, so a changed
            # geom_pos would not move them; a changed body_pos does.
            holder = world.add_body(name="terrain")
            _add_geom(holder, mujoco.mjtGeom.mjGEOM_HFIELD, [1, 1, 1], material="grid", name="terrain",
                      hfieldname="terrain", **_FLOOR)

    def _base(self) -> mujoco.MjsBody:
        p = self.p
        base = self.spec.worldbody.add_body(name="base_link", pos=[0, 0, 0.5])
        if not self.o.fixed_base:
            base.add_freejoint(name="floating_base")
        _inertial(base, p.base, "r")
        payload = base.add_body(name="payload", pos=list(p.payload.com))
        payload.mass = p.payload.mass
        payload.ipos = [0.0, 0.0, 0.0]
        payload.inertia = list(p.payload.diaginertia)
        payload.explicitinertial = True
        _add_geom(payload, mujoco.mjtGeom.mjGEOM_BOX, [0.03, 0.03, 0.02], rgba=(0.8, 0.3, 0.2, 0.3), **_VISUAL)
        _add_geom(base, mujoco.mjtGeom.mjGEOM_BOX, [0.05, 0.085, 0.1], pos=[0.02, 0, 0.06],
                  rgba=(0.75, 0.78, 0.9, 1.0), name="torso_collision", **_LINK)
        base.add_site(name="imu", pos=list(p.imu_pos), size=[0.01, 0, 0])
        base.add_camera(name="track", pos=[0.9, -0.9, 0.35], xyaxes=[0.707, 0.707, 0, -0.15, 0.15, 0.98],
                        mode=mujoco.mjtCamLight.mjCAMLIGHT_TRACKCOM)
        return base

    # -- legs
    def _leg(self, base: mujoco.MjsBody, s: str) -> None:
        """One leg: its serial chain, then its three mechanisms (closed or their ideal mappings)."""
        yaw, thigh, foot = self._leg_bodies(base, s)
        self._hip_differential(s, yaw)
        self.transmissions[f"knee_motor_{s}"] = ("joint", f"knee_pitch_{s}")
        crank = self._ankle_crank(s, thigh)
        self._knee_five_bar(s, crank, foot)
        self._ankle_four_bar(s, thigh, crank)
        self.transmissions[f"hip_yaw_{s}"] = ("joint", f"hip_yaw_{s}")
        self._rebalance_masses(s)

    def _leg_bodies(self, base: mujoco.MjsBody, s: str) -> tuple[mujoco.MjsBody, mujoco.MjsBody, mujoco.MjsBody]:
        """The serial chain hip yaw -> pitch -> roll (thigh) -> knee (shank) -> ankle (foot); returns
        (hip yaw, thigh, foot), the bodies the mechanisms attach to."""
        p = self.p
        flip = -1.0 if s == "l" else 1.0  # mirrored conventions: roll and yaw axes flip
        bear, passive = p.bear.joint, mjcf.PASSIVE_JOINT
        yaw = base.add_body(name=f"hip_yaw_{s}", pos=list(mirror(p.hip_pos, s)))
        _inertial(yaw, p.hip_yaw, s)
        mjcf.add_hinge(yaw, f"hip_yaw_{s}", (0, 0, -flip), bear, p.hip_yaw_range)
        _capsule(yaw, (0, 0, 0), (0, 0, 0.03), 0.02)
        pitch = yaw.add_body(name=f"hip_pitch_{s}")
        _inertial(pitch, p.hip_pitch, s)
        mjcf.add_hinge(pitch, f"hip_pitch_{s}", (0, -1, 0), passive, p.hip_pitch_range)
        thigh = pitch.add_body(name=f"hip_roll_{s}")
        _inertial(thigh, p.thigh, s)
        mjcf.add_hinge(thigh, f"hip_roll_{s}", (flip, 0, 0), passive, p.hip_roll_range)
        knee_pos = mirror(p.knee_pos, s)
        _capsule(thigh, (0, 0, 0), knee_pos, 0.022)
        _add_geom(thigh, mujoco.mjtGeom.mjGEOM_CAPSULE, [0.02], fromto=list(0.2 * knee_pos) + list(0.85 * knee_pos),
                  name=f"thigh_collision_{s}", **_LINK)

        shank = thigh.add_body(name=f"knee_pitch_{s}", pos=list(knee_pos))
        _inertial(shank, p.shank, s, mass=p.shank.mass if s == "r" else p.shank_left_mass)
        mjcf.add_hinge(shank, f"knee_pitch_{s}", (0, 1, 0), bear, p.knee_range)
        ankle_pos = mirror(p.ankle_pos, s)
        _capsule(shank, (0, 0, 0), ankle_pos, 0.016)
        _add_geom(shank, mujoco.mjtGeom.mjGEOM_CAPSULE, [0.0155], fromto=list(0.25 * ankle_pos) + list(0.75 * ankle_pos),
                  name=f"shin_collision_{s}", **_LINK)
        return yaw, thigh, self._foot(shank, s, ankle_pos)

    def _foot(self, shank: mujoco.MjsBody, s: str, ankle_pos) -> mujoco.MjsBody:
        """The foot on its ankle-pitch joint: the sole capsule, its sites and the touch sensor's zone."""
        p = self.p
        foot = shank.add_body(name=f"ankle_pitch_{s}", pos=list(ankle_pos))
        _inertial(foot, p.foot, s)
        mjcf.add_hinge(foot, f"ankle_pitch_{s}", (0, 1, 0), mjcf.PASSIVE_JOINT, p.ankle_range)
        zc = -p.sole_depth + p.foot_radius
        half = p.foot_half_length + self.o.sole_extension_m
        _add_geom(foot, mujoco.mjtGeom.mjGEOM_CAPSULE, [p.foot_radius],
                  fromto=[p.foot_center_x - half, 0, zc, p.foot_center_x + half, 0, zc],
                  rgba=(0.6, 0.3, 0.2, 1.0) if self.o.sole_extension_m > 0.0 else (0.2, 0.2, 0.25, 1.0),
                  friction=list(p.foot_friction), name=f"foot_{s}", **_FOOT)
        foot.add_site(name=f"foot_{s}", pos=[p.foot_center_x, 0, -p.sole_depth], size=[0.005, 0, 0])
        foot.add_site(name=f"toe_{s}", pos=[p.toe_x, 0, -p.sole_depth], size=[0.005, 0, 0])
        foot.add_site(name=f"heel_{s}", pos=[p.heel_x, 0, -p.sole_depth], size=[0.005, 0, 0])
        touch = foot.add_site(name=f"foot_touch_{s}", pos=[p.foot_center_x, 0, zc],
                              type=mujoco.mjtGeom.mjGEOM_BOX,
                              size=[half + 2 * p.foot_radius, 2 * p.foot_radius, 2 * p.foot_radius])
        touch.rgba = [0, 0, 0, 0]
        return foot

    def _hip_differential(self, s: str, yaw: mujoco.MjsBody) -> None:
        """The hip cable differential (eq. 1): its two motors drive hip roll and pitch."""
        p = self.p
        bear = p.bear.joint
        closed = self.o.closed("differential")
        dnames = differential.DifferentialNames(
            motor_l=f"hip_motor1_{s}", motor_r=f"hip_motor2_{s}", roll=f"hip_roll_{s}", pitch=f"hip_pitch_{s}",
            eq_roll=f"differential_roll_{s}", eq_pitch=f"differential_pitch_{s}")
        if closed:
            soft = self.softness("differential", equality=dnames.eq_roll)
            self.softness("differential", equality=dnames.eq_pitch)
            differential.add_closed(self.spec, p.differential, dnames, yaw, np.zeros(3), (0, 1, 0), bear, soft)
            for m in (dnames.motor_l, dnames.motor_r):
                self.transmissions[m] = ("joint", m)
        else:
            for m, tendon in differential.add_ideal(self.spec, p.differential, dnames, bear).items():
                self.transmissions[m] = ("tendon", tendon)
        self._record("differential", s, closed, [dnames.motor_l, dnames.motor_r], [dnames.roll, dnames.pitch],
                     [dnames.roll, dnames.pitch] if closed else [],
                     [dnames.eq_roll, dnames.eq_pitch] if closed else [], "rad",
                     {"rho_l": p.differential.rho_l, "rho_r": p.differential.rho_r,
                      "jacobian": differential.jacobian(p.differential).tolist()})

    def _ankle_crank(self, s: str, thigh: mujoco.MjsBody) -> mujoco.MjsBody | None:
        """The ankle crank, coaxial with the knee: the four-bar's output and the five-bar's input
        (None when neither is closed)."""
        if not (self.o.closed("five_bar") or self.o.closed("four_bar")):
            return None
        crank_name = f"ankle_crank_{s}"
        crank = mjcf.add_link_body(thigh, crank_name, mirror(self.p.knee_pos, s), mass=mjcf.ROD_MASS_KG,
                                   inertia=(2e-6, 2e-6, 2e-6))
        mjcf.add_hinge(crank, crank_name, (0, 1, 0), mjcf.PASSIVE_JOINT)
        _capsule(crank, (0, 0, 0), (-self.p.five_bar_crank_m, 0, 0), 0.006, rgba=(0.9, 0.6, 0.2, 1))
        return crank

    def _knee_five_bar(self, s: str, crank: mujoco.MjsBody | None, foot: mujoco.MjsBody) -> None:
        """The five-bar from the ankle crank to the foot (eqs. 2-4): a point constraint (loop), a
        distance constraint (rod), a polynomial tendon coupling (poly), or, open, its ideal mapping."""
        p, o = self.p, self.o
        closed = o.closed("five_bar")
        crank_name = f"ankle_crank_{s}"
        fb = self.kin.five_bar
        fnames = five_bar.FiveBarNames(crank=crank_name, coupler=f"ankle_5bar_coupler_{s}",
                                       coupler_tip_site=f"ankle_5bar_coupler_tip_{s}",
                                       attachment_site=f"ankle_attachment_{s}", equality=f"five_bar_{s}",
                                       link1_joint=f"knee_pitch_{s}", link2_joint=f"ankle_pitch_{s}")
        five_loop = o.five_bar == "loop"
        metric = o.five_bar in ("loop", "rod")  # a constraint in metres (a gap), not in radians
        if closed and five_loop:
            five_bar.add_closed(self.spec, fb, fnames, crank, foot, planar.body_to_plane(p.ankle_pos),
                                self.softness("five_bar", self.levers["five_bar"], fnames.equality))
            pts = five_bar.nominal_points(fb)
            coupler_body = self.spec.body(fnames.coupler)
            _capsule(coupler_body, (0, 0, 0), planar.plane_to_body(pts["D"] - pts["P4"]), 0.004, rgba=(0.9, 0.6, 0.2, 1))
            equalities = [fnames.equality]
        elif closed and o.five_bar == "rod":
            five_bar.add_closed_rod(self.spec, fb, fnames, crank, foot, planar.body_to_plane(p.ankle_pos),
                                    self.softness("five_bar", self.levers["five_bar"], fnames.equality,
                                                  LIGHT_DEADBAND_DAMPRATIO))
            equalities = [fnames.equality]
        elif closed:
            five_bar.add_closed_poly(self.spec, fb, fnames, self.softness("five_bar", equality=fnames.equality,
                                                                          dampratio=LIGHT_DEADBAND_DAMPRATIO))
            equalities = [fnames.equality]
        elif o.closed("four_bar"):
            # The four-bar drives the crank; the open five-bar maps it to the ankle ideally.
            g_five = fb.linear_inverse()[1]  # crank = g . (knee, ankle), nominal Jacobian
            tendon = f"five_bar_ideal_residual_{s}"
            mjcf.add_fixed_tendon(self.spec, tendon, {crank_name: 1.0, f"knee_pitch_{s}": -g_five[0],
                                                      f"ankle_pitch_{s}": -g_five[1]})
            mjcf.add_tendon_equality(self.spec, f"five_bar_ideal_{s}", tendon,
                                     self.softness("five_bar", equality=f"five_bar_ideal_{s}"))
            equalities = []
        else:
            equalities = []
        a5, fit5_max, fit5_rms = fb.fit_polynomial()
        self._record("five_bar", s, closed, [f"knee_motor_{s}", crank_name if crank is not None else f"ankle_motor_{s}"],
                     [f"knee_pitch_{s}", f"ankle_pitch_{s}"],
                     ([f"ankle_pitch_{s}", fnames.coupler] if five_loop else [f"ankle_pitch_{s}"]) if closed else [],
                     equalities, "m" if metric else "rad",
                     {"l1_shank_m": fb.l1, "l2_foot_lever_m": fb.l2, "l3_coupler_m": fb.l3, "l4_crank_m": fb.l4,
                      "ground_m": list(fb.ground), "branch": fb.branch, "representation": o.five_bar,
                      "nominal_jacobian": fb.jacobian(0.0, 0.0).tolist(), "polycoef": a5.tolist(),
                      "poly_fit_max_error_rad": fit5_max, "poly_fit_rms_error_rad": fit5_rms})

    def _ankle_four_bar(self, s: str, thigh: mujoco.MjsBody, crank: mujoco.MjsBody | None) -> None:
        """The four-bar on the thigh from the ankle motor to the crank (eqs. 5-8), or, open, the
        motor's ideal transmission (to the crank, or through the five-bar's too to knee and ankle)."""
        p, o = self.p, self.o
        closed = o.closed("four_bar")
        crank_name = f"ankle_crank_{s}"
        rho4 = self.kin.four_bar_ratio_nominal           # motor = rho4 * crank (ρ_4 = θ̇_in / θ̇_out)
        fourb = self.kin.four_bar
        rnames = four_bar.FourBarNames(motor=f"ankle_motor_{s}", output=crank_name,
                                       coupler=f"ankle_4bar_coupler_{s}", coupler_tip_site=f"ankle_4bar_coupler_tip_{s}",
                                       rocker_tip_site=f"ankle_4bar_rocker_tip_{s}", equality=f"four_bar_{s}")
        motor = f"ankle_motor_{s}"
        if closed:
            lever = self.levers["four_bar"] if o.four_bar in ("loop", "rod") else self.levers["four_bar_poly"]
            placement = self.kin.four_bar_placement
            dampratio = 1.0 if o.four_bar == "loop" else LIGHT_DEADBAND_DAMPRATIO
            four_bar.add_closed(self.spec, fourb, rnames, placement, thigh, crank, p.bear.joint,
                                self.softness("four_bar", lever, rnames.equality, dampratio), o.four_bar)
            self._four_bar_visuals(s, placement)
            self.transmissions[motor] = ("joint", motor)
        elif o.closed("five_bar"):
            tendon = f"{motor}_transmission"
            mjcf.add_fixed_tendon(self.spec, tendon, {crank_name: rho4}, p.bear.joint)
            self.transmissions[motor] = ("tendon", tendon)
        else:
            g_five = self.kin.five_bar.linear_inverse()[1]  # crank = g . (knee, ankle), nominal Jacobian
            tendon = f"{motor}_transmission"
            mjcf.add_fixed_tendon(self.spec, tendon, {f"knee_pitch_{s}": rho4 * g_five[0],
                                                      f"ankle_pitch_{s}": rho4 * g_five[1]}, p.bear.joint)
            self.transmissions[motor] = ("tendon", tendon)
        a, fit_max, fit_rms = fourb.fit_polynomial(inverse=True)
        passive4 = ([crank_name, rnames.coupler] if o.four_bar == "loop" else [crank_name]) if closed else []
        self._record("four_bar", s, closed, [motor], [crank_name if crank is not None else f"ankle_pitch_{s}"],
                     passive4, [rnames.equality] if closed else [],
                     "m" if o.four_bar in ("loop", "rod") else "rad of motor",
                     {"crank_m": fourb.crank_m, "coupler_m": fourb.coupler_m, "rocker_m": fourb.rocker_m,
                      "ground_m": fourb.ground_m, "representation": o.four_bar, "grashof": fourb.grashof_class(),
                      "ratio_nominal": rho4, "motor_range_rad": list(fourb.motor_range()),
                      "polycoef": a.tolist(), "poly_fit_max_error_rad": fit_max, "poly_fit_rms_error_rad": fit_rms})

    def _rebalance_masses(self, s: str) -> None:
        """Take the mechanism links' mass out of the body that carries them: every variant weighs the same."""
        carriers = {f"hip_yaw_{s}": [f"hip_motor1_{s}", f"hip_motor2_{s}"],
                    f"hip_roll_{s}": [f"ankle_crank_{s}", f"ankle_motor_{s}", f"ankle_4bar_coupler_{s}",
                                      f"ankle_5bar_coupler_{s}"]}
        for carrier, links in carriers.items():
            body = self.spec.body(carrier)
            for link in links:
                extra = self.spec.body(link)
                if extra is not None:
                    body.mass -= extra.mass

    def _four_bar_visuals(self, s: str, placement: four_bar.FourBarPlacement) -> None:
        pts = {k: placement.to_body(self.kin.four_bar, v) for k, v in four_bar.nominal_points(self.kin.four_bar).items()}
        rotor = self.spec.body(f"ankle_motor_{s}")
        _capsule(rotor, (0, 0, 0), pts["B"] - pts["A"], 0.006, rgba=(0.2, 0.6, 0.9, 1))
        coupler = self.spec.body(f"ankle_4bar_coupler_{s}")
        if coupler is not None:
            _capsule(coupler, (0, 0, 0), pts["C"] - pts["B"], 0.004, rgba=(0.2, 0.6, 0.9, 1))
        crank = self.spec.body(f"ankle_crank_{s}")
        _capsule(crank, (0, 0, 0), pts["C"] - pts["D"], 0.006, rgba=(0.2, 0.6, 0.9, 1))

    def _record(self, kind, side, closed, actuators, outputs, passive, equalities, unit, parameters) -> None:
        # constraint units per radian of output: metres (point constraints), motor radians (inverted poly)
        lever = {"m": self.levers.get(kind), "rad of motor": self.levers["four_bar_poly"]}.get(unit) or 1.0
        deadband = np.deg2rad(self.deadband_deg(kind)) * lever if closed else 0.0
        parameters = dict(parameters, backlash_deg=self.deadband_deg(kind) if closed else 0.0)
        self.mechanisms.append(MechanismInstance(kind, side, closed, actuators, outputs, passive, equalities,
                                                 float(deadband), unit, parameters))

    # -- arms
    def _arm(self, base: mujoco.MjsBody, s: str) -> None:
        p = self.p
        flip = -1.0 if s == "l" else 1.0
        dyn = p.dynamixel.joint
        sp = base.add_body(name=f"shoulder_pitch_{s}", pos=list(mirror(p.shoulder_pos, s)))
        _inertial(sp, p.shoulder_pitch, s)
        mjcf.add_hinge(sp, f"shoulder_pitch_{s}", (0, 1, 0), dyn, p.shoulder_pitch_range)
        # At q = 0 the arm points sideways; shoulder roll +1.4 rad (the poses) brings it down.
        sr = sp.add_body(name=f"shoulder_roll_{s}")
        _inertial(sr, p.upper_arm, s)
        mjcf.add_hinge(sr, f"shoulder_roll_{s}", (flip, 0, 0), dyn, p.shoulder_roll_range)
        elbow_pos = mirror((0.0, -p.upper_arm_len, 0.0), s)
        _capsule(sr, (0, 0, 0), elbow_pos, 0.018)
        _add_geom(sr, mujoco.mjtGeom.mjGEOM_CAPSULE, [0.016], fromto=list(0.3 * elbow_pos) + list(0.8 * elbow_pos),
                  name=f"upper_arm_collision_{s}", **_LINK)
        fa = sr.add_body(name=f"elbow_pitch_{s}", pos=list(elbow_pos))
        _inertial(fa, p.forearm, s)
        mjcf.add_hinge(fa, f"elbow_pitch_{s}", (0, 0, -flip), dyn, p.elbow_range)
        hand = mirror((0.0, -p.forearm_len, 0.0), s)
        _capsule(fa, (0, 0, 0), hand, 0.016)
        for m in ARM_MOTORS:
            self.transmissions[f"{m}_{s}"] = ("joint", f"{m}_{s}")

    # -- actuators and sensors
    def _actuators_and_sensors(self) -> None:
        spec, p = self.spec, self.p
        ranges = self._motor_ranges()
        for name in ACTUATORS:
            kind, target = self.transmissions[name]
            servo = p.dynamixel if name.split("_")[0] in ("shoulder", "elbow") else p.bear
            act = spec.add_actuator(name=name, target=target)
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT if kind == "joint" else mujoco.mjtTrn.mjTRN_TENDON
            act.set_to_position(kp=servo.kp, kv=servo.kv)
            act.ctrlrange = list(ranges[name])
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-servo.force_limit, servo.force_limit]
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        S = mujoco.mjtSensor
        O = mujoco.mjtObj
        def sensor(name, stype, objtype, objname):
            spec.add_sensor(name=name, type=stype, objtype=objtype, objname=objname)
        sensor("imu_gyro", S.mjSENS_GYRO, O.mjOBJ_SITE, "imu")
        sensor("imu_acc", S.mjSENS_ACCELEROMETER, O.mjOBJ_SITE, "imu")
        sensor("imu_quat", S.mjSENS_FRAMEQUAT, O.mjOBJ_SITE, "imu")
        sensor("imu_linvel", S.mjSENS_VELOCIMETER, O.mjOBJ_SITE, "imu")  # privileged (critic)
        sensor("base_pos", S.mjSENS_FRAMEPOS, O.mjOBJ_SITE, "imu")
        sensor("base_linvel", S.mjSENS_FRAMELINVEL, O.mjOBJ_SITE, "imu")
        sensor("base_angvel", S.mjSENS_FRAMEANGVEL, O.mjOBJ_SITE, "imu")
        # angular acceleration (world frame): with the gyro it gives what an IMU displaced from the
        # site would read, a_r = a + alpha x r + omega x (omega x r) (env: IMU displacement)
        sensor("imu_angacc", S.mjSENS_FRAMEANGACC, O.mjOBJ_SITE, "imu")
        # whole-robot centre of mass and its velocity (the balance reward of the first stages)
        sensor("com_pos", S.mjSENS_SUBTREECOM, O.mjOBJ_BODY, "base_link")
        sensor("com_linvel", S.mjSENS_SUBTREELINVEL, O.mjOBJ_BODY, "base_link")
        for name in ACTUATORS:
            sensor(f"{name}_pos", S.mjSENS_ACTUATORPOS, O.mjOBJ_ACTUATOR, name)
            sensor(f"{name}_vel", S.mjSENS_ACTUATORVEL, O.mjOBJ_ACTUATOR, name)
            sensor(f"{name}_frc", S.mjSENS_ACTUATORFRC, O.mjOBJ_ACTUATOR, name)
        for s in SIDES:
            sensor(f"foot_touch_{s}", S.mjSENS_TOUCH, O.mjOBJ_SITE, f"foot_touch_{s}")
            sensor(f"foot_pos_{s}", S.mjSENS_FRAMEPOS, O.mjOBJ_SITE, f"foot_{s}")
            sensor(f"foot_linvel_{s}", S.mjSENS_FRAMELINVEL, O.mjOBJ_SITE, f"foot_{s}")
            sensor(f"foot_angvel_{s}", S.mjSENS_FRAMEANGVEL, O.mjOBJ_SITE, f"foot_{s}")

    def _motor_ranges(self) -> dict[str, tuple[float, float]]:
        p, kin = self.p, self.kin
        corners = np.array([[r, q] for r in p.hip_roll_range for q in p.hip_pitch_range])
        motors = differential.inverse(p.differential, corners)
        four = kin.four_bar.motor_range()
        ranges = {}
        for s in SIDES:
            ranges[f"hip_yaw_{s}"] = p.hip_yaw_range
            ranges[f"hip_motor1_{s}"] = (float(motors[:, 0].min()), float(motors[:, 0].max()))
            ranges[f"hip_motor2_{s}"] = (float(motors[:, 1].min()), float(motors[:, 1].max()))
            ranges[f"knee_motor_{s}"] = p.knee_range
            ranges[f"ankle_motor_{s}"] = four
            ranges[f"shoulder_pitch_{s}"] = p.shoulder_pitch_range
            ranges[f"shoulder_roll_{s}"] = p.shoulder_roll_range
            ranges[f"elbow_pitch_{s}"] = p.elbow_range
        return ranges

    # -- keyframes
    def _pose(self, model: mujoco.MjModel, pose: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """Output-space pose -> (qpos, ctrl) with every passive joint solved by the mechanisms."""
        qpos = model.qpos0.copy()
        values: dict[str, float] = {}
        for s in SIDES:
            out = {k: pose.get(k, 0.0) for k in ("hip_yaw", "hip_roll", "hip_pitch", "knee_pitch", "ankle_pitch")}
            five_map = (self.o.five_bar if self.o.five_bar == "poly" else "exact") if self.o.closed("five_bar") else "ideal"
            four_map = self.o.four_bar if self.o.closed("four_bar") else "exact"
            motors = self.kin.motors_from_outputs(out["hip_roll"], out["hip_pitch"], out["knee_pitch"],
                                                  out["ankle_pitch"], five_map, four_map)
            passive = self.kin.passive_angles(out["knee_pitch"], motors["ankle_crank"], motors["ankle_motor"])
            for k, v in {**out, **motors, **passive}.items():
                values[f"{k}_{s}"] = v
            for k in ARM_MOTORS:
                values[f"{k}_{s}"] = pose.get(k, 0.0)
        for j in range(model.njnt):
            name = model.joint(j).name
            if name in values:
                qpos[model.jnt_qposadr[j]] = values[name]
        data = mujoco.MjData(model)
        data.qpos[:] = qpos
        # Motor targets = the actuators' lengths (motor angles) at this pose.
        mujoco.mj_forward(model, data)
        ctrl = data.actuator_length.copy()
        if not self.o.fixed_base:
            sole = min(data.site(f"foot_{s}").xpos[2] for s in SIDES)
            ground = self.o.terrain_max_height_m if self.o.terrain == "rough" else 0.0
            qpos[2] += ground - sole
        return qpos, ctrl

    def _keyframes(self, model: mujoco.MjModel) -> np.ndarray:
        q_nom = None
        for key in ("home", "home_st"):
            qpos, ctrl = self._pose(model, dict(getattr(self.p, key)))
            self.spec.add_key(name=key, qpos=qpos.tolist(), ctrl=ctrl.tolist())
            if key == "home":
                q_nom = ctrl
        return q_nom


def _rough_terrain(nrow: int, ncol: int, seed: int) -> np.ndarray:
    """Smooth random bumps in [0, 1] (scaled by the hfield's height): uniform noise, low-passed."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    h = gaussian_filter(rng.uniform(size=(nrow, ncol)), sigma=2.0)
    h -= h.min()
    return h / max(h.max(), 1e-9)


def build(options: BuildOptions | None = None, params: BruceParams = OG_BRUCE) -> BruceModel:
    """Build and compile BRUCE (``options`` default: all mechanisms closed, no backlash, flat floor)."""
    options = options or BuildOptions()
    if not options.joint_friction:
        params = dataclasses.replace(params, bear=dataclasses.replace(
            params.bear, joint=dataclasses.replace(params.bear.joint, frictionloss=0.0)))
    return _Builder(params, options).build()
