"""Which gait does a stage's reward prefer? Each policy runs with its own observation and actions
and is scored by one reward: the stage of a training configuration (``--config``, ``--set``), on
that configuration's randomisation, latency and disturbances, with fixed commands held from rest.

    python scripts/reward_probe.py --config configs/walk_nominal.json policies/walk policies/step

Prints, per policy and command, the mean base vx, falls, the reward per control step (before dt)
and each term above 0.005 in magnitude, over the steps after the first second
(docs/training.md, "Is it the reward, the randomisation or the exploration?").
"""

from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from bruce_rl.env import rewards
from bruce_rl.env.locomotion import LocomotionEnv
from bruce_rl.policy.trained import load
from bruce_rl.training.config import env_config, load as load_config

COMMANDS = (((0.2, 0.0, 0.0), False), ((0.1, 0.0, 0.0), False), ((0.0, 0.0, 0.0), True), ((0.0, 0.0, 0.0), False))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policies", nargs="+", help="policy folders")
    p.add_argument("--config", help="training configuration JSON (the reward and conditions)")
    p.add_argument("--set", action="append", default=[], help="override a setting, as in bruce-rl train")
    p.add_argument("--stage", default="walk")
    p.add_argument("--robots", type=int, default=8)
    p.add_argument("--seconds", type=float, default=5.0)
    a = p.parse_args()
    test = env_config(load_config(a.config, a.set), a.stage)
    for path in a.policies:
        trained = load(path)
        cfg = dataclasses.replace(trained.env_config, reward_scales=test.reward_scales, reward_shape=test.reward_shape,
                                  randomization=test.randomization, latency=test.latency,
                                  disturbances=test.disturbances, terrain=test.terrain,
                                  commands=dataclasses.replace(trained.env_config.commands, resample_steps=10**6))
        env = LocomotionEnv.from_config(cfg)
        _, step = env.batched
        steps, n = int(round(a.seconds / cfg.control_dt_s)), a.robots
        for command, order in COMMANDS:
            keys = jax.random.split(jax.random.PRNGKey(7), 2 * n)
            s = env.batched_start(keys[:n], jax.vmap(env.randomize)(keys[n:]),
                                  jnp.tile(jnp.asarray(command, jnp.float32), (n, 1)), jnp.full(n, order))
            s = dataclasses.replace(s, kick_scale=jnp.zeros(n))
            terms, vx, fell = {t: [] for t in rewards.TERMS}, [], np.zeros(n, bool)
            for i in range(steps):
                s = step(s, trained.act(s.obs))
                fell |= np.asarray(s.metrics["fell"]) > 0
                if i * cfg.control_dt_s >= 1.0:
                    for t in rewards.TERMS:
                        terms[t].append(np.asarray(s.metrics[f"reward/{t}"]))
                    vx.append(np.asarray(env.base_velocity(np.asarray(s.physics.sensordata).T)).T[:, 0])
            mean = {t: float(np.mean(v)) for t, v in terms.items()}
            label = "step in place" if order else f"vx {command[0]:g}"
            print(f"{path}  {label:13s} vx {np.mean(vx):+.3f}  falls {fell.sum()}/{n}  reward {sum(mean.values()):+.3f} | "
                  + " ".join(f"{t}={v:+.3f}" for t, v in mean.items() if abs(v) > 0.005), flush=True)


if __name__ == "__main__":
    main()
