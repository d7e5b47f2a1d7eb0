"""``bruce-rl bench balance``: how hard a stage's disturbances are, and what limits a policy there.

Survival of simple controllers under one stage's full disturbances (randomisation, latency,
noise, kicks), in MuJoCo C, every controller on the same episodes (same seeds):

* ``zero``: the zero action, the servos holding the nominal pose;
* ``zero+noise(s)``: the same with i.i.d. Gaussian actions of std ``s`` (action units), what the
  training policy's exploration adds at ``ppo.init_noise_std = s``;
* ``capture-point(k)``: ankle feedback ``a = k (xi_x - p_x)`` on the instantaneous capture point
  ``xi = p_com + v_com / omega_0`` from the simulator's true CoM state. Not deployable (no real
  sensor gives it) and not tuned beyond a gain sweep: a reference for what an ankle strategy
  reaches when the state is known, against the policy, which sees only the paper's observation;
* ``policy``: a trained policy (``--policy DIR``), deterministic;
* ``linear fit(H)`` (``fit_frames``): how much of the capture-point feedback the policy's own
  observation carries. Its ankle action is recorded with the observation (``H`` frames, without
  the last action, which only copies the previous command) over ``fit_seconds`` under that
  controller; a least-squares fit gives R^2, and the fitted linear map is run as a policy.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np


def run(stage: str = "kicks", episodes: int = 64, seconds: float = 10.0, noise: tuple[float, ...] = (0.01, 0.03),
        gains: tuple[float, ...] = (5.0, 10.0, 20.0), policy_dir: str | None = None, seed: int = 0,
        fit_frames: tuple[int, ...] = (), fit_gain: float = 10.0, fit_seconds: float = 8.0,
        settings: tuple[str, ...] = (), progress: Callable[[str], None] = print) -> dict:
    """``settings``: environment overrides as for training, ``("env.disturbances.obs_noise=0", ...)``."""
    import jax
    import jax.numpy as jnp

    from bruce_rl.env import rewards
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.model import ACTUATORS

    cfg, steps = _config(stage, episodes, seconds, fit_frames, settings)
    env = LocomotionEnv.from_config(cfg, engine="mujoco")
    ankles = jnp.asarray([ACTUATORS.index(f"ankle_motor_{s}") for s in "rl"])
    zeros = jnp.zeros((episodes, env.action_size))

    def capture_point_error(state):
        com, vel, height, support = jax.vmap(env.balance_state)(state.physics.sensordata)
        return jax.vmap(rewards.capture_point_xy)(com, vel, height)[:, 0] - support[:, 0]

    controllers = _controllers(env, zeros, ankles, capture_point_error, noise, gains, policy_dir)
    progress(f"stage {stage}: {episodes} episodes x {seconds:g} s per controller, MuJoCo C")
    r2_of = {}
    if fit_frames:
        fits = _linear_fits(env, cfg, fit_frames, fit_gain, fit_seconds, capture_point_error, ankles, episodes,
                            seed, progress)
        for h, (w, keep, r2) in fits.items():
            controllers[f"linear fit({h})"] = (
                lambda state, key, w=w, keep=keep: zeros.at[:, ankles].set((state.obs[:, keep] @ w[:-1] + w[-1])[:, None]))
            r2_of[f"linear fit({h})"] = r2
    rows = []
    for name, ctl in controllers.items():
        row = _survival(env, cfg, ctl, name, episodes, steps, seed)
        if name in r2_of:
            row["r2"] = r2_of[name]
        rows.append(row)
        ttf = "-" if row["mean_time_to_fall_s"] is None else f"{row['mean_time_to_fall_s']:.1f} s"
        r2 = f"   R^2 {row['r2']:.2f}" if "r2" in row else ""
        progress(f"  {name:<22} survival {row['survival']:6.1%}   mean time to fall {ttf:>7}   "
                 f"({row['wall_s']:.0f} s wall){r2}")
    return {"stage": stage, "settings": list(settings), "episodes": episodes, "seconds": seconds, "seed": seed,
            "rows": rows}


def _config(stage: str, episodes: int, seconds: float, fit_frames: tuple[int, ...], settings: tuple[str, ...]):
    """The stage's environment configuration with ``settings``, episodes as long as the window, and
    the window's control steps; bad arguments refused."""
    from bruce_rl.files import UserError
    from bruce_rl.training.config import TrainConfig, apply_overrides, env_config

    if episodes < 1 or seconds <= 0:
        raise UserError(f"--episodes must be >= 1 and --seconds > 0, got {episodes} and {seconds}")
    bad = [s for s in settings if not s.startswith("env.")]
    if bad:
        raise UserError(f"bench balance takes environment settings only (env.KEY=VALUE), got {', '.join(bad)}")
    base = env_config(apply_overrides(TrainConfig(), list(settings)), stage)
    if fit_frames and (min(fit_frames) < 1 or max(fit_frames) > base.history):
        raise UserError(f"--fit-frames {list(fit_frames)}: each must be from 1 to the observation's history, "
                        f"{base.history} frames")
    steps = int(round(seconds / base.control_dt_s))
    return dataclasses.replace(base, episode_steps=steps + 1), steps  # no timeout inside the window


def _controllers(env, zeros, ankles, capture_point_error, noise, gains, policy_dir) -> dict[str, Callable]:
    """``{name: (state, key) -> actions}``: zero, noisy zero, capture-point feedback and, given one, the policy."""
    import jax

    from bruce_rl.files import UserError

    def capture_point(k):
        return lambda state, key: zeros.at[:, ankles].set((k * capture_point_error(state))[:, None])

    controllers: dict[str, Callable] = {"zero": lambda state, key: zeros}
    for s in noise:
        controllers[f"zero+noise({s:g})"] = lambda state, key, s=s: s * jax.random.normal(key, zeros.shape)
    for k in gains:
        controllers[f"capture-point({k:g})"] = capture_point(k)
    if policy_dir is not None:
        from bruce_rl.policy import load

        trained = load(policy_dir)
        meta = trained.meta
        if meta["observation_size"] != env.observation_size:
            raise UserError(f"{policy_dir} takes observations of size {meta['observation_size']}, this stage's "
                             f"environment gives {env.observation_size}: evaluate it on the configuration it was trained on "
                             f"(its gyro setting: --set env.gyro={meta['env'].get('gyro', 'yaw')})")
        controllers["policy"] = lambda state, key: trained.act(state.obs)
    return controllers


def _survival(env, cfg, ctl: Callable, name: str, episodes: int, steps: int, seed: int) -> dict:
    """One controller's row: survival over ``steps`` control steps of the same seeded episodes."""
    import jax

    reset, step = env.batched
    act = jax.jit(ctl)
    state = reset(jax.random.split(jax.random.PRNGKey(seed), episodes))
    key = jax.random.PRNGKey(seed + 1)
    fell_at = np.full(episodes, -1)
    t0 = time.time()
    for i in range(steps):
        key, k = jax.random.split(key)
        state = step(state, act(state, k))
        fell = np.asarray(state.metrics["fell"]) > 0
        fell_at[(fell_at < 0) & fell] = i + 1
    ok = fell_at < 0
    return {"controller": name, "survival": float(ok.mean()), "falls": int((~ok).sum()),
            "mean_time_to_fall_s": float(fell_at[~ok].mean() * cfg.control_dt_s) if (~ok).any() else None,
            "wall_s": time.time() - t0}


def _linear_fits(env, cfg, frames, gain, seconds, error, ankles, episodes, seed, progress):
    """``{H: (weights, observation indices, R^2)}``: least squares of the capture-point feedback's
    ankle action on H frames of the policy's observation, recorded under that feedback."""
    import jax
    import jax.numpy as jnp

    F = env.layout.size
    nu = env.action_size
    reset, step = env.batched
    zeros = jnp.zeros((episodes, nu))
    u_fn = jax.jit(lambda state: gain * error(state))
    state = reset(jax.random.split(jax.random.PRNGKey(seed + 100), episodes))
    X, Y = [], []
    progress(f"  recording capture-point({gain:g}) for {seconds:g} s to fit the observation ...")
    for _ in range(int(round(seconds / cfg.control_dt_s))):
        u = u_fn(state)
        X.append(np.asarray(state.obs))
        Y.append(np.asarray(u))
        state = step(state, zeros.at[:, ankles].set(u[:, None]))
    X, Y = np.concatenate(X).astype(np.float64), np.concatenate(Y).astype(np.float64)
    out = {}
    for h in frames:
        # each frame without its last action (its final nu entries)
        keep = np.concatenate([np.arange(i * F, (i + 1) * F - nu) for i in range(h)])
        A = np.concatenate([X[:, keep], np.ones((len(X), 1))], axis=1)
        w, *_ = np.linalg.lstsq(A, Y, rcond=None)
        r2 = float(1.0 - np.mean((A @ w - Y) ** 2) / np.var(Y))
        out[h] = (jnp.asarray(w, jnp.float32), jnp.asarray(keep), r2)
    return out
