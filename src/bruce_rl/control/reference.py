"""Record the gait reference of the walk stage from the model-based controller (env/gait_reference.py).

The controller steps on the closed-chain model (torque-source motors, 500 Hz) with its nominal
step time set to half a gait-clock period, so one stride of both feet takes one clock cycle. Every
control period (20 ms) the motor positions are sampled with the phase of the right foot: swing
for φ in [0, π) (the controller's left stance), stance for [π, 2π), each half spanned by the
current step's elapsed fraction of its planned duration. A Fourier series fitted to the samples
(after the start-up and ``settle_s``) is the reference, less its mean.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from bruce_rl.files import UserError
from bruce_rl.control.controller import Controller, ControllerConfig
from bruce_rl.control.closed_loop import make_sim
from bruce_rl.env import gait_reference, termination
from bruce_rl.model.builder import ACTUATORS


def record(frequency_hz: float = 1.9, command=(0.0, 0.0, 0.0), seconds: float = 8.0, settle_s: float = 1.0,
           harmonics: int = 4, control_dt_s: float = 0.02, progress: bool = True) -> gait_reference.GaitReference:
    if frequency_hz <= 0:
        raise UserError(f"the gait frequency must be > 0 Hz, got {frequency_hz}")
    base = ControllerConfig()
    step_s = 0.5 / frequency_hz
    pc = base.planner
    if not pc.step_time_min_s <= step_s <= pc.step_time_max_s:
        raise UserError(f"{frequency_hz} Hz needs steps of {step_s:.3f} s, outside the planner's "
                        f"[{pc.step_time_min_s}, {pc.step_time_max_s}] s: choose a frequency in "
                        f"[{0.5 / pc.step_time_max_s:.2f}, {0.5 / pc.step_time_min_s:.2f}] Hz")
    cfg = dataclasses.replace(base, planner=dataclasses.replace(pc, step_time_s=step_s))
    model, data = make_sim()
    ctl = Controller(cfg).reset(model, data)
    every = int(round(control_dt_s / model.opt.timestep))
    sensors = [data.sensor(f"{a}_pos") for a in ACTUATORS]
    start = cfg.stand_time_s + cfg.shift_time_s + settle_s
    phases, qs = [], []
    for k in range(int(round(seconds / model.opt.timestep))):
        data.ctrl[:] = ctl.control(model, data, command)
        mujoco.mj_step(model, data)
        if termination.sim_fallen(data, termination.DEFAULT):
            raise RuntimeError(f"the controller fell at t = {data.time:.2f} s while recording at {frequency_hz} Hz: "
                               "try a frequency nearer its stock 2.08 Hz (0.24 s steps)")
        if (k + 1) % every == 0 and ctl.phase == "walk" and data.time >= start:
            frac = min(ctl.step_t / ctl.plan.duration, 1.0)
            swing_right = ctl.stance == "l"
            phases.append(np.pi * frac + (0.0 if swing_right else np.pi))
            qs.append([s.data[0] for s in sensors])
        if progress and (k + 1) % int(round(2.0 / model.opt.timestep)) == 0:
            print(f"  recording: t = {data.time:4.1f} s, {ctl.steps_taken} steps, {len(phases)} samples", flush=True)
    coefficients, mean = gait_reference.fit(np.array(phases), np.array(qs), harmonics)
    source = {"controller": "bruce_rl.control (footstep QP + whole-body QP, 500 Hz, closed-chain model)",
              "command": list(map(float, command)), "step_time_s": step_s, "seconds": seconds,
              "samples": len(phases), "steps": ctl.steps_taken,
              "mean_posture_offset": [float(v) for v in mean]}
    return gait_reference.GaitReference(float(frequency_hz), coefficients, tuple(ACTUATORS), source)
