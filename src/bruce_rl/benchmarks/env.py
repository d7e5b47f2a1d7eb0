"""``bruce-rl bench env``: control steps per second of the whole environment vs bare stepping.

The environment (``env/locomotion.py``: delays, filters, kicks, randomisation, observation,
rewards, resets) runs ``steps`` control steps of ``envs`` environments under ``jit(vmap(step))``
with zero actions; the reference is bare ``mujoco.batch`` stepping of the same model with the
same substeps and no environment logic (``bench sim``'s runner). The ratio is the environment's
efficiency (goal >= 0.8 on MuJoCo C).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def run(engine: str = "mujoco", envs: int = 256, steps: int = 100, repeats: int = 3,
        progress: Callable[[str], None] = print) -> dict:
    import jax
    import jax.numpy as jnp

    from bruce_rl.benchmarks import sim
    from bruce_rl.env.config import EnvConfig
    from bruce_rl.env.locomotion import LocomotionEnv

    cfg = EnvConfig()
    env = LocomotionEnv.from_config(cfg, engine=engine)
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))

    def rollout(s):
        return jax.lax.scan(lambda s, _: (step(s, jnp.zeros((envs, env.action_size))), None), s, None, length=steps)[0]

    roll = jax.jit(rollout)
    progress(f"engine {engine}: {envs} envs x {steps} control steps ({cfg.substeps} substeps each); compiling ...")
    state = reset(jax.random.split(jax.random.PRNGKey(0), envs))
    start = time.perf_counter()
    jax.block_until_ready(roll(state).obs)
    compile_s = time.perf_counter() - start
    env_walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(roll(state).obs)
        env_walls.append(time.perf_counter() - start)
    result = {"engine": engine, "envs": envs, "steps": steps, "substeps": cfg.substeps, "compile_s": compile_s,
              "env_control_steps_per_s": envs * steps / float(np.median(env_walls))}
    if engine == "mujoco":
        actions = np.broadcast_to(env.bm.q_nom, (steps, envs, env.action_size)).astype(np.float64)
        prep = sim.prepare_mujoco(env.model, actions, cfg.substeps)
        bare = float(np.median([prep.run()[0] for _ in range(repeats)]))
        result["bare_control_steps_per_s"] = envs * steps / bare
        result["ratio"] = result["env_control_steps_per_s"] / result["bare_control_steps_per_s"]
    progress(f"environment: {result['env_control_steps_per_s']:,.0f} control steps/s"
             + (f"; bare mujoco.batch: {result['bare_control_steps_per_s']:,.0f}; ratio {result['ratio']:.2f}"
                if "ratio" in result else ""))
    return result
