"""The deployment runtime: raw sensor readings -> policy observation -> motor targets (§IV-B, §V-B).

Per IMU sample (``imu_hz`` of the metadata, 500 Hz): the Madgwick filter integrates gyro and
accelerometer. Per control tick (50 Hz): the observation frame is built by the environment's own
builder (``bruce_rl.env.observation.Layout.frame`` with ``xp=np``, the Madgwick quaternion in place of
the simulator's orientation), passed through the same Butterworth and deadband as in training
(``bruce_rl.env.filters``, coefficients from the metadata) and pushed into the ``H``-frame
history (with the gait clock, where the layout has one, advanced a control period a tick from 0 at
``reset`` and shown while the gait is ordered — a command above epsilon or ``step_in_place`` —
as in training, ``env/gait.py``, or while the policy's own gait trigger runs it, where the
action has one); the policy's action becomes
``q_nom + action_scale * clip(a, -1, 1)`` (plus the gait reference at the clock's phase, ramped
in and out with the command, where the policy has one), clipped to the servos' range and
low-passed as in ``LocomotionEnv.step``. What training adds on purpose and the robot brings
itself (observation noise and delay, action delay) is not reproduced here.

The filter starts from gravity, so ``run`` starts only once the accelerometer reads gravity at
rest (``GravityWait``): a robot still being set down, in free fall or with its IMU not ready
reads anything but gravity, and a filter started from that reading tilts the policy's projected
gravity by up to 180 degrees (beta = 0.05 takes seconds to undo it; the policy falls first).

Only numpy and onnxruntime (through ``policy.py``) run here: no JAX, no MuJoCo.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from bruce_rl.env.madgwick import Madgwick
from bruce_rl.deploy.policy import DeployConfig
from bruce_rl.deploy.robot import RobotInterface, SensorReading
from bruce_rl.env import filters, gait, gait_reference, observation
from bruce_rl.files import UserError

STANDARD_GRAVITY = 9.81   # m/s^2: the model's |g|, and what an accelerometer at rest reads


@dataclasses.dataclass(frozen=True)
class GravityWait:
    """When ``run`` may start the Madgwick filter: ``samples`` consecutive IMU samples with
    ``| |acc| - 9.81 | <= tolerance_mps2`` and ``|gyro| <= gyro_max_rps``; none within ``timeout_s``
    of robot time refuses to start (``UserError``). The filter starts from their mean.

    ASSUMED values: 0.5 m/s^2 passes a MEMS accelerometer's few-percent scale error; 0.1 rad/s
    passes a gyro bias of a few deg/s but not a robot being carried; 50 samples are 0.1 s at 500
    Hz, longer than the impact of being set down (SimRobot's "home" keyframe settles in ~0.3 s);
    5 s is time to let go of the robot.
    """

    tolerance_mps2: float = 0.5
    gyro_max_rps: float = 0.1
    samples: int = 50
    timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if not (self.tolerance_mps2 > 0 and self.gyro_max_rps > 0 and self.samples >= 1 and self.timeout_s > 0):
            raise ValueError(f"GravityWait needs tolerance_mps2 > 0, gyro_max_rps > 0, samples >= 1 and "
                             f"timeout_s > 0, got {self}")

    def at_rest(self, r: SensorReading) -> bool:
        # NaN compares False: a reading with NaN is not gravity
        return bool(abs(float(np.linalg.norm(r.acc)) - STANDARD_GRAVITY) <= self.tolerance_mps2
                    and float(np.linalg.norm(r.gyro)) <= self.gyro_max_rps)


class PolicyRuntime:
    """The state the runtime carries between ticks, as ``EnvState`` carries it in training."""

    def __init__(self, policy: Callable[[np.ndarray], np.ndarray], config: DeployConfig, command=(0.0, 0.0, 0.0),
                 step_in_place: bool = False):
        self.policy, self.cfg = policy, config
        self.command = np.asarray(command, np.float32)
        self.step_in_place = bool(step_in_place)
        self.madgwick = Madgwick(config.madgwick_beta)
        self.action_lpf = filters.Butterworth(config.action_filter.b, config.action_filter.a)
        self.obs_lpf = filters.Butterworth(config.obs_filter.b, config.obs_filter.a)
        self.layout = config.observation_layout
        self.mask = self.layout.sensor_mask
        self.gait = gait.Gait(trigger_hold_s=config.gait_trigger_hold_s)
        self.inference_s: list[float] = []

    def reset(self, r: SensorReading, gravity=None) -> None:
        """At rest: orientation from gravity (``gravity``, an accelerometer reading at rest, default
        ``r.acc``; ``run`` passes the mean of ``GravityWait``'s samples), history filled with the
        first frame and the filters at rest on it, targets at the nominal pose (as ``LocomotionEnv.reset``)."""
        cfg = self.cfg
        self.madgwick.reset(r.acc if gravity is None else gravity)
        self.last_action = np.zeros(cfg.motors, np.float32)
        self.stride = 0.0
        self.phase = 0.0
        self.trigger_timer = 0.0
        frame = self._raw_frame(r)
        self.history = np.broadcast_to(frame, (cfg.history, cfg.frame_size)).copy()
        self.last_frame = frame
        self.obs_filter = self.obs_lpf.init(frame, xp=np)
        self.action_filter = self.action_lpf.init(cfg.q_nom, xp=np)
        self.last_target = cfg.q_nom.copy()

    def imu_update(self, r: SensorReading, dt: float) -> None:
        self.madgwick.update(r.gyro, r.acc, dt)

    def _raw_frame(self, r: SensorReading) -> np.ndarray:
        cfg, phase = self.cfg, None
        if self.layout.clock:
            ordered = gait.ordered(self.command, float(self.step_in_place), cfg.gait_clock_cmd_epsilon, np)
            phase = gait.shown(self.phase, ordered | (self.trigger_timer > 0), np)
        return self.layout.frame(np.asarray(r.gyro), self.madgwick.quat, self.command, np.asarray(r.q_motor),
                                 cfg.q_nom, self.last_action, xp=np, phase=phase).astype(np.float32)

    def observe(self, r: SensorReading) -> np.ndarray:
        """The policy input ``O_t`` (newest frame first), advancing the clock, the filters and the history."""
        if self.layout.clock:
            self.phase = float(gait.advance(self.phase, self.cfg.gait_clock_hz, self.cfg.control_dt_s, np))
        raw = self._raw_frame(r)
        self.obs_filter, smooth = self.obs_lpf.step(self.obs_filter, raw, xp=np)
        smooth = filters.deadband(self.last_frame, smooth, self.cfg.obs_filter.deadband, xp=np)
        frame = (self.mask * smooth + (1 - self.mask) * raw).astype(np.float32)
        self.last_frame = frame
        self.history = observation.push_history(self.history, frame, xp=np)
        return self.history.reshape(-1)

    def act(self, action: np.ndarray, q_motor: np.ndarray) -> np.ndarray:
        """Action -> motor targets, the pipeline of ``LocomotionEnv.step`` without the delay."""
        cfg = self.cfg
        a = np.clip(np.asarray(action, np.float32).reshape(-1), -1.0, 1.0)
        if self.gait.trigger:
            self.trigger_timer = float(gait.trigger_timer(self.trigger_timer, a[cfg.motors], self.gait,
                                                          cfg.control_dt_s, np))
        a = a[:cfg.motors]
        base = {"position": cfg.q_nom, "residual": np.asarray(q_motor, np.float32),
                "residual_previous": self.last_target}[cfg.action_space]
        q = base + cfg.action_scale * a
        if cfg.gait_reference is not None:
            # LocomotionEnv._stride and _targets, at the phase of the last observation's clock
            self.stride = float(gait_reference.next_stride(self.stride, self.command, cfg.gait_clock_cmd_epsilon,
                                                           cfg.control_dt_s, cfg.gait_reference_ramp_s))
            q = q + self.stride * gait_reference.offsets(cfg.gait_reference, self.phase)
        q = np.clip(q, cfg.ctrl_lo, cfg.ctrl_hi)
        self.action_filter, q = self.action_lpf.step(self.action_filter, q, xp=np)
        q = filters.deadband(self.last_target, q, cfg.action_filter.deadband, xp=np)
        self.last_action, self.last_target = a, q
        return q

    def control_step(self, r: SensorReading) -> np.ndarray:
        obs = self.observe(r)
        t0 = time.perf_counter()
        action = self.policy(obs)
        self.inference_s.append(time.perf_counter() - t0)
        return self.act(action, r.q_motor)


@dataclasses.dataclass
class RunLog:
    ticks: int = 0                 # control steps done
    overruns: int = 0              # control ticks missed because a step took longer than its period
    imu_samples: int = 0
    stopped_early: bool = False
    seconds: float = 0.0           # of control, from the start (after the wait for gravity)
    wait_s: float = 0.0            # robot time spent waiting for gravity at rest before the start


def wait_for_gravity(robot: RobotInterface, imu_hz: float, wait: GravityWait,
                     stop: Callable[[], bool] | None = None) -> tuple[SensorReading, np.ndarray, float] | None:
    """``(last reading, mean accelerometer of the run of samples at rest, seconds waited)`` once
    ``wait`` is met, reading at ``imu_hz`` and sending nothing (the servos hold what they held);
    None if ``stop`` fired first. Raises ``UserError`` after ``wait.timeout_s``."""
    r = robot.read()
    t_start, t_prev = r.time_s, None
    run_acc: list[np.ndarray] = []
    longest, norms, gyros = 0, [], []
    while True:
        if t_prev is None or r.time_s > t_prev:     # a new sample (a driver may repeat the last one)
            t_prev = r.time_s
            norms.append(float(np.linalg.norm(r.acc)))
            gyros.append(float(np.linalg.norm(r.gyro)))
            if wait.at_rest(r):
                run_acc.append(np.asarray(r.acc, float))
            else:
                run_acc.clear()
            longest = max(longest, len(run_acc))
            if len(run_acc) >= wait.samples:
                return r, np.mean(run_acc, axis=0), r.time_s - t_start
        if stop is not None and stop():
            return None
        if r.time_s - t_start >= wait.timeout_s:
            break
        robot.sleep_until(r.time_s + 1.0 / imu_hz)
        r = robot.read()
    raise UserError(
        f"no gravity reading to start the orientation filter from: for {wait.timeout_s:g} s the accelerometer read "
        f"|a| = {np.nanmin(norms):.2f} to {np.nanmax(norms):.2f} m/s^2 (median {np.nanmedian(norms):.2f}; at rest it "
        f"reads {STANDARD_GRAVITY} +- {wait.tolerance_mps2:g}) and the gyro up to {np.nanmax(gyros):.2f} rad/s (at "
        f"rest <= {wait.gyro_max_rps:g}); at most {longest} consecutive samples at rest, {wait.samples} needed. The "
        f"robot is not standing still (held, being set down, falling) or the IMU is not ready or not in m/s^2 and "
        f"rad/s: stand the robot still on its feet, check that the driver's accelerometer reads about "
        f"+{STANDARD_GRAVITY} m/s^2 along the IMU's up axis at rest, and start again")


def run(robot: RobotInterface, runtime: PolicyRuntime, seconds: float,
        stop: Callable[[], bool] | None = None, on_tick: Callable[[SensorReading, np.ndarray], None] | None = None,
        wait: GravityWait = GravityWait()) -> RunLog:
    """Drive ``robot`` for ``seconds`` of control once it reads gravity at rest (``wait``): the IMU
    filter at ``imu_hz``, the policy every ``control_dt_s``.

    ``stop`` is polled after every sample, the wait's included (a fall detector, an e-stop);
    ``on_tick`` sees each control step's reading and targets.
    """
    cfg = runtime.cfg
    if tuple(robot.actuators) != tuple(cfg.actuators):
        raise UserError(f"the robot's motors {list(robot.actuators)} are not the policy's {list(cfg.actuators)} "
                        f"(same names, same order): fix the driver's actuator order")
    imu_dt, ctrl_dt = 1.0 / cfg.imu_rate_hz, cfg.control_dt_s
    eps = 1e-6
    log = RunLog()
    started = wait_for_gravity(robot, cfg.imu_rate_hz, wait, stop)
    if started is None:
        log.stopped_early = True
        return log
    r, gravity, log.wait_s = started
    runtime.reset(r, gravity)
    t0 = t_prev = r.time_s
    next_control = t0
    while r.time_s - t0 < seconds - eps:
        if r.time_s > t_prev:
            runtime.imu_update(r, r.time_s - t_prev)
            log.imu_samples += 1
        t_prev = r.time_s
        if r.time_s >= next_control - eps:
            targets = runtime.control_step(r)
            robot.send(targets)
            log.ticks += 1
            if on_tick is not None:
                on_tick(r, targets)
            next_control += ctrl_dt
            while robot.time() >= next_control + eps:   # too slow for a tick: skip it, do not catch up
                next_control += ctrl_dt
                log.overruns += 1
        if stop is not None and stop():
            log.stopped_early = True
            break
        robot.sleep_until(min(t_prev + imu_dt, next_control))
        r = robot.read()
    log.seconds = r.time_s - t0
    return log
