"""Run the controller against MuJoCo C: one control step per physics step (500 Hz)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import mujoco
import numpy as np

from bruce_rl.control.controller import Controller, ControllerConfig, torque_actuated
from bruce_rl.control.estimator import EstimateError, EstimatorConfig, SensedState, SensorNoise
from bruce_rl.env import termination
from bruce_rl.model import BuildOptions, build


@dataclasses.dataclass
class RunResult:
    seconds: float
    fell_at: float | None
    steps: int
    distance_m: float
    mean_forward_speed: float          # over the walking phase
    peak_forward_speed: float          # best 1-s window of CoM forward speed (not the last 1 s before a fall)
    compute_ms_mean: float
    compute_ms_p99: float
    compute_ms_max: float
    # ticks whose QP had no solution and fell back (planner: the last plan; wbc: the last torques)
    planner_fallbacks: int = 0
    wbc_fallbacks: int = 0
    # with the estimator: its error against the simulator's truth over the run (RMS, max)
    state: str = "true"                 # true (the simulator's state) | estimated (IMU + encoders)
    estimate_tilt_deg_rms: float | None = None
    estimate_tilt_deg_max: float | None = None
    estimate_velocity_rms: float | None = None     # m/s, base linear velocity (world)
    estimate_velocity_max: float | None = None


def make_sim(options: BuildOptions | None = None, keyframe: str = "home") -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The all-closed model (default) with torque-source motors, reset to ``keyframe``."""
    model = torque_actuated(build(options or BuildOptions()).model)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(keyframe).id)
    return model, data


def run(seconds: float, command: Callable[[float], tuple[float, float, float]] | tuple = (0.0, 0.0, 0.0),
        config: ControllerConfig = ControllerConfig(), progress: bool = True,
        limits: termination.Limits = termination.DEFAULT,
        model: mujoco.MjModel | None = None, data: mujoco.MjData | None = None,
        frames: list | None = None, estimator: EstimatorConfig | None = None,
        noise: SensorNoise = SensorNoise()) -> RunResult:
    """Run the controller for ``seconds`` or until it falls (the environment's test at ``limits``);
    ``frames``: a list that receives qpos at 50 Hz (videos). ``estimator``: control on the state
    estimated from the IMU and encoders with ``noise`` (estimator.py) instead of the simulator's."""
    if model is None:
        model, data = make_sim()
    cmd_fn = command if callable(command) else (lambda t, c=tuple(command): c)
    mujoco.mj_forward(model, data)
    if estimator is not None:
        sensed = SensedState(model, data, estimator, noise)
        errors = EstimateError(model)
    ctl = Controller(config).reset(model, sensed.seen if estimator is not None else data)
    dt = model.opt.timestep
    n = int(round(seconds / dt))
    times = np.zeros(n)
    com_x = np.zeros(n)
    fell = None
    walk_start = None
    x_walk0 = 0.0
    k = 0
    base = data.joint("floating_base").qpos   # a view: position x y z, quaternion
    for k in range(n):
        if estimator is None:
            data.ctrl[:] = ctl.control(model, data, cmd_fn(data.time))
        else:
            seen = sensed.update(data, ctl.stance_feet)
            data.ctrl[:] = ctl.control(model, seen, cmd_fn(data.time), touch=sensed.touch())
            sensed.applied(ctl)
            errors.add(seen, data)
        times[k] = ctl.last_compute_s
        com_x[k] = ctl.last["rs"].com[0]
        if walk_start is None and ctl.phase == "walk":
            walk_start, x_walk0 = k, com_x[k]
        mujoco.mj_step(model, data)
        if frames is not None and k % int(round(0.02 / dt)) == 0:
            frames.append(data.qpos.copy())
        if termination.sim_fallen(data, limits):
            fell = float(data.time)
            break
        if progress and k % int(5.0 / dt) == 0 and k > 0:
            print(f"  t={data.time:6.1f} s  steps={ctl.steps_taken:4d}  base=({base[0]:+.3f}, {base[1]:+.3f}, "
                  f"{base[2]:.3f})  cmd={np.round(cmd_fn(data.time), 3).tolist()}  "
                  f"compute={1e3 * times[:k].mean():.2f} ms", flush=True)
    m = k + 1
    win = int(1.0 / dt)
    # the peak excludes the last second before a fall (a falling CoM is fast but not walking)
    m_ok = m - win if fell is not None else m
    speeds = (com_x[win:m_ok] - com_x[:m_ok - win]) / 1.0 if m_ok > win else np.zeros(1)
    t_walk = (m - (walk_start or m)) * dt
    ts = times[:m] * 1e3
    return RunResult(seconds=m * dt, fell_at=fell, steps=ctl.steps_taken,
                     distance_m=float(com_x[m - 1] - x_walk0),
                     mean_forward_speed=float((com_x[m - 1] - x_walk0) / t_walk) if t_walk > 0 else 0.0,
                     peak_forward_speed=float(speeds.max()) if len(speeds) else 0.0,
                     compute_ms_mean=float(ts.mean()), compute_ms_p99=float(np.percentile(ts, 99)),
                     compute_ms_max=float(ts.max()),
                     planner_fallbacks=sum(ctl.fallbacks["planner"].values()),
                     wbc_fallbacks=sum(ctl.fallbacks["wbc"].values()),
                     **({"state": "estimated", **errors.summary()} if estimator is not None else {}))

