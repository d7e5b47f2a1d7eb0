"""Standing survival of an exported policy: on the simulated robot through the runtime, and in the
training environment's evaluation (``training.evaluate.survival``), for the two figures side by side.

Survival is the share of ``episodes`` that last ``seconds`` without the training's fall criterion
(base below ``min_base_height_m`` or tilted past ``max_tilt_rad``).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from bruce_rl.deploy import policy as deploy_policy
from bruce_rl.deploy.robot import SensorNoise, SimRobot
from bruce_rl.deploy.runtime import Controller, run
from bruce_rl.env.config import Randomization


def sim_survival(onnx_path: str | Path, episodes: int, seconds: float, seed: int = 0, backend: str = "onnx",
                 noise: SensorNoise = SensorNoise(), randomization: Randomization | None = Randomization(),
                 limits: tuple[float, float] = (0.2, 1.0), command=(0.0, 0.0, 0.0)) -> dict:
    """The runtime driving ``SimRobot`` (MuJoCo C at 500 Hz) for each episode (seeds ``seed + i``) at a
    constant velocity ``command``; the base's mean planar velocity is over the episodes that stay up."""
    pol = deploy_policy.load(onnx_path, backend)
    robot = SimRobot(noise=noise, randomization=randomization, min_base_height_m=limits[0], max_tilt_rad=limits[1])
    fell_at, ticks, infer, overruns, velocity = [], 0, [], 0, []
    t0 = time.time()
    for i in range(episodes):
        robot.reset(seed + i)
        base = robot.data.joint("floating_base").qpos
        start = base[:2].copy()
        ctl = Controller(pol, pol.config, command=command)
        log = run(robot, ctl, seconds, stop=robot.fell)
        fell_at.append(log.seconds if log.stopped_early else None)
        if not log.stopped_early:
            velocity.append((base[:2] - start) / log.seconds)
        ticks += log.ticks
        overruns += log.overruns
        infer += ctl.inference_s
    falls = [t for t in fell_at if t is not None]
    return {"where": "runtime + SimRobot (MuJoCo C, 500 Hz)", "backend": backend, "episodes": episodes,
            "seconds": seconds, "command": [float(c) for c in command],
            "mean_velocity_xy_mps": np.mean(velocity, axis=0).tolist() if velocity else None,
            "survival": 1.0 - len(falls) / episodes, "falls": len(falls),
            "mean_time_to_fall_s": float(np.mean(falls)) if falls else None, "control_ticks": ticks,
            "overruns": overruns, "inference_median_ms": float(np.median(infer) * 1e3) if infer else None,
            "wall_s": time.time() - t0}


def env_survival(policy_folder: str | Path, episodes: int, seconds: float, seed: int = 1234) -> dict:
    """The training environment's evaluation of the JAX policy (its stage's config, ``seconds`` long)."""
    from bruce_rl.env.config import EnvConfig
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.model import BuildOptions, build
    from bruce_rl.training import checkpoint, ppo
    from bruce_rl.training.config import from_dict
    from bruce_rl.training.evaluate import survival

    network, params, meta = checkpoint.load_policy(policy_folder)
    cfg = from_dict(EnvConfig, meta["env"])
    cfg = dataclasses.replace(cfg, episode_steps=max(1, int(round(seconds / cfg.control_dt_s))))
    env = LocomotionEnv(build(BuildOptions(terrain=cfg.terrain)), cfg)
    out = survival(env, ppo.deterministic_policy(network, params), episodes, seed=seed)
    return {"where": f"training env ({meta.get('stage')} stage config, MuJoCo C)", **out}
