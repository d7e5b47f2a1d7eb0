"""BRUCE locomotion in actuator space (§IV): one environment over every physics engine.

``reset(key) -> EnvState`` and ``step(state, action) -> EnvState`` are pure functions of one
environment; vmap them for a batch (the MuJoCo C engine then steps the whole batch in one call).
Everything is read from sensors, looked up by name once at construction.

Episodes start at rest in the standing keyframe (every closed chain satisfied); the variety
between episodes comes from the randomisation, the delays and the kicks.

Per control step (20 ms): action -> motor targets (``q_nom + scale * a``, or a residual; plus the
gait reference of ``gait_reference.py`` where ``gait_reference``) -> action
delay (ring buffer, Uniform{0,1,2} steps per episode) -> Butterworth low-pass -> deadband -> physics
(``substeps`` steps) -> kicks (``kicks.py``) -> observation (IMU yaw rate or all three rates, projected gravity
of the Madgwick filter's orientation (``imu_estimate``), command, the gait clock where ``gait_clock``,
``q - q_nom``, last action; uniform noise,
Butterworth, deadband and a delay interpolated between control steps on the sensor part; history
H) -> reward terms (``rewards.py``, scaled by the config) -> termination (a fall, ``termination.py``) -> reset of the
environments that ended or whose simulation diverged (counted in ``metrics["diverged"]``).

Beside the policy's observation, ``privileged`` is the critic's: the true base velocity, gravity,
joint velocities, contacts, gait phase and the episode's randomisation (asymmetric actor-critic).

Domain randomisation is drawn at every reset (Playground draws it once per run): mass scale of
every body, actuator Kp offset, base COM offset, foot contact offsets, the mechanisms' backlash
(one row of a table of constraint impedances built for a grid of deadbands) and constraint
stiffness (solref time constant) as per-environment model fields; the terrain (the height and
patch of the height field, through its body's position: bumps of height h rise through the flat
floor when the field is lowered by max - h); the action delay and the IMU tilt and displacement
(of the accelerometer, which the Madgwick filter's gravity follows); see ``config.Randomization``.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from bruce_rl.engines import ModelFields, PhysicsState, make_engine
from bruce_rl.env import filters, gait, gait_reference, kicks, latency, observation, randomization, rewards, termination
from bruce_rl.env.config import EnvConfig
from bruce_rl.model import ACTUATORS, BruceModel


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Randomized:
    """What one episode draws."""

    body_mass: jax.Array         # [nbody]
    kp: jax.Array                # [nu] position gain of every servo
    base_com: jax.Array          # [3]
    foot_pos: jax.Array          # [2, 3] foot contact geoms' positions
    action_delay: jax.Array      # int
    imu_tilt: jax.Array          # [3] small rotation vector of the IMU, rad
    eq_solref: jax.Array         # [neq, 2] constraint stiffness
    eq_solimp: jax.Array         # [neq, 5] backlash deadband
    backlash_deg: jax.Array      # the deadband that row stands for
    timeconst_scale: jax.Array   # solref time-constant scale
    terrain_pos: jax.Array       # [3] position of the height field's body (rough terrain only)
    imu_offset: jax.Array        # [3] IMU displacement from the base site, m
    # [] the observation noise's and delay's share of ``disturbances.obs_noise`` and
    # ``latency.obs_delay_std_s`` (1: the paper's; ``randomize``'s scale)
    noise_scale: jax.Array
    # The floor under the feet (evaluation surfaces; training keeps the model's floor): where
    # ``floor_custom``, the floor and the feet geoms take these contact parameters, so the
    # foot-floor contact has exactly them (MuJoCo takes the max of two frictions and mixes the rest).
    floor_friction: jax.Array    # [3] sliding, torsional, rolling
    floor_solref: jax.Array      # [2]
    floor_solimp: jax.Array      # [5]
    floor_custom: jax.Array      # bool
    # the environment pulls the gait trigger while a push allows steps (training only: a share
    # ``gait.trigger_teacher`` of the episodes)
    trigger_teacher: jax.Array   # bool


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class EnvState:
    physics: PhysicsState
    obs: jax.Array               # [H * frame size], newest frame first
    privileged: jax.Array        # [PRIVILEGED_SIZE] the critic's observation
    history: jax.Array           # [H, frame size]
    last_frame: jax.Array        # [frame size] undelayed reading of the previous step
    last_action: jax.Array       # [nu]
    last_target: jax.Array       # [nu] motor targets sent last step
    action_buffer: jax.Array     # [max_delay + 1, nu]
    action_filter: jax.Array     # [2, nu] Butterworth state
    obs_filter: jax.Array        # [2, frame size] Butterworth state of the observation
    command: jax.Array           # [3] vx, vy, yaw rate
    phase: jax.Array             # [2] gait phase of each foot, rad (gait.py)
    push_timer: jax.Array        # [] s the last large kick still allows stepping (gait.push_timer)
    step_order: jax.Array        # [] bool: stepping in place ordered (the command's gait part)
    stride: jax.Array            # [] amplitude of the gait reference in [0, 1] (0 without one)
    air_time: jax.Array          # [2]
    contact: jax.Array           # [2]
    randomized: Randomized
    step: jax.Array
    key: jax.Array
    reward: jax.Array
    done: jax.Array
    truncated: jax.Array         # the episode hit its time limit (bootstrap, do not terminate)
    metrics: dict
    # [4] wxyz: the Madgwick filter's orientation of the IMU = this x the true one (a world-frame
    # rotation; about the vertical alone while the filter's gravity is exact): ``imu_estimate``
    attitude_error: jax.Array
    # [] every kick's speed relative to the stage's (1 = as configured): a push curriculum sets it
    # between training iterations, or each environment's own (``Disturbances.kick_level_up``) moves
    # it with every kick and fall; a new episode keeps it
    kick_scale: jax.Array
    # [3] vx, vy, yaw rate the tracking terms compare: the base's, low-passed over
    # ``reward_shape.tracking_filter_s`` (0: as measured); 0 at rest at an episode's start
    tracked: jax.Array
    # [] the propelling assistant's share of ``assist_gain`` (1 = as configured): an assist
    # curriculum lowers it between training iterations; a new episode keeps it
    assist_scale: jax.Array
    # [] where the command ranges stand between ``commands.start_*`` (0) and the configured ranges
    # (1, the paper's): a command curriculum sets it between training iterations; a new episode keeps it
    command_scale: jax.Array
    # [] s the policy's own gait still runs (``gait.trigger_timer``; 0 without a gait trigger)
    trigger_timer: jax.Array
    # [] how far each new episode's robot and sensor noise are drawn from the nominal robot towards
    # the configured randomisation (1, the paper's; ``randomize``): a randomisation curriculum sets
    # it between training iterations; a new episode keeps it
    randomization_scale: jax.Array


class _StartBank(NamedTuple):
    """``EnvConfig.start_states`` on the device: ``[N, .]`` states and their sensor readings."""

    qpos: jax.Array
    qvel: jax.Array
    ctrl: jax.Array
    since_push_s: jax.Array
    sensordata: jax.Array


class LocomotionEnv:
    @classmethod
    def from_config(cls, config: EnvConfig = EnvConfig(), engine: str = "mujoco") -> "LocomotionEnv":
        """The environment of ``config`` on ``engine``, with the robot its ``model`` section and
        ``terrain`` describe: the one way every command builds an environment. The environment is
        immutable, so the process keeps the last few built and hands each caller of the same
        configuration the same one, with the functions it has already compiled (``batched``)."""
        key = (config, engine)
        if key in _ENVS:
            _ENVS.move_to_end(key)
        else:
            _ENVS[key] = cls(robot(config), config, engine=engine)
            while len(_ENVS) > _ENVS_KEPT:
                _ENVS.popitem(last=False)
        return _ENVS[key]

    def __init__(self, bm: BruceModel, config: EnvConfig = EnvConfig(), engine: str = "mujoco"):
        self.bm, self.cfg = bm, config
        self.layout = observation.Layout(config.gyro, config.gait_clock, config.clock_command)
        self.sensor_mask = self.layout.sensor_mask
        m = self.model = bm.model
        if not np.isclose(config.control_dt_s, config.substeps * m.opt.timestep):
            raise ValueError(f"control_dt_s {config.control_dt_s} must equal substeps x timestep "
                             f"({config.substeps} x {m.opt.timestep})")
        self.engine = make_engine(engine, m, config.substeps)
        built = (bm.options.mechanisms, bm.options.four_bar, bm.options.five_bar, bm.options.terrain)
        wanted = config.model.build_options(config.terrain)
        if built != (wanted.mechanisms, wanted.four_bar, wanted.five_bar, wanted.terrain):
            raise ValueError(f"the model was built as {bm.options.variant} (four-bar {bm.options.four_bar}, five-bar "
                             f"{bm.options.five_bar}, terrain {bm.options.terrain}) but the configuration asks for "
                             f"{wanted.variant} (four-bar {wanted.four_bar}, five-bar {wanted.five_bar}, terrain "
                             f"{wanted.terrain}): build the environment with LocomotionEnv.from_config")
        key = m.key("home").id
        self.q_nom = jnp.asarray(bm.q_nom, jnp.float32)
        self.qpos0 = jnp.asarray(m.key_qpos[key], jnp.float32)
        self.nu = m.nu
        lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
        self.ctrl_lo, self.ctrl_hi = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
        # Sensor slices by name (never by index).
        self._sens = {m.sensor(i).name: (int(m.sensor_adr[i]), int(m.sensor_dim[i])) for i in range(m.nsensor)}
        # each actuator's scalar reading, by name, as one gather (a stack of 16 slices made the
        # step's program, and its compile, longer)
        self._act_pos, self._act_frc, self._act_vel = (
            np.array([self._sens[f"{a}_{kind}"][0] for a in ACTUATORS]) for kind in ("pos", "frc", "vel"))
        self.body_mass0 = jnp.asarray(m.body_mass, jnp.float32)
        self.kp0 = jnp.asarray(m.actuator_gainprm[:, 0], jnp.float32)
        self.base_id = m.body("base_link").id
        free = m.joint("floating_base")
        self.base_qadr, self.base_dadr = int(free.qposadr[0]), int(free.dofadr[0])
        self.base_com0 = jnp.asarray(m.body_ipos[self.base_id], jnp.float32)
        self.foot_geoms = [m.geom(f"foot_{s}").id for s in "rl"]
        self.floor_geom = m.geom("floor").id
        self.foot_pos0 = jnp.asarray(m.geom_pos[self.foot_geoms], jnp.float32)
        self.fields0 = ModelFields.nominal(m)
        self._backlash_table(bm)
        self.reference = (gait_reference.for_clock(config.reward_shape.gait_frequency_hz, ACTUATORS)
                          if config.gait_reference else None)
        # Every episode starts at rest in the standing keyframe, whose constraints all hold: its
        # sensor readings are computed once here, so a reset needs no call into the engine (which
        # would cost a forward pass of every environment at every control step).
        data = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, data, key)
        mujoco.mj_forward(m, data)
        self.sensordata0 = jnp.asarray(data.sensordata, jnp.float32)
        # each foot's standing place relative to the CoM, in the IMU's heading frame: the
        # foot_placement term's targets are the capture point plus these (rewards.placement_targets)
        sd0 = self.sensordata0
        rel = jnp.stack([self.sensor(sd0, f"foot_pos_{s}")[:2] for s in "rl"]) - self.sensor(sd0, "com_pos")[:2]
        self.stance_offsets = rel @ rewards.heading_rotation(observation.heading(self.sensor(sd0, "imu_quat")))
        self.action_lpf = filters.Butterworth.design(config.filters.action_cutoff_hz, 1.0 / config.control_dt_s)
        self.obs_lpf = filters.Butterworth.design(config.filters.obs_cutoff_hz, 1.0 / config.control_dt_s)
        self._terrain(bm, data)
        self.start_bank = self._start_bank(data) if config.start_state_probability > 0 else None

    def _start_bank(self, data: mujoco.MjData) -> "_StartBank":
        """``start_states``' states with their sensor readings (one forward pass each, here)."""
        from bruce_rl.files import UserError

        path = self.cfg.start_states
        try:
            z = np.load(path)
            qpos, qvel, ctrl, since = (np.asarray(z[k], np.float64) for k in ("qpos", "qvel", "ctrl", "since_push_s"))
        except (OSError, KeyError, ValueError) as e:
            raise UserError(f"start_states {path!r} is not a recovery-states file ({e}): write one with "
                            f"bruce-rl recovery-starts --out {path or 'FILE.npz'}") from None
        m = self.model
        if qpos.ndim != 2 or qpos.shape[1] != m.nq or qvel.shape != (len(qpos), m.nv) or ctrl.shape != (len(qpos), m.nu) \
                or since.shape != (len(qpos),) or len(qpos) == 0:
            raise UserError(f"start_states {path!r} holds states of another model (qpos {qpos.shape}, qvel "
                            f"{qvel.shape}, ctrl {ctrl.shape}; this model has nq {m.nq}, nv {m.nv}, nu {m.nu}): "
                            f"write it again with bruce-rl recovery-starts for this model")
        sensordata = np.empty((len(qpos), m.nsensordata))
        for i in range(len(qpos)):
            data.qpos[:], data.qvel[:], data.ctrl[:] = qpos[i], qvel[i], ctrl[i]
            mujoco.mj_forward(m, data)
            sensordata[i] = data.sensordata
        f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
        return _StartBank(f32(qpos), f32(qvel), f32(ctrl), f32(since), f32(sensordata))

    def _terrain(self, bm: BruceModel, data: mujoco.MjData) -> None:
        """Height field and foot sample points for the per-episode terrain (rough models only)."""
        m = self.model
        self.rough = self.cfg.terrain == "rough"
        self.terrain_body = m.body("terrain").id if self.rough else -1
        self.terrain_pos0 = jnp.asarray(m.body_pos[self.terrain_body] if self.rough else np.zeros(3), jnp.float32)
        if not self.rough:
            return
        h = m.hfield("terrain").id
        nrow, ncol, adr = int(m.hfield_nrow[h]), int(m.hfield_ncol[h]), int(m.hfield_adr[h])
        self.hfield_size = np.asarray(m.hfield_size[h])            # half x, half y, height, base
        self.hfield_heights = jnp.asarray(m.hfield_data[adr:adr + nrow * ncol].reshape(nrow, ncol)
                                          * self.hfield_size[2], jnp.float32)
        # Three points along each foot's sole (capsule ends and centre) in the keyframe.
        points = []
        for g in self.foot_geoms:
            axis = data.geom_xmat[g].reshape(3, 3)[:, 2] * m.geom_size[g][1]
            points += [data.geom_xpos[g] - axis, data.geom_xpos[g], data.geom_xpos[g] + axis]
        self.sole_points = jnp.asarray(np.array(points)[:, :2], jnp.float32)
        self.sole_clearance = float(min(data.geom_xpos[g][2] for g in self.foot_geoms) - m.geom_size[self.foot_geoms[0]][0])

    def terrain_height(self, terrain_pos, xy):
        """Height of the randomised terrain at world points ``xy [..., 2]``: the flat floor (z = 0)
        or the height field above it, bilinear between its grid points."""
        if not self.rough:
            return jnp.zeros(xy.shape[:-1])
        sx, sy = self.hfield_size[0], self.hfield_size[1]
        nrow, ncol = self.hfield_heights.shape
        # MuJoCo's height field: columns along x, rows along y, both from -size to +size.
        u = jnp.clip((xy[..., 0] - terrain_pos[0] + sx) / (2 * sx) * (ncol - 1), 0, ncol - 1.001)
        v = jnp.clip((xy[..., 1] - terrain_pos[1] + sy) / (2 * sy) * (nrow - 1), 0, nrow - 1.001)
        c0, r0 = jnp.floor(u).astype(jnp.int32), jnp.floor(v).astype(jnp.int32)
        fu, fv = u - c0, v - r0
        H = self.hfield_heights
        z = ((1 - fu) * (1 - fv) * H[r0, c0] + fu * (1 - fv) * H[r0, c0 + 1]
             + (1 - fu) * fv * H[r0 + 1, c0] + fu * fv * H[r0 + 1, c0 + 1])
        return jnp.maximum(z + terrain_pos[2], 0.0)

    def _backlash_table(self, bm: BruceModel, n: int = 11) -> None:
        """Constraint impedances for ``n`` backlash values across the configured range.

        The deadband -> solimp derivation (mechanisms/backlash.py) needs each constraint's inverse
        weight, so it runs on the host, once per model and range: the same robot is built for
        every grid value and an episode draws one row of the table.
        """
        lo, hi = self.cfg.randomization.backlash_deg
        self.backlash_grid = np.linspace(lo, hi, n)
        solimp, solref = _constraint_table(bm.options, bm.params, float(lo), float(hi), n)
        self.solimp_table = jnp.asarray(solimp, jnp.float32)
        self.solref_table = jnp.asarray(solref, jnp.float32)  # a deadband's damping ratio is its own

    # ------------------------------------------------------------------ sensors
    def sensor(self, sensordata, name: str):
        """The reading of the model's sensor ``name`` in one simulation's ``sensordata``."""
        adr, dim = self._sens[name]
        return sensordata[adr:adr + dim]

    def _motor_positions(self, sensordata):
        return sensordata[self._act_pos]

    def _motor_velocities(self, sensordata):
        return sensordata[self._act_vel]

    def _motor_forces(self, sensordata):
        return sensordata[self._act_frc]

    # ------------------------------------------------------------------ randomisation
    def randomize(self, key, scale=1.0) -> Randomized:
        """A robot drawn from the configured randomisation (``config.Randomization``).

        ``scale`` < 1 (a randomisation curriculum; 1 is the paper's): every draw of the robot and of
        the IMU moves that share of the way from the nominal robot to its drawn value (masses, gains,
        CoM, foot contacts, IMU tilt and displacement, constraint stiffness), the backlash and the
        action delay are drawn from the lowest ``scale`` of their ranges, and the observation's noise
        and delay are ``scale`` x theirs. The terrain and the floors are drawn as configured."""
        r, lat, dist = self.cfg.randomization, self.cfg.latency, self.cfg.disturbances
        scale = jnp.asarray(scale, jnp.float32)

        def toward(nominal, drawn):   # exactly the draw at scale 1, so the paper's robots are unchanged
            return jnp.where(scale >= 1.0, drawn, nominal + scale * (drawn - nominal))

        k = jax.random.split(key, 11)
        mass, kp = randomization.masses_and_gains(r, self.body_mass0, self.kp0, _uniform(k[:2]), jnp)
        mass, kp = toward(self.body_mass0, mass), toward(self.kp0, kp)
        com = toward(self.base_com0, self.base_com0 + jax.random.uniform(k[2], (3,), minval=-r.com_offset_m,
                                                                         maxval=r.com_offset_m))
        span = jnp.asarray(r.foot_contact_offset_m)
        feet = toward(self.foot_pos0, self.foot_pos0 + jax.random.uniform(k[3], (2, 3), minval=-1.0, maxval=1.0) * span)
        delay = latency.sample_action_delay(k[4], lat.max_action_delay_steps, scale)
        tilt = toward(0.0, jax.random.uniform(k[5], (3,), minval=-1.0, maxval=1.0) * dist.imu_tilt_rad)
        imu_offset = toward(0.0, jax.random.uniform(k[8], (3,), minval=-1.0, maxval=1.0) * dist.imu_displacement_m)
        # the table's rows span the backlash range evenly: below scale 1, the first scale x (n - 1) + 1
        row = latency.lowest_share(k[6], self.solimp_table.shape[0] - 1, scale)
        lo_tc = r.constraint_timeconst_scale[0]
        tc = toward(lo_tc, jax.random.uniform(k[7], minval=lo_tc, maxval=r.constraint_timeconst_scale[1]))
        solref = self.solref_table[row].at[:, 0].multiply(tc)
        terrain = self.terrain_pos0
        if self.rough:
            top = float(self.hfield_size[2])
            height = jnp.minimum(jax.random.uniform(k[9], minval=r.terrain_height_m[0], maxval=r.terrain_height_m[1]), top)
            shift = jax.random.uniform(k[10], (2,), minval=-r.terrain_shift_m, maxval=r.terrain_shift_m)
            terrain = jnp.concatenate([shift, (height - top)[None]])
        # its own stream (fold_in), so the draws above stay those of the paper's randomisation
        floor = self._random_floor(jax.random.fold_in(key, 11)) if r.floor_probability > 0 else self._model_floor()
        teacher = jax.random.uniform(jax.random.fold_in(key, 12)) < self.cfg.gait.trigger_teacher
        return Randomized(mass, kp, com, feet, delay, tilt, solref,
                          self.solimp_table[row], jnp.asarray(self.backlash_grid, jnp.float32)[row], tc, terrain,
                          imu_offset, scale, *floor, teacher)

    def _random_floor(self, key):
        """A foot-floor contact drawn from ``Randomization.floor_*`` in a share ``floor_probability``
        of the episodes (the model's floor in the others)."""
        r = self.cfg.randomization
        k = jax.random.split(key, 8)
        u = _uniform(k[:7])
        friction = jnp.stack([u(*r.floor_friction), u(*r.floor_torsional), u(*r.floor_rolling)])
        solref = jnp.stack([u(*r.floor_timeconst_s), u(*r.floor_dampratio)])
        solimp = jnp.stack([u(*r.floor_d0), jnp.asarray(0.95), u(*r.floor_width_m), jnp.asarray(0.5), jnp.asarray(2.0)])
        custom = jax.random.uniform(k[7]) < r.floor_probability
        return friction, solref, solimp, custom

    def _model_floor(self):
        """The model's own floor contact parameters (not applied: ``floor_custom`` false)."""
        g = self.floor_geom
        f = self.fields0
        return f.geom_friction[g], f.geom_solref[g], f.geom_solimp[g], jnp.zeros((), bool)

    def nominal_randomization(self) -> Randomized:
        """The nominal robot: the model as built (its backlash, masses, gains), no IMU tilt or
        displacement, the model's floor, and an action delay of one control step (20 ms, the middle
        of training's Uniform{0,1,2}; ASSUMED for the hardware)."""
        delay = min(1, self.cfg.latency.max_action_delay_steps)
        backlash = self.bm.options.backlash_deg
        f = self.fields0
        return Randomized(self.body_mass0, self.kp0, self.base_com0, self.foot_pos0, jnp.asarray(delay, jnp.int32),
                          jnp.zeros(3), f.eq_solref, f.eq_solimp,
                          jnp.asarray(float(np.mean(list(backlash.values()))) if backlash else 0.0, jnp.float32),
                          jnp.asarray(1.0), self.terrain_pos0, jnp.zeros(3), jnp.asarray(1.0), *self._model_floor(),
                          jnp.zeros((), bool))

    @staticmethod
    def with_floor(rnd: Randomized, friction, solref, solimp) -> Randomized:
        """``rnd`` on another floor: the foot-floor contact gets these parameters."""
        f32 = jnp.float32
        return dataclasses.replace(rnd, floor_friction=jnp.asarray(friction, f32), floor_solref=jnp.asarray(solref, f32),
                                   floor_solimp=jnp.asarray(solimp, f32), floor_custom=jnp.ones((), bool))

    def _sample_command(self, key, scale=1.0):
        c = self.cfg.commands
        k1, k2 = jax.random.split(key)
        lo, hi = (jnp.stack([jnp.asarray(b, jnp.float32) for b in bounds]) for bounds in c.ranges(scale))
        cmd = jax.random.uniform(k1, (3,), minval=lo, maxval=hi)
        return jnp.where(jax.random.uniform(k2) < c.zero_probability, 0.0, cmd)

    def _sample_order(self, key, command):
        """Stepping in place ordered: a share ``commands.step_probability`` of the zero commands."""
        zero = jnp.all(command == 0.0)
        return zero & (jax.random.uniform(key) < self.cfg.commands.step_probability)

    # ------------------------------------------------------------------ observation
    def imu(self, sensordata, rnd: Randomized):
        """Gyro, accelerometer and true orientation of the tilted, displaced IMU.

        The IMU frame is the base site's turned by the tilt; the accelerometer sits ``imu_offset``
        (site frame) from the site: ``a_r = a + alpha x r + omega x (omega x r)`` (rigid body),
        which reaches the policy through the filter's gravity (``imu_estimate``).
        """
        site_quat = self.sensor(sensordata, "imu_quat")
        omega = self.sensor(sensordata, "imu_gyro")                                   # site frame
        alpha = _quat_rotate(_quat_conj(site_quat), self.sensor(sensordata, "imu_angacc"))  # world -> site
        r = rnd.imu_offset
        acc = self.sensor(sensordata, "imu_acc") + jnp.cross(alpha, r) + jnp.cross(omega, jnp.cross(omega, r))
        tilt = _rotvec_to_quat(rnd.imu_tilt)
        quat = _quat_mul(site_quat, tilt)
        to_imu = _quat_conj(tilt)
        return _quat_rotate(to_imu, omega), _quat_rotate(to_imu, acc), quat

    def imu_estimate(self, sensordata, rnd: Randomized, attitude_error):
        """``(orientation, attitude_error)``: the Madgwick filter's estimate of the IMU's orientation
        (wxyz) after this control step, and the error carried to the next.

        The robot runs ``env/madgwick.py`` at 500 Hz (§IV-B): the gyro's rotation plus a step of
        ``beta dt`` towards the orientation whose gravity matches the accelerometer's, so what an
        accelerating, displaced accelerometer adds to gravity pulls the estimate along. Here the
        sensors exist once per control step, so the gyro's part is exact (the estimate is carried
        as its error to the true orientation, which the rotation leaves alone) and the
        accelerometer's is the filter's step for each of the control step's ``substeps`` IMU
        samples (one per physics step, 500 Hz), all with this step's reading. ``gravity_estimate
        ="exact"``: the true orientation.
        """
        _, acc, quat = self.imu(sensordata, rnd)
        if self.cfg.gravity_estimate == "exact":
            return quat, attitude_error
        q = _quat_mul(attitude_error, quat)
        beta, dt = self.cfg.madgwick_beta, self.model.opt.timestep
        # a loop, not unrolled: ten copies of the correction made the step compile 1.9 s longer
        q = jax.lax.fori_loop(0, self.cfg.substeps, lambda _, q: observation.madgwick_correct(q, acc, beta, dt), q)
        return q, _quat_mul(q, _quat_conj(quat))

    def imu_estimate_reset(self, sensordata, rnd: Randomized):
        """The error at an episode's start: the filter starts at rest, from gravity (zero yaw, as
        ``env.madgwick.Madgwick.reset``). The reading of an IMU at rest, not the keyframe's
        accelerometer: the keyframe is not at rest (its accelerometer reads 5.9 m/s^2 at 1.2 deg
        from gravity while the robot settles), the robot at its start is."""
        _, _, quat = self.imu(sensordata, rnd)
        if self.cfg.gravity_estimate == "exact":
            return jnp.array([1.0, 0.0, 0.0, 0.0])
        up = -observation.projected_gravity(quat)      # specific force at rest, IMU frame
        return _quat_mul(observation.quat_from_gravity(up), _quat_conj(quat))

    def _frame(self, sensordata, rnd, command, last_action, key, clock, quat=None):
        """One noisy observation frame, its gait clock at the phase ``clock`` (``gait.shown``);
        ``quat``: the IMU orientation the projected gravity comes from (``imu_estimate``; default:
        the filter's at an episode's start)."""
        gyro, _, true_quat = self.imu(sensordata, rnd)
        if quat is None:
            quat = _quat_mul(self.imu_estimate_reset(sensordata, rnd), true_quat)
        f = self.layout.frame(gyro, quat, command, self._motor_positions(sensordata), self.q_nom, last_action,
                              phase=clock)
        n = self.cfg.disturbances.obs_noise
        noise = jax.random.uniform(key, f.shape, minval=-n, maxval=n) * rnd.noise_scale
        return f + noise * self.sensor_mask  # the command, clock and last action are exact

    def _filter_frame(self, filter_state, previous, raw):
        """Butterworth then deadband on the sensor part of a frame (config.Filters)."""
        filter_state, smooth = self.obs_lpf.step(filter_state, raw)
        smooth = filters.deadband(previous, smooth, self.cfg.filters.obs_deadband)
        mask = self.sensor_mask
        return filter_state, mask * smooth + (1 - mask) * raw

    def base_velocity(self, sensordata):
        """``[vx, vy, yaw rate]`` of the base as the tracking terms read it (IMU velocimeter and gyro);
        ``sensordata`` one robot's or ``[sensor, robot]``."""
        return jnp.concatenate([self.sensor(sensordata, "imu_linvel")[:2], self.sensor(sensordata, "imu_gyro")[2:]])

    def balance_state(self, sensordata):
        """``(com_xy, com_vel_xy, com_height, support_xy)``: the whole robot's CoM and its velocity
        (world frame), the CoM's height above the feet and the midpoint of the feet, from sensors."""
        com = self.sensor(sensordata, "com_pos")
        feet = jnp.stack([self.sensor(sensordata, f"foot_pos_{s}") for s in "rl"])
        return com[:2], self.sensor(sensordata, "com_linvel")[:2], com[2] - jnp.mean(feet[:, 2]), jnp.mean(feet[:, :2], axis=0)

    def _privileged(self, sd, rnd: Randomized, command, phase, contact, last_action, push_timer, step_order, tracked,
                    triggered):
        """The critic's observation: ground truth the policy cannot see (asymmetric actor-critic),
        its parts in the order and of the sizes of ``PRIVILEGED``."""
        parts = {
            "base_linvel": self.sensor(sd, "imu_linvel"), "base_angvel": self.sensor(sd, "imu_gyro"),
            "gravity": observation.projected_gravity(self.sensor(sd, "imu_quat")),
            "base_height": self.sensor(sd, "base_pos")[2:3],
            "q_minus_q_nom": self._motor_positions(sd) - self.q_nom, "qvel": self._motor_velocities(sd),
            "torque": 0.1 * self._motor_forces(sd), "contact": contact,
            "foot_z": jnp.stack([self.sensor(sd, f"foot_pos_{s}")[2] for s in "rl"]),
            "phase_sin": jnp.sin(phase), "phase_cos": jnp.cos(phase), "command": command, "last_action": last_action,
            "base_mass_scale": rnd.body_mass[self.base_id][None] / self.body_mass0[self.base_id],
            "kp_offset": rnd.kp / self.kp0 - 1.0, "base_com_offset": (rnd.base_com - self.base_com0) / 0.015,
            "action_delay": rnd.action_delay[None].astype(jnp.float32), "backlash_deg": rnd.backlash_deg[None],
            "timeconst_scale": rnd.timeconst_scale[None], "terrain_height": rnd.terrain_pos[2:3] * 50.0,
            # the clock's run without a command: stepping in place ordered, or the policy's trigger
            "gait": jnp.stack([push_timer / max(self.cfg.gait.push_hold_s, 1e-3),
                               (step_order | triggered).astype(jnp.float32)]),
            # the velocity the tracking terms compare with the command (low-passed where
            # reward_shape.tracking_filter_s > 0): without it the critic cannot know that reward
            "tracked_velocity": tracked,
        }
        built = [(name, v.shape) for name, v in parts.items()]
        if built != [(name, (n,)) for name, n in PRIVILEGED]:     # at trace time: the table is the layout
            raise AssertionError(f"the privileged parts {built} are not PRIVILEGED's {list(PRIVILEGED)}")
        return jnp.concatenate(list(parts.values()))

    # ------------------------------------------------------------------ reset
    def reset(self, key, command_scale=1.0, randomization_scale=1.0) -> EnvState:
        """A new episode: the randomisation and the command drawn from ``key`` (from the ranges at
        ``command_scale``, the robot at ``randomization_scale``; the episode keeps both)."""
        k_rnd, k_cmd, k_order, k_start = jax.random.split(key, 4)
        command = self._sample_command(k_cmd, command_scale)
        from_bank = None
        if self.start_bank is not None:
            k_start, k_use, k_pick = jax.random.split(k_start, 3)
            from_bank = (jax.random.uniform(k_use) < self.cfg.start_state_probability,
                         jax.random.randint(k_pick, (), 0, len(self.start_bank.since_push_s)))
        state = self.start(k_start, self.randomize(k_rnd, randomization_scale), command,
                           self._sample_order(k_order, command), from_bank)
        return dataclasses.replace(state, command_scale=jnp.asarray(command_scale, jnp.float32),
                                   randomization_scale=jnp.asarray(randomization_scale, jnp.float32))

    def start(self, key, rnd: Randomized, command, step_order=False, from_bank=None) -> EnvState:
        """A new episode of the robot ``rnd`` (``nominal_randomization``, ``with_floor``, or
        drawn) under ``command`` [vx, vy, yaw rate] (and ``step_order``: step in place): at rest in
        the standing keyframe, its observation, history, filters and privileged observation built
        from them. ``from_bank`` ``(use, i)`` (training's ``reset`` only): where ``use``, at
        ``start_states``' state ``i`` instead, the oracle's targets as the first action and the push
        allowance of a kick ``since_push_s`` ago."""
        cfg = self.cfg
        k_obs, k_next = jax.random.split(key)
        m = self.model
        qpos, qvel, sensordata = self.qpos0, jnp.zeros(m.nv), self.sensordata0
        target0, push_timer, contact = self.q_nom, jnp.zeros(()), jnp.ones(2)
        if from_bank is not None:
            use, i = from_bank
            b = self.start_bank
            qpos, qvel = jnp.where(use, b.qpos[i], qpos), jnp.where(use, b.qvel[i], qvel)
            sensordata = jnp.where(use, b.sensordata[i], sensordata)
            target0 = jnp.where(use, b.ctrl[i], target0)
            push_timer = jnp.where(use, jnp.maximum(cfg.gait.push_hold_s - b.since_push_s[i], 0.0), 0.0)
            touch = jnp.stack([self.sensor(b.sensordata[i], f"foot_touch_{s}")[0] > 1.0 for s in "rl"])
            contact = jnp.where(use, touch.astype(jnp.float32), contact)
        action0 = jnp.clip((target0 - self.q_nom) / cfg.action_scale, -1.0, 1.0) if from_bank is not None \
            else jnp.zeros(self.nu)
        if self.rough:
            # Stand on the highest point under the soles: the robot settles by a few mm at most
            # instead of starting inside a bump.
            lift = jnp.max(self.terrain_height(rnd.terrain_pos, self.sole_points)) - self.sole_clearance + 1e-3
            lift = jnp.maximum(lift, 0.0)
            adr = self._sens["base_pos"][0] + 2
            qpos, sensordata = qpos.at[self.base_qadr + 2].add(lift), sensordata.at[adr].add(lift)
        physics = PhysicsState(qpos, qvel, jnp.zeros(m.na), jnp.zeros(m.nv), jnp.zeros(()),
                               sensordata, jnp.zeros((), bool))
        command = jnp.asarray(command, jnp.float32)
        step_order = jnp.asarray(step_order, bool)
        false = jnp.zeros((), bool)
        phase = jnp.array([0.0, jnp.pi])
        ordered = gait.ordered(command, step_order, cfg.reward_shape.cmd_epsilon, jnp)
        attitude_error = self.imu_estimate_reset(physics.sensordata, rnd)
        quat = _quat_mul(attitude_error, self.imu(physics.sensordata, rnd)[2])
        frame = self._frame(physics.sensordata, rnd, command, action0, k_obs, gait.shown(phase[0], ordered, jnp), quat)
        history = jnp.broadcast_to(frame, (cfg.history, self.layout.size))
        metrics = {f"reward/{t}": jnp.zeros(()) for t in rewards.TERMS}
        metrics.update(diverged=jnp.zeros(()), episode_length=jnp.zeros(()), fell=jnp.zeros(()),
                       **{f"gait/{k}": jnp.zeros(()) for k in GAIT_METRICS}, **{"command/at_rest_tracking": jnp.ones(())})
        timer = jnp.zeros(())
        return EnvState(physics, history.reshape(-1),
                        self._privileged(physics.sensordata, rnd, command, phase, contact, action0, push_timer,
                                         step_order, jnp.zeros(3), false),
                        history, frame,
                        action0, target0, latency.action_buffer_init(action0, cfg.latency.max_action_delay_steps),
                        self.action_lpf.init(target0), self.obs_lpf.init(frame), command, phase, push_timer, step_order,
                        jnp.zeros(()), jnp.zeros(2),
                        contact, rnd, jnp.zeros((), jnp.int32), k_next, jnp.zeros(()), false, false, metrics,
                        attitude_error, jnp.ones(()), jnp.zeros(3), jnp.ones(()), jnp.ones(()), timer, jnp.ones(()))

    # ------------------------------------------------------------------ step
    def _stride(self, state: EnvState):
        """The gait reference's amplitude: towards 1 while the command moves, towards 0 when idle."""
        cfg = self.cfg
        if self.reference is None:
            return state.stride
        return gait_reference.next_stride(state.stride, state.command, cfg.reward_shape.cmd_epsilon,
                                          cfg.control_dt_s, cfg.gait_reference_ramp_s, xp=jnp)

    def _targets(self, state: EnvState, action, stride):
        cfg = self.cfg
        if cfg.action_space == "position":
            q = self.q_nom + cfg.action_scale * action
        elif cfg.action_space == "residual":
            q = self._motor_positions(state.physics.sensordata) + cfg.action_scale * action
        else:  # residual with respect to the previous reference
            q = state.last_target + cfg.action_scale * action
        if self.reference is not None:
            # at the phase the last observation's clock showed
            q = q + stride * self.reference.offsets(state.phase[0], xp=jnp)
        return jnp.clip(q, self.ctrl_lo, self.ctrl_hi)

    def model_fields(self, rnd: Randomized) -> ModelFields:
        """The model parameters of the robot ``rnd`` (what each step gives the engine; the MPC's
        randomised evaluation writes them into its own MjModel: ``engines.base.write_fields``)."""
        nominal = self.fields0
        feet = jnp.asarray(self.foot_geoms)
        geom_pos = nominal.geom_pos.at[feet].set(rnd.foot_pos)
        body_pos = nominal.body_pos.at[self.terrain_body].set(rnd.terrain_pos) if self.rough else nominal.body_pos
        contact = jnp.asarray([self.floor_geom, *self.foot_geoms])

        def floor(field, value):
            return jnp.where(rnd.floor_custom, field.at[contact].set(value), field)

        return ModelFields(rnd.body_mass, nominal.body_ipos.at[self.base_id].set(rnd.base_com), body_pos, rnd.kp,
                           geom_pos, floor(nominal.geom_friction, rnd.floor_friction),
                           floor(nominal.geom_solref, rnd.floor_solref), floor(nominal.geom_solimp, rnd.floor_solimp),
                           rnd.eq_solref, rnd.eq_solimp)

    def step(self, state: EnvState, action) -> EnvState:
        """One control step, stage by stage: ``_act`` (action -> delayed, filtered targets), the
        physics and ``_kick``, ``_observe`` (frame, filters, delay, history), ``_feet``,
        ``_terminate``, the rewards (``rewards.compute``), and ``_reset_done``."""
        cfg = self.cfg
        action = jnp.clip(action, -1.0, 1.0)
        # the gait trigger (gait.py) after the motors' entries; ``action`` is the motors' from here
        if self.gait_trigger:   # the episode's teacher (gait.trigger_teacher) pulls it while a push allows steps
            trigger = jnp.where(state.randomized.trigger_teacher, jnp.where(state.push_timer > 0, 1.0, -1.0), action[self.nu])
            trigger_timer = gait.trigger_timer(state.trigger_timer, trigger, cfg.gait, cfg.control_dt_s, jnp)
        else:
            trigger_timer = state.trigger_timer
        action = action[:self.nu]
        triggered = trigger_timer > 0
        key, k_kick, k_small, k_obs, k_delay, k_reset, k_cmd, k_order = jax.random.split(state.key, 8)
        step_count = state.step + 1
        act = self._act(state, action)
        physics = self.engine.step(state.physics, act.target, self.model_fields(state.randomized))
        physics, kicked = self._kick(physics, step_count, k_kick, k_small, state.kick_scale)
        kick_scale = self._kick_level(state.kick_scale, step_count)
        physics = self.assisted(physics, state.command, state.assist_scale)
        push_timer = gait.push_timer(state.push_timer, kicked, cfg.gait, cfg.control_dt_s, jnp)
        sd = physics.sensordata
        seen = self._observe(state, sd, action, k_obs, k_delay, triggered)
        feet = self._feet(state, sd)
        end = self._terminate(physics, step_count)
        tracked = rewards.low_pass(state.tracked, self.base_velocity(sd), cfg.control_dt_s,
                                   cfg.reward_shape.tracking_filter_s)
        scaled = rewards.compute(self._reward_inputs(state, sd, action, seen.phase, push_timer > 0, triggered, feet,
                                                     end.failed, step_count, tracked),
                                 cfg.reward_scales, cfg.reward_shape, cfg.episode_steps)
        reward = jnp.where(physics.diverged, 0.0, sum(scaled.values()) * cfg.control_dt_s)
        metrics = {f"reward/{k}": v for k, v in scaled.items()}
        metrics["diverged"] = state.metrics["diverged"] + physics.diverged.astype(jnp.float32)
        # set on the step an episode ends (zero otherwise), for episode statistics
        metrics["episode_length"] = jnp.where(end.done, step_count, 0).astype(jnp.float32)
        metrics["fell"] = (end.done & end.failed).astype(jnp.float32)
        metrics["gait/ordered"] = self._ordered(state).astype(jnp.float32)
        metrics["gait/pushed"] = (push_timer > 0).astype(jnp.float32)
        metrics["gait/triggered"] = triggered.astype(jnp.float32)
        # what the linear tracking term would pay a robot at rest under this command: the baseline
        # against which a command curriculum reads how much of the command the policy follows
        metrics["command/at_rest_tracking"] = rewards.tracking_lin_vel(state.command[:2], jnp.zeros(2),
                                                                       cfg.reward_shape.tracking_sigma)

        resample = jnp.mod(step_count, cfg.commands.resample_steps) == 0
        new_command = self._sample_command(k_cmd, state.command_scale)
        command = jnp.where(resample, new_command, state.command)
        step_order = jnp.where(resample, self._sample_order(k_order, new_command), state.step_order)
        new = EnvState(physics, seen.history.reshape(-1),
                       self._privileged(sd, state.randomized, command, seen.phase, feet.contact, action, push_timer,
                                        step_order, tracked, triggered), seen.history,
                       seen.frame_now, action, act.target, act.buffer, act.filter, seen.obs_filter, command, seen.phase,
                       push_timer, step_order, act.stride, feet.air_time * (1.0 - feet.contact), feet.contact, state.randomized, step_count,
                       key, reward, end.done, end.truncated, metrics, seen.attitude_error, kick_scale, tracked,
                       state.assist_scale, state.command_scale, trigger_timer, state.randomization_scale)
        return self._reset_done(new, k_reset)

    def _act(self, state: EnvState, action) -> "_Act":
        """The clipped action through the action delay (ring buffer) to motor targets (with the gait
        reference), then the Butterworth low-pass and the deadband."""
        buffer, delayed = latency.action_buffer_push(state.action_buffer, action, state.randomized.action_delay)
        stride = self._stride(state)
        filt, target = self.action_lpf.step(state.action_filter, self._targets(state, delayed, stride))
        target = filters.deadband(state.last_target, target, self.cfg.filters.action_deadband_rad)
        return _Act(buffer, filt, target, stride)

    def _kick(self, physics: PhysicsState, step, k_big, k_small, scale):
        """The stage's kicks that follow control step ``step`` (``kicks.py``), each kind from its
        key and ``scale`` times its drawn speed; and whether a large one came."""
        dv, big = jnp.zeros(2), jnp.zeros((), bool)
        for i, (kick, k) in enumerate(zip(kicks.kinds(self.cfg.disturbances), (k_big, k_small))):
            if kick.enabled:
                v = kicks.velocity(kick, _uniform(jax.random.split(k)), jnp)
                dv = dv + jnp.where(kicks.due(kick, step), v * scale, 0.0)
                if i == 0:
                    big = kicks.due(kick, step) & (scale > 0)
        qvel = physics.qvel.at[self.base_dadr:self.base_dadr + 2].add(dv)  # free joint's linear velocity, world frame
        return dataclasses.replace(physics, qvel=qvel), big

    def _kick_level(self, scale, step):
        """The push curriculum per environment (``Disturbances.kick_level_up``): a large kick due
        after control step ``step`` finds the robot up since the last one, so its level rises."""
        d = self.cfg.disturbances
        if not d.kick_levels:
            return scale
        due = kicks.due(kicks.kinds(d)[0], step)
        return jnp.where(due, jnp.minimum(scale + d.kick_level_up, 1.0), scale)

    def assisted(self, physics: PhysicsState, command, scale=1.0) -> PhysicsState:
        """``scale x assist_gain`` (a training aid; 0: none) of the gap between the commanded vx and
        the base's velocity along its heading, added to the base's velocity along that heading."""
        if self.cfg.assist_gain == 0.0:
            return physics
        gain = self.cfg.assist_gain * scale
        heading = observation.heading(physics.qpos[self.base_qadr + 3:self.base_qadr + 7])
        v = physics.qvel[self.base_dadr:self.base_dadr + 2]
        dv = gain * (command[0] - heading @ v) * heading
        return dataclasses.replace(physics, qvel=physics.qvel.at[self.base_dadr:self.base_dadr + 2].add(dv))

    def _observe(self, state: EnvState, sd, action, k_obs, k_delay, triggered) -> "_Seen":
        """The policy's view after the physics: the gait phase advanced (shown while ordered or
        ``triggered``), the Madgwick estimate, a noisy frame, Butterworth and deadband, the
        observation delay on the sensor part, the history."""
        cfg = self.cfg
        phase = gait.advance(state.phase[0], cfg.reward_shape.gait_frequency_hz, cfg.control_dt_s, jnp)
        quat, attitude_error = self.imu_estimate(sd, state.randomized, state.attitude_error)
        raw = self._frame(sd, state.randomized, state.command, action, k_obs,
                          gait.shown(phase, self._ordered(state) | triggered, jnp), quat)
        obs_filter, frame_now = self._filter_frame(state.obs_filter, state.last_frame, raw)
        delay_s = latency.sample_observation_delay(k_delay, cfg.latency.obs_delay_std_s, cfg.control_dt_s,
                                                   state.randomized.noise_scale)
        frame = latency.delayed_observation(frame_now, state.last_frame, delay_s, cfg.control_dt_s)
        # the sensor part only: the robot knows its command, clock and last action without delay
        frame = self.sensor_mask * frame + (1 - self.sensor_mask) * frame_now
        return _Seen(jnp.stack([phase, phase + jnp.pi]), attitude_error, obs_filter, frame_now,
                     observation.push_history(state.history, frame))

    def _ordered(self, state: EnvState):
        """Whether the step's gait is ordered (``gait.ordered``: a command or stepping in place)."""
        return gait.ordered(state.command, state.step_order, self.cfg.reward_shape.cmd_epsilon, jnp)

    def _feet(self, state: EnvState, sd) -> "_Feet":
        """Foot contacts (touch sensor above 1 N), touchdowns, and air time counted through this step."""
        contact = jnp.stack([self.sensor(sd, f"foot_touch_{s}")[0] > 1.0 for s in "rl"]).astype(jnp.float32)
        return _Feet(contact, contact * (1.0 - state.contact), state.air_time + self.cfg.control_dt_s)

    def _terminate(self, physics: PhysicsState, step_count) -> "_End":
        """A fall (``termination.fallen``) or a diverged simulation ends the episode; the time limit
        truncates it."""
        sd = physics.sensordata
        gravity = observation.projected_gravity(self.sensor(sd, "imu_quat"))
        fell = termination.fallen(self.sensor(sd, "base_pos")[2], gravity[2], self.cfg, jnp)
        timeout = step_count >= self.cfg.episode_steps
        failed = fell | physics.diverged
        return _End(failed, failed | timeout, timeout & ~fell & ~physics.diverged)

    def _reward_inputs(self, state: EnvState, sd, action, phase, pushed, triggered, feet: "_Feet", failed,
                       step_count, tracked) -> rewards.Inputs:
        """What the reward terms read, from the sensors after the step."""
        def both(name):
            return jnp.stack([self.sensor(sd, f"{name}_{s}") for s in "rl"])
        balance = self.balance_state(sd)

        return rewards.Inputs(
            command=state.command, tracked=tracked, base_linvel=self.sensor(sd, "imu_linvel"), base_angvel=self.sensor(sd, "imu_gyro"),
            gravity=observation.projected_gravity(self.sensor(sd, "imu_quat")), motor_forces=self._motor_forces(sd),
            q_motor=self._motor_positions(sd), q_nom=self.q_nom, action=action, last_action=state.last_action,
            contact=feet.contact, first_contact=feet.first_contact, air_time=feet.air_time,
            foot_linvel=both("foot_linvel"), foot_angvel=both("foot_angvel"), foot_z=both("foot_pos")[:, 2],
            phase=phase, ordered=self._ordered(state), pushed=pushed, triggered=triggered,
            foot_force=jnp.stack([self.sensor(sd, f"foot_touch_{s}")[0] for s in "rl"]),
            weight=9.81 * jnp.sum(state.randomized.body_mass), failed=failed, step=step_count,
            balance=balance, placement=self._placement(sd, balance))

    def _placement(self, sd, balance):
        """``(foot_xy, target_xy)`` of the foot_placement term, or ``()`` where its weight is 0."""
        if self.cfg.reward_scales.foot_placement == 0.0:
            return ()
        xi = rewards.capture_point_xy(*balance[:3])
        feet = jnp.stack([self.sensor(sd, f"foot_pos_{s}")[:2] for s in "rl"])
        return feet, rewards.placement_targets(xi, observation.heading(self.sensor(sd, "imu_quat")), self.stance_offsets)

    def _reset_done(self, new: EnvState, key) -> EnvState:
        """Environments that ended, fell or diverged start a new episode (new randomisation). The
        step's reward, flags and metrics describe the episode that just ended."""
        kick_scale = new.kick_scale
        if self.cfg.disturbances.kick_levels:       # a fall (not a diverged simulation) lowers the level
            fell = new.done & ~new.truncated & ~new.physics.diverged
            kick_scale = jnp.where(fell, jnp.maximum(kick_scale - self.cfg.disturbances.kick_level_down, 0.0),
                                   kick_scale)
        fresh = dataclasses.replace(self.reset(key, new.command_scale, new.randomization_scale), reward=new.reward, done=new.done,
                                    truncated=new.truncated, metrics=new.metrics, kick_scale=kick_scale,
                                    assist_scale=new.assist_scale)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(new.done, a, b), fresh, new)

    @property
    def observation_size(self) -> int:
        return self.cfg.history * self.layout.size

    @functools.cached_property
    def batched(self):
        """``(reset, step)`` jitted over a batch, compiled once per batch size and shared by every
        caller (evaluation, videos): each new ``jax.jit`` of them would compile again."""
        return jax.jit(jax.vmap(self.reset)), jax.jit(jax.vmap(self.step))

    @functools.cached_property
    def batched_start(self):
        """``start`` jitted over a batch (given robots, commands and orders), shared like ``batched``."""
        return jax.jit(jax.vmap(self.start))

    @property
    def privileged_size(self) -> int:
        return PRIVILEGED_SIZE

    @property
    def gait_trigger(self) -> bool:
        """Whether the action's last entry is the gait trigger (``gait.trigger_hold_s`` > 0)."""
        return self.cfg.gait.trigger

    @property
    def action_size(self) -> int:
        """The motors' targets, and the gait trigger after them where ``gait.trigger_hold_s`` > 0."""
        return self.nu + int(self.gait_trigger)


class _Act(NamedTuple):
    buffer: jax.Array      # action delay ring buffer
    filter: jax.Array      # Butterworth state
    target: jax.Array      # [nu] motor targets sent
    stride: jax.Array      # gait reference amplitude


class _Seen(NamedTuple):
    phase: jax.Array
    attitude_error: jax.Array
    obs_filter: jax.Array
    frame_now: jax.Array   # undelayed
    history: jax.Array


class _Feet(NamedTuple):
    contact: jax.Array
    first_contact: jax.Array
    air_time: jax.Array    # through this step, before the touchdowns reset it


class _End(NamedTuple):
    failed: jax.Array      # fell or diverged
    done: jax.Array
    truncated: jax.Array


def _uniform(keys):
    """``uniform(lo, hi, shape=())`` on ``jax.random`` for the shared sampling rules (``kicks``,
    ``randomization``): one key of ``keys`` per draw, in order."""
    keys = iter(keys)
    return lambda lo, hi, shape=(): jax.random.uniform(next(keys), shape, minval=lo, maxval=hi)


#: share of steps per iteration (``gait/<name>`` metrics) with the gait ordered, and with stepping allowed by a push
GAIT_METRICS = ("ordered", "pushed", "triggered")

_NU = len(ACTUATORS)
#: The critic's observation (``LocomotionEnv._privileged``), part by part: name -> size.
PRIVILEGED = (("base_linvel", 3), ("base_angvel", 3), ("gravity", 3), ("base_height", 1), ("q_minus_q_nom", _NU),
              ("qvel", _NU), ("torque", _NU), ("contact", 2), ("foot_z", 2), ("phase_sin", 2), ("phase_cos", 2),
              ("command", 3), ("last_action", _NU), ("base_mass_scale", 1), ("kp_offset", _NU),
              ("base_com_offset", 3), ("action_delay", 1), ("backlash_deg", 1), ("timeconst_scale", 1),
              ("terrain_height", 1), ("gait", 2), ("tracked_velocity", 3))
PRIVILEGED_SIZE = sum(n for _, n in PRIVILEGED)


def privileged_columns(name: str) -> np.ndarray:
    """The indices of part ``name`` in the critic's observation."""
    names = [n for n, _ in PRIVILEGED]
    start = sum(n for _, n in PRIVILEGED[:names.index(name)])
    return np.arange(start, start + PRIVILEGED[names.index(name)][1])


_ROBOTS: dict[str, BruceModel] = {}


def robot(config: EnvConfig) -> BruceModel:
    """The model ``config`` simulates (built once per process and options: every stage and
    evaluation of a run uses the same few)."""
    from bruce_rl.model import build

    options = config.model.build_options(config.terrain)
    key = repr(options)
    if key not in _ROBOTS:
        _ROBOTS[key] = build(options)
    return _ROBOTS[key]


_CONSTRAINT_TABLES: dict[str, tuple[np.ndarray, np.ndarray]] = {}
_ENVS: collections.OrderedDict = collections.OrderedDict()   # (EnvConfig, engine) -> LocomotionEnv
_ENVS_KEPT = 6


def _constraint_table(options, params, lo: float, hi: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``[n, neq, 5]`` eq_solimp and ``[n, neq, 2]`` eq_solref of the robot built with every
    mechanism's backlash at each grid value (cached: every stage and evaluation of a run builds the
    same table)."""
    from bruce_rl.model import build

    key = repr((options, params, lo, hi, n))
    if key not in _CONSTRAINT_TABLES:
        solimp, solref = [], []
        for deg in np.linspace(lo, hi, n):
            opts = dataclasses.replace(options, backlash_deg={k: float(deg) for k in options.mechanisms})
            model = build(opts, params).model
            solimp.append(model.eq_solimp.copy())
            solref.append(model.eq_solref.copy())
        _CONSTRAINT_TABLES[key] = (np.array(solimp), np.array(solref))
    return _CONSTRAINT_TABLES[key]


# ---------------------------------------------------------------------- quaternion helpers
def _hamilton_tensor() -> np.ndarray:
    """``T`` with ``(a b)_i = sum_jk T_ijk a_j b_k`` for wxyz quaternions (the Hamilton product)."""
    t = np.zeros((4, 4, 4), np.float32)
    for i, terms in enumerate((((0, 0, 1), (1, 1, -1), (2, 2, -1), (3, 3, -1)),
                               ((0, 1, 1), (1, 0, 1), (2, 3, 1), (3, 2, -1)),
                               ((0, 2, 1), (1, 3, -1), (2, 0, 1), (3, 1, 1)),
                               ((0, 3, 1), (1, 2, 1), (2, 1, -1), (3, 0, 1)))):
        for j, k, sign in terms:
            t[i, j, k] = sign
    return t


_HAMILTON = _hamilton_tensor()


def _quat_mul(a, b):
    # one contraction: component-wise code made the step's program (and its compile) ~40 % longer
    return jnp.einsum("ijk,j,k->i", _HAMILTON, a, b)


def _quat_conj(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def _quat_rotate(q, v):
    return _quat_mul(_quat_mul(q, jnp.concatenate([jnp.zeros(1), v])), _quat_conj(q))[1:]


def _rotvec_to_quat(r):
    angle = jnp.linalg.norm(r)
    axis = r / jnp.maximum(angle, 1e-12)
    return jnp.concatenate([jnp.cos(angle / 2)[None], jnp.sin(angle / 2) * axis])
