"""The hardware boundary of the runtime, and MuJoCo C behind it (sim-as-hardware).

``RobotInterface`` is what a driver implements for the real BRUCE: read the IMU and the motor
encoders, send motor position targets, tell the time and wait. ``SimRobot`` implements it with a
plain ``mujoco.MjData`` stepped by ``mj_step`` at the model's 500 Hz, with the sensor errors a
real robot has (gyro noise and bias, accelerometer noise, encoder noise, a tilted IMU mount) and,
per episode, the mass and servo-gain randomisation of training (``config.Randomization``). The
runtime cannot tell it from hardware: it only sees ``SensorReading``s.
"""

from __future__ import annotations

import abc
import copy
import dataclasses

import mujoco
import numpy as np

from bruce_rl.env import randomization as draws
from bruce_rl.env import termination
from bruce_rl.env.config import Randomization


@dataclasses.dataclass(frozen=True)
class SensorReading:
    """One sample of the robot's sensors, in the IMU's frame and the policy's actuator order."""

    time_s: float
    gyro: np.ndarray      # [3] angular velocity, rad/s
    acc: np.ndarray       # [3] specific force, m/s^2 (+9.81 up at rest)
    q_motor: np.ndarray   # [A] motor encoder positions, rad


class RobotInterface(abc.ABC):
    """What the runtime needs from a robot. A hardware driver implements these five members.

    ``read`` may return anything while the robot is being set down or its IMU starts up: the
    runtime sends nothing until the accelerometer reads gravity at rest (``runtime.GravityWait``)."""

    #: Motor names in the order of ``SensorReading.q_motor`` and of ``send``'s targets.
    actuators: tuple[str, ...]

    @abc.abstractmethod
    def read(self) -> SensorReading:
        """The latest IMU and encoder sample."""

    @abc.abstractmethod
    def send(self, targets: np.ndarray) -> None:
        """Motor position targets (rad), held by the servos until the next call."""

    @abc.abstractmethod
    def time(self) -> float:
        """Seconds on the robot's clock (monotonic)."""

    @abc.abstractmethod
    def sleep_until(self, t: float) -> None:
        """Return once ``time() >= t`` (a real robot sleeps; the simulation steps its physics)."""


@dataclasses.dataclass(frozen=True)
class SensorNoise:
    """Sensor errors of the simulated robot (ASSUMED: a MEMS IMU and magnetic encoders)."""

    gyro_std: float = 0.01          # rad/s, white, per sample
    gyro_bias: float = 0.01         # rad/s, constant per episode, uniform +-
    acc_std: float = 0.05           # m/s^2, white
    encoder_std: float = 0.001      # rad, white
    imu_tilt_rad: float = 0.06      # IMU mounting error, uniform +- per axis (training's [P] value)


class SimRobot(RobotInterface):
    """MuJoCo C as the robot. ``reset(seed)`` starts an episode at rest in the "home" keyframe."""

    def __init__(self, bm=None, noise: SensorNoise = SensorNoise(), randomization: Randomization | None = Randomization(),
                 limits: termination.Limits = termination.DEFAULT):
        if bm is None:
            from bruce_rl.model import build

            bm = build()
        from bruce_rl.model import ACTUATORS

        self.bm, self.noise, self.randomization = bm, noise, randomization
        self.model0 = bm.model
        self.actuators = tuple(ACTUATORS)
        self.limits = limits
        m = self.model0
        names = {m.sensor(i).name: i for i in range(m.nsensor)}

        def sl(name):
            i = names[name]
            return slice(int(m.sensor_adr[i]), int(m.sensor_adr[i] + m.sensor_dim[i]))

        self._gyro, self._acc, self._quat = sl("imu_gyro"), sl("imu_acc"), sl("imu_quat")
        self._q = np.array([m.sensor_adr[names[f"{a}_pos"]] for a in self.actuators])
        self._act = np.array([m.actuator(a).id for a in self.actuators])  # targets by name, not index
        self.reset(0)

    def reset(self, seed: int) -> None:
        rng = self.rng = np.random.default_rng(seed)
        m = self.model = copy.copy(self.model0)
        r = self.randomization
        if r is not None:   # the environment's draw (``LocomotionEnv.randomize``), on numpy
            m.body_mass[:], kp = draws.masses_and_gains(r, self.model0.body_mass, self.model0.actuator_gainprm[:, 0],
                                                        rng.uniform, np)
            m.actuator_gainprm[:, 0], m.actuator_biasprm[:, 1] = kp, -kp
        self.data = mujoco.MjData(m)
        mujoco.mj_resetDataKeyframe(m, self.data, m.key("home").id)
        mujoco.mj_forward(m, self.data)
        n = self.noise
        self.gyro_bias = rng.uniform(-n.gyro_bias, n.gyro_bias, 3)
        rv = rng.uniform(-n.imu_tilt_rad, n.imu_tilt_rad, 3)
        tilt = np.zeros(4)
        mujoco.mju_axisAngle2Quat(tilt, rv / max(np.linalg.norm(rv), 1e-12), np.linalg.norm(rv))
        self.imu_rot = np.zeros(9)
        mujoco.mju_quat2Mat(self.imu_rot, tilt)
        self.imu_rot = self.imu_rot.reshape(3, 3)   # IMU frame in the site's frame

    # ------------------------------------------------------------------ RobotInterface
    def read(self) -> SensorReading:
        sd, n, rng = self.data.sensordata, self.noise, self.rng
        to_imu = self.imu_rot.T
        gyro = to_imu @ sd[self._gyro] + self.gyro_bias + rng.normal(0.0, n.gyro_std, 3)
        acc = to_imu @ sd[self._acc] + rng.normal(0.0, n.acc_std, 3)
        q = sd[self._q] + rng.normal(0.0, n.encoder_std, len(self._q))
        return SensorReading(float(self.data.time), gyro, acc, q)

    def send(self, targets: np.ndarray) -> None:
        self.data.ctrl[self._act] = targets

    def time(self) -> float:
        return float(self.data.time)

    def sleep_until(self, t: float) -> None:
        half = 0.5 * self.model.opt.timestep
        while self.data.time < t - half:
            mujoco.mj_step(self.model, self.data)

    # ------------------------------------------------------------------ ground truth (not on hardware)
    def true_quat(self) -> np.ndarray:
        """Orientation of the tilted IMU in the world (wxyz): what the Madgwick filter estimates."""
        site = np.asarray(self.data.sensordata[self._quat])
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, site)
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, (rot.reshape(3, 3) @ self.imu_rot).ravel())
        return q

    def fell(self) -> bool:
        """The training environment's fall test (``termination.fallen`` at ``limits``, gravity from
        the base site's true orientation), or a diverged simulation."""
        return termination.sim_fallen(self.data, self.limits)
