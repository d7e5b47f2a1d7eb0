"""The project's PPO learner (``training.ppo.Learner``, Brax's loss, GAE, normaliser, adaptive KL)
learns a task small enough to learn in seconds, and does not when the policy gradient's sign is
flipped: a learner that "trains" without learning fails here.

The task, a 2-D point mass steered to the origin, is solved by hand: from x the best action
is a = -x / 0.5 clipped to [-1, 1] (one step of 0.5 a reaches the origin), so the optimum's
return is known and the zero action's is computable, independently of the learner.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bruce_rl.training import ppo
from bruce_rl.training.config import PPOConfig

STEPS = 10       # episode length
GAIN = 0.5       # x' = x + GAIN * clip(a, -1, 1)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _State:
    x: jax.Array
    t: jax.Array
    key: jax.Array
    obs: jax.Array
    privileged: jax.Array
    reward: jax.Array
    done: jax.Array
    truncated: jax.Array
    metrics: dict


class PointMass:
    """The interface ``Learner`` uses of ``LocomotionEnv``: pure ``reset``/``step``, sizes, auto-reset."""

    observation_size = privileged_size = action_size = 2

    def _start(self, key, t=0):
        key, k = jax.random.split(key)
        x = jax.random.uniform(k, (2,), minval=-1.0, maxval=1.0)
        return x, key

    def _state(self, x, t, key, reward, done, truncated):
        m = {"fell": jnp.zeros(()), "diverged": jnp.zeros(()), "episode_length": t.astype(jnp.float32),
             "reward/distance": reward}
        return _State(x, t, key, x, x, reward, done, truncated, m)

    def reset(self, key):
        x, key = self._start(key)
        z = jnp.zeros(())
        return self._state(x, jnp.zeros((), jnp.int32), key, z, z, z)

    def step(self, s: _State, action):
        x = s.x + GAIN * jnp.clip(action, -1.0, 1.0)
        reward = -jnp.linalg.norm(x)
        t = s.t + 1
        done = t >= STEPS
        x0, key = self._start(s.key)
        x = jnp.where(done, x0, x)
        f = jnp.float32
        return self._state(x, jnp.where(done, 0, t), key, reward, done.astype(f), done.astype(f))


CFG = PPOConfig(num_envs=32, unroll_length=STEPS, batch_size=32, num_minibatches=4, num_updates_per_batch=4,
                policy_hidden=(32, 32), value_hidden=(32, 32), init_noise_std=0.5, learning_rate=3e-3,
                learning_rate_schedule="NONE", seed=0)
ITERATIONS = 25


def _evaluate(learner, ts, episodes=256) -> float:
    """Mean return of the deterministic policy (its mean action) over fresh episodes."""
    act = jax.jit(ppo.deterministic_policy(learner.network, (ts.normalizer_params, ts.params.policy)))
    env = PointMass()
    s = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(7), episodes))
    total = jnp.zeros(episodes)
    for _ in range(STEPS):
        s = jax.vmap(env.step)(s, act(s.obs))
        total = total + s.reward
    return float(total.mean())


def _train(flip: bool, monkeypatch) -> tuple[float, float]:
    if flip:
        original = ppo.ppo_losses.compute_ppo_loss

        def flipped(*args, **kwargs):
            total, metrics = original(*args, **kwargs)
            return total - 2.0 * metrics["policy_loss"], metrics   # the surrogate's gradient, reversed

        monkeypatch.setattr(ppo.ppo_losses, "compute_ppo_loss", flipped)
    learner = ppo.Learner(PointMass(), CFG)
    ts = learner.init(CFG.seed)
    before = _evaluate(learner, ts)
    rts = learner.replicate(ts)
    env_state = learner.reset_envs(jax.random.PRNGKey(1))
    for _ in range(ITERATIONS):
        rts, env_state, _ = learner.iteration(rts, env_state)
    return before, _evaluate(learner, learner.unreplicate(rts))


def _zero_action_return(episodes=100_000) -> float:
    """Never moving: every step costs |x0| with x0 uniform in the square."""
    x = np.random.default_rng(0).uniform(-1, 1, (episodes, 2))
    return -STEPS * float(np.linalg.norm(x, axis=1).mean())        # -10 x 0.765 = -7.65


def _optimal_return(episodes=100_000) -> float:
    """One step reaches the origin when |x_i| <= GAIN in both axes; else the clipped steps."""
    x = np.random.default_rng(0).uniform(-1, 1, (episodes, 2))
    total = np.zeros(episodes)
    for _ in range(STEPS):
        x = x + GAIN * np.clip(-x / GAIN, -1, 1)
        total -= np.linalg.norm(x, axis=1)
    return float(total.mean())


def test_ppo_learns_the_point_mass_and_fails_with_the_gradient_reversed(monkeypatch):
    zero, best = _zero_action_return(), _optimal_return()
    before, after = _train(False, monkeypatch)
    assert before == pytest.approx(zero, abs=0.5)         # the near-zero first policy does (almost) nothing
    # learned: at least 80 % of the way from doing nothing to the optimum
    assert after > zero + 0.8 * (best - zero), (before, after, zero, best)
    _, reversed_ = _train(True, monkeypatch)
    assert reversed_ < before, (before, reversed_)         # ascending the loss makes the policy worse
