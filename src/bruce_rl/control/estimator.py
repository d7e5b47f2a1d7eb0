"""The model-based baseline's state from the robot's own sensors: IMU and motor encoders.

The controller (controller.py) reads a ``mujoco.MjData``; with the estimator it reads one that
this module fills from what BRUCE measures, never from the simulator's state:

* **orientation**: Madgwick's filter on the gyro and accelerometer (``env/madgwick.py``, the
  policy's runtime filter). Without a magnetometer the yaw drifts; the controller plans in the
  heading it is given;
* **joints**: the motors' joints from the encoders (``<actuator>_pos``/``_vel`` sensors); every
  joint the mechanisms fix (the differential's outputs, the five-bar's and four-bar's links) by
  Newton's method on the model's own loop-closure constraints (the equality rows of
  ``efc_pos``/``efc_J``), their velocities through the same Jacobian;
* **base position and velocity**: a linear Kalman filter (BRUCE's software fuses leg kinematics
  and the IMU the same way). Prediction: the accelerometer rotated into the world, less gravity.
  Measurements, per stance foot: it stays where it landed (position) and does not move
  (velocity), through the leg kinematics of the estimated joints and orientation;
* **contact**: kinematic. A foot is down when its sole is within ``contact_height_m`` of the
  lowest sole (both from the joints, so the base's drift does not enter); the controller's
  touchdown rule reads it in place of the foot's touch sensor.

``SimSensors`` reads them from the simulator's sensors with the evaluation's sensor model
(``SensorNoise``): uniform noise of the environment's ``obs_noise`` on the IMU and
the encoders, a fixed IMU tilt (the environment's ``imu_tilt_rad``), optionally the IMU's
displacement (``imu_displacement_m``) and the observation delay (``Latency.obs_delay_std_s``).
``closed_loop.run(..., estimator=...)`` and the evaluation (``rollout.run_mpc(..., state=
"estimated")``) wire it in; the true-state mode stays the default.

**Delay compensation** (``EstimatorConfig.delay_compensation``): readings arrive late, so the
filters run on the past and the controller would act on a state ``age`` seconds old. The estimate
handed on is predicted forward to now over the reading's age: the orientation with the gyro, the
encoders' joints with their rates (the loop-closed joints follow from those), the base's
position and velocity with the accelerometer, and the rates with the controller's commanded
accelerations since the sample (``StateEstimator.applied``). The age is the reading's own
timestamp (``Readings.age_s``; "timestamp", as a real IMU and encoder bus stamp their samples) or
the delay's expected value (``expected_delay_s``; "mean", for readings without a timestamp);
"none" is the estimator without compensation.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from bruce_rl.control.robot_state import SIDES, RobotIndex, equality_jacobian
from bruce_rl.env.madgwick import Madgwick, quat_from_accelerometer
from bruce_rl.model import ACTUATORS

GRAVITY = np.array([0.0, 0.0, -9.81])


@dataclasses.dataclass(frozen=True)
class SensorNoise:
    """The evaluation's sensor model, per reading (env/config.py ``Disturbances``): 0 = exact."""

    uniform: float = 0.03          # [P] +-0.03 on IMU and joint readings (rad, rad/s; x 9.81 m/s^2 on acc)
    imu_tilt_rad: float = 0.06     # [P] a fixed tilt of the IMU, drawn per run (uniform per axis)
    seed: int = 0
    # the IMU's mounting as given (rotation vector, rad), in place of the draw: the evaluation's
    # runs give the one the policy's run of the same job meets (none on the nominal robot)
    tilt: tuple[float, float, float] | None = None
    # the accelerometer's offset from the IMU site (site frame, m): a rigid body's alpha x r + w x (w x r)
    imu_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # the policy's observation delay (env/latency.py): |N(0, std^2)| clipped to one period, drawn
    # once per ``delay_period_s`` (the policy's control step), every reading interpolated between
    # the two ticks around it; 0 = none
    delay_std_s: float = 0.0
    delay_period_s: float = 0.02


@dataclasses.dataclass(frozen=True)
class EstimatorConfig:
    madgwick_beta: float = 0.05        # the runtime's default gain (deploy/export.py)
    accel_std: float = 1.0             # ASSUMED: m/s^2, the accelerometer's noise and the model's error
    foot_position_std: float = 0.01    # ASSUMED: m, a stance foot's slip and the kinematics' error
    foot_velocity_std: float = 0.05    # ASSUMED: m/s, the same for its velocity
    contact_height_m: float = 0.004    # ASSUMED: a sole this close to the lowest is down
    newton_iterations: int = 3         # loop closure from the previous tick's joints: 1-2 suffice
    closure_tol: float = 1e-6          # rad / m of the constraints' residual (the encoders' noise is far larger)
    # predict the estimate forward over the readings' delay (module docstring): "timestamp" (each
    # reading's age_s, which SimSensors gives), "mean" (expected_delay_s for every reading) or "none"
    delay_compensation: str = "timestamp"
    # ASSUMED known: the policy's observation delay's mean, E[min(|N(0, (10 ms)^2)|, 20 ms)] = 7.8 ms
    expected_delay_s: float = 0.0078
    # the rates (gyro, encoders' joints) predicted with the controller's commanded accelerations of
    # the ticks since the sample (StateEstimator.applied); without them they stay the sample's
    command_accelerations: bool = True

    def __post_init__(self):
        if self.delay_compensation not in DELAY_COMPENSATION:
            raise ValueError(f"EstimatorConfig.delay_compensation must be one of {', '.join(DELAY_COMPENSATION)}, "
                             f"got {self.delay_compensation!r}")
        if self.expected_delay_s < 0:
            raise ValueError(f"EstimatorConfig.expected_delay_s is a delay and must be >= 0, got {self.expected_delay_s}")


DELAY_COMPENSATION = ("none", "mean", "timestamp")
PREDICTED_CLOSURE_TOL = 1e-3   # rad / m: predicted joints whose loops do not close to this are not used
MAX_COMMAND_TICKS = 50     # the commanded accelerations kept: 0.1 s at 500 Hz, past any delay modelled


@dataclasses.dataclass
class Readings:
    """One tick of the robot's sensors."""

    gyro: np.ndarray               # [3] rad/s, IMU frame
    acc: np.ndarray                # [3] m/s^2, specific force, IMU frame
    motor_pos: np.ndarray          # [16] rad, ACTUATORS order
    motor_vel: np.ndarray          # [16] rad/s
    # s: how old the sample is when read (its timestamp against the controller's clock); None: no timestamp
    age_s: float | None = None


class SimSensors:
    """The simulator's sensors as the robot reads them: ``read(data)`` after each step, with the
    evaluation's ``noise`` and the IMU's fixed mounting tilt of the run (drawn from ``noise.seed``)."""

    def __init__(self, model: mujoco.MjModel, noise: SensorNoise = SensorNoise()):
        self.noise = noise
        self.rng = np.random.default_rng(noise.seed)
        self.tilt = imu_tilt(noise, self.rng) if noise.tilt is None else rotation_from_vector(noise.tilt)

        def adr(name, n=1):
            sensor = model.sensor(name)
            return np.arange(sensor.adr[0], sensor.adr[0] + n)

        self._gyro, self._acc = adr("imu_gyro", 3), adr("imu_acc", 3)
        self._pos = np.concatenate([adr(f"{a}_pos") for a in ACTUATORS])
        self._vel = np.concatenate([adr(f"{a}_vel") for a in ACTUATORS])
        self._offset = np.asarray(noise.imu_offset_m, float)
        if np.any(self._offset):
            self._quat, self._angacc = adr("imu_quat", 4), adr("imu_angacc", 3)
        self.dt = model.opt.timestep
        self._period = max(1, int(round(noise.delay_period_s / self.dt)))
        self._past: list[np.ndarray] = []       # noisy readings, newest first, as one vector each
        self._ticks = 0
        self.delay_s = 0.0

    def read(self, data: mujoco.MjData) -> Readings:
        """This tick's readings (after the observation delay, if any: ``delay_s`` in the past)."""
        sd, u, scale = data.sensordata, self.noise.uniform, self.tilt.T
        acc = sd[self._acc]
        if np.any(self._offset):      # the environment's rigid-body displacement (LocomotionEnv.imu)
            omega, r = sd[self._gyro], self._offset
            alpha = rotation(sd[self._quat]).T @ sd[self._angacc]          # world -> site
            acc = acc + np.cross(alpha, r) + np.cross(omega, np.cross(omega, r))

        def noisy(x, k=1.0):
            return x + self.rng.uniform(-u * k, u * k, x.shape) if u > 0 else x

        now = Readings(gyro=noisy(scale @ sd[self._gyro]), acc=noisy(scale @ acc, 9.81),
                       motor_pos=noisy(sd[self._pos].copy()), motor_vel=noisy(sd[self._vel].copy()), age_s=0.0)
        if self.noise.delay_std_s <= 0:
            return now
        return self._delayed(now)

    def _delayed(self, now: Readings) -> Readings:
        """``now`` seen ``delay_s`` late, linear between the two ticks around it (as
        ``latency.delayed_observation`` between two control steps); before the run has that much
        past, its first reading."""
        n = self.noise
        self._past.insert(0, np.concatenate([now.gyro, now.acc, now.motor_pos, now.motor_vel]))
        del self._past[self._period + 2:]
        if self._ticks % self._period == 0:
            self.delay_s = min(abs(n.delay_std_s * self.rng.standard_normal()), n.delay_period_s)
        self._ticks += 1
        last = len(self._past) - 1
        x = min(self.delay_s / self.dt, last)      # the sample's age in ticks, as old as the past goes
        i = int(np.floor(x))
        w = x - i
        v = (1.0 - w) * self._past[i] + w * self._past[min(i + 1, last)]
        k = len(ACTUATORS)
        return Readings(gyro=v[:3], acc=v[3:6], motor_pos=v[6:6 + k], motor_vel=v[6 + k:], age_s=x * self.dt)


def imu_tilt(noise: SensorNoise, rng: np.random.Generator) -> np.ndarray:
    """The IMU's fixed mounting rotation of one run (roll, pitch, yaw each uniform in +-imu_tilt_rad)."""
    return rotation_from_vector(rng.uniform(-noise.imu_tilt_rad, noise.imu_tilt_rad, 3))


def rotation_from_vector(r) -> np.ndarray:
    """The 3 x 3 rotation of a rotation vector (axis x angle, rad)."""
    r = np.asarray(r, float)
    quat = np.zeros(4)
    mujoco.mju_axisAngle2Quat(quat, r / max(np.linalg.norm(r), 1e-12), float(np.linalg.norm(r)))
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


class StateEstimator:
    """``update(readings, stance) -> MjData`` once per control tick (``model.opt.timestep``)."""

    def __init__(self, model: mujoco.MjModel, cfg: EstimatorConfig = EstimatorConfig()):
        self.m, self.cfg = model, cfg
        self.idx = RobotIndex.from_model(model)
        self.est = mujoco.MjData(model)
        self.dt = model.opt.timestep
        free = model.joint("floating_base")
        self._qa, self._da = int(free.qposadr[0]), int(free.dofadr[0])
        # the joints the encoders measure: each actuator's joint (the rotors, the knee)
        if not np.all(model.actuator_trntype[[model.actuator(a).id for a in ACTUATORS]] == mujoco.mjtTrn.mjTRN_JOINT):
            raise ValueError("the estimator needs every motor on a joint of its own (the all-closed model from "
                             "bruce_rl.model.build); this model drives some motors through tendons")
        motor_joints = [int(model.actuator(a).trnid[0]) for a in ACTUATORS]
        self._motor_qpos = np.array([model.jnt_qposadr[j] for j in motor_joints])
        self._motor_dof = np.array([model.jnt_dofadr[j] for j in motor_joints])
        known = set(range(self._da, self._da + 6)) | set(self._motor_dof.tolist())
        self._free_dofs = np.array([d for d in range(model.nv) if d not in known])
        hinge = model.jnt_type[model.dof_jntid[self._free_dofs]]
        if not np.all((hinge == mujoco.mjtJoint.mjJNT_HINGE) | (hinge == mujoco.mjtJoint.mjJNT_SLIDE)):
            raise ValueError("the estimator solves only hinge and slide joints from the loop closures")
        self._free_qpos = model.jnt_qposadr[model.dof_jntid[self._free_dofs]]
        self._site = {s: self.idx.foot_site[s] for s in SIDES}
        # the Kalman filter's constant matrices: transition F, process noise Q, and per number of
        # stance feet down the measurement H (each foot: p and v) and its noise
        self._F, self._Q = self._transition(self.dt)
        noise = [cfg.foot_position_std ** 2] * 3 + [cfg.foot_velocity_std ** 2] * 3
        self._H = {k: np.vstack([np.eye(6)] * k) for k in (1, 2)}
        self._R = {k: np.diag(noise * k) for k in (1, 2)}
        self.anchor: dict[str, np.ndarray | None] = {s: None for s in SIDES}
        self.contact = {s: True for s in SIDES}
        # the rates the delay compensation predicts: the base's angular dofs, then the encoders'
        self._rate_dofs = np.concatenate([np.arange(self._da + 3, self._da + 6), self._motor_dof])
        self._commands: list[np.ndarray] = []     # commanded accelerations of _rate_dofs, newest first

    def reset(self, data: mujoco.MjData, readings: Readings, tilt: np.ndarray) -> mujoco.MjData:
        """Start as the robot does, standing still before it is switched to the controller: the
        orientation its accelerometer reads at rest (zero yaw; ``tilt``: the IMU's mounting, which
        the robot does not know), at rest; the base's position from the feet, on the floor at z = 0.
        In simulation the robot at its keyframe is not yet at rest (no torque has held it), so the
        reading at rest is computed, ``-R^T g`` through the tilted IMU, not read."""
        e, m = self.est, self.m
        e.qpos[:] = data.qpos           # the joints' assembly branch and a start for Newton's method
        e.qvel[:] = 0.0
        R = rotation(data.qpos[self._qa + 3:self._qa + 7])
        self.madgwick = Madgwick(self.cfg.madgwick_beta, quat_from_accelerometer(tilt.T @ R.T @ -GRAVITY))
        e.qpos[self._qa + 3:self._qa + 7] = self.madgwick.quat
        self._clock = 0.0               # the controller's time since reset (one tick per update)
        # the sample time the filters' state is at: the start counts as a tick before this reading's
        self._sample_t = -self._age(readings) - self.dt
        self._a = np.zeros(3)
        e.qpos[self._qa:self._qa + 3] = 0.0
        self._joints(readings, tol=1e-12, iterations=20)     # once: closed to round-off
        mujoco.mj_kinematics(m, e)
        z = min(e.site_xpos[self._site[s]][2] for s in SIDES)
        self.p = np.array([0.0, 0.0, -z])
        self.v = np.zeros(3)
        self.P = np.diag([1e-6] * 3 + [1e-4] * 3)
        self.anchor = {s: None for s in SIDES}
        self._commands = []
        return self.update(readings, {s: True for s in SIDES})

    def applied(self, qacc: np.ndarray) -> None:
        """The accelerations the controller commanded this tick (all ``model.nv`` dofs, the
        whole-body QP's): the delay compensation moves the sample's rates forward with those of the
        ticks since the sample, as they act after it."""
        if self.cfg.delay_compensation == "none" or not self.cfg.command_accelerations:
            return
        qacc = np.asarray(qacc, float)[self._rate_dofs]
        self._commands.insert(0, qacc if np.all(np.isfinite(qacc)) else np.zeros_like(qacc))
        del self._commands[MAX_COMMAND_TICKS:]

    def _rate_change(self, lag: float) -> np.ndarray:
        """The rates' change over the last ``lag`` seconds of commanded accelerations (0 where
        the controller gave none)."""
        out = np.zeros(len(self._rate_dofs))
        left = lag
        for qacc in self._commands:
            if left <= 1e-12:
                break
            out += qacc * min(self.dt, left)
            left -= self.dt
        return out

    # ------------------------------------------------------------------ one tick
    def update(self, readings: Readings, stance: dict[str, bool]) -> mujoco.MjData:
        """Fuse one tick; ``stance``: the feet the controller stands on (its schedule). Returns the
        estimated MjData (positions and velocities set; the controller runs mj_forward on it), the
        filters' state at the readings' sample time predicted forward to now over their age."""
        m, e, cfg = self.m, self.est, self.cfg
        age = self._age(readings)
        step = self.dt
        if cfg.delay_compensation == "timestamp":
            # the filters run on the samples' own times; a sample no newer than the last fused (the
            # delay grew by more than a tick) is not fused again, only predicted forward
            sample_t = self._clock - age
            step = sample_t - self._sample_t
            if abs(step - self.dt) < 1e-9:     # one tick on (the times' rounding aside)
                step = self.dt
            if step > 1e-9:
                self._sample_t = sample_t
        self._clock += self.dt
        if step > 1e-9:
            self._fuse(readings, stance, step)
        lag = self._clock - self.dt - self._sample_t if cfg.delay_compensation == "timestamp" else age
        if lag < 1e-9:
            return e
        # forward to now: the orientation at the gyro's rate (IMU frame, as MuJoCo's free joint), the
        # base with the accelerometer, the encoders' joints at their rates (the loop-closed ones follow)
        change = self._rate_change(lag)     # the rates' change since the sample (commanded accelerations)
        gyro, motor_vel = readings.gyro + change[:3], readings.motor_vel + change[3:]
        quat = self.madgwick.quat
        mujoco.mju_quatIntegrate(quat, readings.gyro + 0.5 * change[:3], lag)
        e.qpos[self._qa + 3:self._qa + 7] = quat
        e.qpos[self._qa:self._qa + 3] = self.p + self.v * lag + 0.5 * self._a * lag * lag
        e.qvel[self._da:self._da + 3] = self.v + self._a * lag
        e.qvel[self._da + 3:self._da + 6] = gyro
        sample_q = e.qpos[self._free_qpos].copy()
        self._joints(dataclasses.replace(readings, motor_pos=readings.motor_pos
                                         + age * (readings.motor_vel + 0.5 * change[3:])))
        _closures(m, e)
        if not np.max(np.abs(e.efc_pos[:e.ne]), initial=0.0) < PREDICTED_CLOSURE_TOL:
            # the predicted joints leave the mechanisms' range (a fall's wild rates and commands):
            # the sample's joints and rates, as without compensation
            e.qpos[self._free_qpos] = sample_q
            self._joints(readings)
            motor_vel = readings.motor_vel
        self._joint_velocities(dataclasses.replace(readings, motor_vel=motor_vel))
        mujoco.mj_kinematics(m, e)
        low = min(e.site_xpos[self._site[s]][2] for s in SIDES)
        self.contact = {s: bool(e.site_xpos[self._site[s]][2] - low < cfg.contact_height_m) for s in SIDES}
        return e

    def _fuse(self, readings: Readings, stance: dict[str, bool], dt: float) -> None:
        """The filters on one sample, ``dt`` after the last: the orientation, the joints, the
        contact and the base's position and velocity, all at the sample's time."""
        m, e, cfg = self.m, self.est, self.cfg
        quat = self.madgwick.update(readings.gyro, readings.acc, dt)
        R = rotation(quat)
        e.qpos[self._qa + 3:self._qa + 7] = quat
        e.qpos[self._qa:self._qa + 3] = self.p
        self._joints(readings)
        # the feet relative to the base (world frame) and their velocities with the base at rest in
        # translation: r_s and dr_s/dt of p_foot = p_base + r_s
        e.qvel[self._da:self._da + 3] = 0.0
        e.qvel[self._da + 3:self._da + 6] = readings.gyro
        self._joint_velocities(readings)
        # kinematics and body velocities only (the controller runs the whole mj_forward on the estimate)
        mujoco.mj_kinematics(m, e)
        mujoco.mj_comPos(m, e)
        mujoco.mj_comVel(m, e)
        r, dr = {}, {}
        for s in SIDES:
            r[s] = e.site_xpos[self._site[s]] - self.p
            vel = np.zeros(6)
            mujoco.mj_objectVelocity(m, e, mujoco.mjtObj.mjOBJ_SITE, self._site[s], vel, 0)
            dr[s] = vel[3:]
        low = min(r[s][2] for s in SIDES)
        self.contact = {s: bool(r[s][2] - low < cfg.contact_height_m) for s in SIDES}
        # Kalman filter over x = (p, v): predict with the accelerometer ...
        a = self._a = R @ readings.acc + GRAVITY
        if dt == self.dt:
            F, Q = self._F, self._Q
        else:
            F, Q = self._transition(dt)
        self.p = self.p + self.v * dt + 0.5 * a * dt * dt
        self.v = self.v + a * dt
        self.P = F @ self.P @ F.T + Q
        # ... and correct with every stance foot that is down: p = anchor - r, v = -dr
        z = []
        for s in SIDES:
            down = stance[s] and self.contact[s]
            if not down:
                self.anchor[s] = None
                continue
            if self.anchor[s] is None:       # it has just landed: it stays where it is now
                self.anchor[s] = self.p + r[s]
            z += [self.anchor[s] - r[s], -dr[s]]
        if z:
            H, noise, z = self._H[len(z) // 2], self._R[len(z) // 2], np.concatenate(z)
            x = np.concatenate([self.p, self.v])
            S = H @ self.P @ H.T + noise
            K = np.linalg.solve(S, H @ self.P).T
            x = x + K @ (z - H @ x)
            self.P = (np.eye(6) - K @ H) @ self.P
            self.p, self.v = x[:3], x[3:]
        e.qpos[self._qa:self._qa + 3] = self.p
        e.qvel[self._da:self._da + 3] = self.v

    def _transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The Kalman filter's transition and process noise over ``dt``."""
        F = np.eye(6)
        F[:3, 3:] = dt * np.eye(3)
        B = np.vstack([0.5 * dt * dt * np.eye(3), dt * np.eye(3)])
        return F, B @ B.T * self.cfg.accel_std ** 2

    def _age(self, readings: Readings) -> float:
        """How far the estimate is predicted forward: the reading's age (its timestamp), the
        expected delay, or 0 (``EstimatorConfig.delay_compensation``)."""
        mode = self.cfg.delay_compensation
        if mode == "none":
            return 0.0
        if mode == "mean":
            return self.cfg.expected_delay_s
        if readings.age_s is None:
            raise ValueError("delay_compensation='timestamp' needs timestamped readings (Readings.age_s, which "
                             "SimSensors gives); these carry none: set EstimatorConfig(delay_compensation='mean') "
                             "with the delay's expected_delay_s, or 'none'")
        return float(readings.age_s)

    def touch(self) -> dict[str, float]:
        """The contact estimate in the units of the foot's touch sensor (N): down or not."""
        return {s: 100.0 if self.contact[s] else 0.0 for s in SIDES}

    # ------------------------------------------------------------------ joints
    def _joints(self, readings: Readings, tol: float | None = None, iterations: int | None = None) -> None:
        """The encoders' joints, then Newton's method on the loop closures for every other joint."""
        m, e = self.m, self.est
        e.qpos[self._motor_qpos] = readings.motor_pos
        tol = self.cfg.closure_tol if tol is None else tol
        for _ in range(iterations or self.cfg.newton_iterations):
            _closures(m, e)
            r = e.efc_pos[:e.ne]           # MuJoCo's equality rows come first
            if np.max(np.abs(r), initial=0.0) < tol:
                break
            J = equality_jacobian(m, e)[:, self._free_dofs]
            e.qpos[self._free_qpos] -= np.linalg.solve(J.T @ J, J.T @ r)

    def _joint_velocities(self, readings: Readings) -> None:
        """The encoders' rates, and the loop-closed joints' from ``J_free qd_free = -J_known qd_known``
        (the base's rate cancels: the loops lie inside the legs)."""
        m, e = self.m, self.est
        e.qvel[self._motor_dof] = readings.motor_vel
        e.qvel[self._free_dofs] = 0.0
        J = equality_jacobian(m, e)
        Jf = J[:, self._free_dofs]     # least squares by the normal equations (robot_state.constraint_basis)
        e.qvel[self._free_dofs] = -np.linalg.solve(Jf.T @ Jf, Jf.T @ (J @ e.qvel))


def _closures(m: mujoco.MjModel, e: mujoco.MjData) -> None:
    """The loop closures' residuals and Jacobian (the equality rows of ``efc_pos``/``efc_J``) at
    ``e.qpos``: the part of ``mj_fwdPosition`` they depend on (kinematics, the frames mj_jac uses,
    tendons, the constraint rows), two thirds of its time. The contact rows that mj_makeConstraint
    also makes are the last collision's (unused here; the controller's forward pass redoes them)."""
    mujoco.mj_kinematics(m, e)
    mujoco.mj_comPos(m, e)
    mujoco.mj_tendon(m, e)
    mujoco.mj_makeConstraint(m, e)


class SensedState:
    """The simulator as the controller sees it on the robot: ``SimSensors`` read into a
    ``StateEstimator`` each tick (``closed_loop.run``, ``benchmarks/mpc.py``)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, cfg: EstimatorConfig = EstimatorConfig(),
                 noise: SensorNoise = SensorNoise()):
        self.sensors, self.estimator = SimSensors(model, noise), StateEstimator(model, cfg)
        self.seen = self.estimator.reset(data, self.sensors.read(data), self.sensors.tilt)

    def update(self, data: mujoco.MjData, stance: dict[str, bool]) -> mujoco.MjData:
        self.seen = self.estimator.update(self.sensors.read(data), stance)
        return self.seen

    def applied(self, controller) -> None:
        """The tick's commanded accelerations (``Controller.last``: the whole-body QP's, reduced
        coordinates through ``G`` to all dofs), for the estimator's delay compensation."""
        last = controller.last
        self.estimator.applied(last["rs"].G @ last["solution"].qdd)

    def touch(self) -> dict[str, float]:
        return self.estimator.touch()


class EstimateError:
    """The estimate's error against the simulator's truth, tick by tick: the tilt (the angle
    between the estimated and the true base z axes; yaw is unobserved) and the base's linear
    velocity (world frame)."""

    def __init__(self, model: mujoco.MjModel):
        free = model.joint("floating_base")
        self._qa, self._da = int(free.qposadr[0]), int(free.dofadr[0])
        self.tilt_deg: list[float] = []
        self.velocity: list[float] = []

    def add(self, seen: mujoco.MjData, truth: mujoco.MjData) -> None:
        qa, da = self._qa, self._da
        z = [rotation(q)[:, 2] for q in (seen.qpos[qa + 3:qa + 7], truth.qpos[qa + 3:qa + 7])]
        self.tilt_deg.append(float(np.degrees(np.arccos(np.clip(z[0] @ z[1], -1.0, 1.0)))))
        self.velocity.append(float(np.linalg.norm(seen.qvel[da:da + 3] - truth.qvel[da:da + 3])))

    def summary(self) -> dict:
        """RMS and max over the ticks so far (``closed_loop.RunResult``'s ``estimate_*`` fields)."""
        def rms(x):
            return float(np.sqrt(np.mean(np.square(x))))

        if not self.tilt_deg:
            return {"estimate_tilt_deg_rms": None, "estimate_tilt_deg_max": None,
                    "estimate_velocity_rms": None, "estimate_velocity_max": None}
        return {"estimate_tilt_deg_rms": rms(self.tilt_deg), "estimate_tilt_deg_max": float(np.max(self.tilt_deg)),
                "estimate_velocity_rms": rms(self.velocity), "estimate_velocity_max": float(np.max(self.velocity))}


def rotation(quat) -> np.ndarray:
    """The 3 x 3 rotation of a unit quaternion (wxyz)."""
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, float))
    return out.reshape(3, 3)
