"""Standing survival of an exported policy: on the simulated robot through the runtime, and in the
training environment's evaluation (``training.survival.survival``), for the two figures side by side.

Survival is the share of ``episodes`` that last ``seconds`` without the training's fall criterion
(``env/termination.py``: base below ``min_base_height_m`` or tilted past ``max_tilt_rad``). Both sides run at the same
constant velocity command and take the same seed, which picks each side's own random episodes
(SimRobot's ``seed + i``, the environment's ``PRNGKey(seed)``): the figures compare the same
distribution of episodes, not the same episodes.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from bruce_rl.deploy import policy as deploy_policy
from bruce_rl.deploy.robot import SensorNoise, SimRobot
from bruce_rl.deploy.runtime import GravityWait, PolicyRuntime, run
from bruce_rl.env import termination
from bruce_rl.env.config import Randomization
from bruce_rl.files import UserError


def sim_survival(onnx_path: str | Path, episodes: int, seconds: float, seed: int = 0, backend: str = "onnx",
                 noise: SensorNoise = SensorNoise(), randomization: Randomization | None = Randomization(),
                 limits: termination.Limits | None = None, command=(0.0, 0.0, 0.0), bm=None,
                 wait: GravityWait = GravityWait(), step_in_place: bool = False) -> dict:
    """The runtime driving ``SimRobot`` (MuJoCo C at 500 Hz, model ``bm``, default ``build()``) for
    each episode (seeds ``seed + i``) at a constant velocity ``command``, each episode's ``seconds``
    counted from the start of control (after the wait for gravity, ``wait``); the base's mean
    planar velocity is over the episodes that stay up. ``limits``: the fall test's (default: the
    ones the policy was trained with, from the ONNX metadata; the training default for older files)."""
    pol = deploy_policy.load(onnx_path, backend)
    if step_in_place and not pol.config.step_in_place:
        raise UserError(f"{onnx_path}: --step-in-place needs a policy trained to step in place on order "
                        f"(env.gait_clock=true, env.commands.step_probability > 0); this one was not")
    if limits is None:
        limits = termination.Limits(*pol.config.fall_limits) if pol.config.fall_limits else termination.DEFAULT
    robot = SimRobot(bm=bm, noise=noise, randomization=randomization, limits=limits)
    fell_at, ticks, infer, overruns, velocity, waits = [], 0, [], 0, [], []
    t0 = time.time()
    for i in range(episodes):
        robot.reset(seed + i)
        base = robot.data.joint("floating_base").qpos
        ctl = PolicyRuntime(pol, pol.config, command=command, step_in_place=step_in_place)
        start = []

        def on_tick(r, targets, base=base, start=start):   # the base's position when control starts
            if not start:
                start.append(base[:2].copy())

        log = run(robot, ctl, seconds, stop=robot.fell, on_tick=on_tick, wait=wait)
        waits.append(log.wait_s)
        fell_at.append(log.seconds if log.stopped_early else None)
        if not log.stopped_early:
            velocity.append((base[:2] - start[0]) / log.seconds)
        ticks += log.ticks
        overruns += log.overruns
        infer += ctl.inference_s
    falls = [t for t in fell_at if t is not None]
    return {"where": "runtime + SimRobot (MuJoCo C, 500 Hz)", "backend": backend, "episodes": episodes,
            "seconds": seconds, "seed": seed, "command": [float(c) for c in command], "step_in_place": step_in_place,
            "wait_for_gravity_s": {"mean": float(np.mean(waits)), "max": float(np.max(waits))} if waits else None,
            "mean_velocity_xy_mps": np.mean(velocity, axis=0).tolist() if velocity else None,
            "survival": 1.0 - len(falls) / episodes, "falls": len(falls),
            "mean_time_to_fall_s": float(np.mean(falls)) if falls else None, "control_ticks": ticks,
            "overruns": overruns, "inference_median_ms": float(np.median(infer) * 1e3) if infer else None,
            "wall_s": time.time() - t0}


def fixed_command(commands, command):
    """The environment's ``Commands`` with every draw equal to ``command`` (vx, vy, yaw rate): a
    uniform draw on [c, c] is c, at every reset and resample, whatever the command curriculum's scale."""
    c = [float(v) for v in command]
    if len(c) != 3:
        raise UserError(f"a velocity command is three numbers (vx m/s, vy m/s, yaw rate rad/s), got {list(command)}")
    box = {"vx_mps": (c[0], c[0]), "vy_mps": (c[1], c[1]), "yaw_rate": (c[2], c[2])}
    return dataclasses.replace(commands, **box, **{f"start_{k}": v for k, v in box.items()}, zero_probability=0.0)


def env_survival(policy_folder: str | Path, episodes: int, seconds: float, seed: int = 1234, command=None,
                 step_in_place: bool = False) -> dict:
    """The training environment's evaluation of the JAX policy (its stage's config, ``seconds`` long;
    episodes from ``PRNGKey(seed)``), at the constant ``command`` (vx, vy, yaw rate) where given,
    else at the stage's own random commands; ``step_in_place``: every zero command orders stepping."""
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.policy import load
    from bruce_rl.training.survival import survival

    trained = load(policy_folder)
    meta, cfg = trained.meta, trained.env_config
    cfg = dataclasses.replace(cfg, episode_steps=max(1, int(round(seconds / cfg.control_dt_s))))
    if command is not None:
        cfg = dataclasses.replace(cfg, commands=fixed_command(cfg.commands, command))
    if step_in_place:
        if not cfg.gait_clock:
            raise UserError(f"{policy_folder}: --step-in-place needs a policy with the gait clock (env.gait_clock=true)")
        cfg = dataclasses.replace(cfg, commands=dataclasses.replace(cfg.commands, step_probability=1.0))
    env = LocomotionEnv.from_config(cfg)
    out = survival(env, trained.act, episodes, seed=seed)
    return {"where": f"training env ({meta.get('stage')} stage config, MuJoCo C)", "seed": seed,
            "command": None if command is None else [float(c) for c in command], "step_in_place": step_in_place,
            **out}
