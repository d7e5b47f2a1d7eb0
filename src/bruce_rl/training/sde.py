"""Generalised state-dependent exploration (gSDE; Raffin, Kober & Stulp, CoRL 2021) for the PPO policy.

Brax's policy explores with i.i.d. Gaussian noise on every action, ``a = mu(s) + std * n``. gSDE
draws a noise *matrix* ``theta`` (features x actions, entries ``N(0, sigma_ij^2)``) and keeps it for
``ppo.noise_hold_steps`` steps: ``a = mu(s) + f(s) @ theta``, ``f`` the policy's last hidden layer.
Within a hold the noise is a function of the state, so a robot whose features follow its gait
clock explores a *changed gait* (a longer step at one phase, a later lift at another) that lasts
for the hold, where held i.i.d. noise is a constant offset and per-step noise averages out
through the servos and the action filter. Given ``s``, the action is Gaussian with variance
``sum_i sigma_ij^2 f_i(s)^2`` per action, which is what PPO's ratio and entropy use (as
Stable-Baselines3's gSDE does).

Two choices of ours: ``f`` is the hidden layer divided by its norm (the paper and SB3 use it raw),
so that with every ``sigma_ij`` equal to ``s`` the std of every action is exactly ``s``, whatever
the features' scale: a warm start from a Gaussian policy (``from_gaussian``) keeps its std; and,
as SB3's default, no gradient of the noise reaches the features (``stop_gradient``).

Parameter names match Brax's ``PolicyModuleWithStd`` (``MLP_0`` then ``Dense_0`` for the mean),
so the deterministic policy, its export and the mirror loss read both the same way; the noise
parameter is ``sde_log_std`` in place of ``std_logparam``.
"""

from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from brax.training import networks
from flax import linen

PARAM = "sde_log_std"
_EPS = 1e-6


class StateDependentNoisePolicy(linen.Module):
    """``obs -> (mean, std)``; with ``with_features``, ``(mean, std, features, sigma)``."""

    param_size: int
    hidden_layer_sizes: Sequence[int]
    activation: Callable
    kernel_init: Callable
    mean_kernel_init: Callable
    init_noise_std: float

    @linen.compact
    def __call__(self, obs, with_features: bool = False):
        hidden = networks.MLP(layer_sizes=list(self.hidden_layer_sizes), activation=self.activation,
                              kernel_init=self.kernel_init, activate_final=True)(obs)
        mean = linen.Dense(self.param_size, kernel_init=self.mean_kernel_init)(hidden)
        log_sigma = self.param(PARAM, lambda _, shape: jnp.full(shape, np.log(self.init_noise_std), jnp.float32),
                               (self.hidden_layer_sizes[-1], self.param_size))
        features = jax.lax.stop_gradient(hidden)
        features = features / (jnp.linalg.norm(features, axis=-1, keepdims=True) + _EPS)
        sigma = jnp.exp(log_sigma)
        std = jnp.sqrt(features ** 2 @ sigma ** 2 + _EPS ** 2)
        return (mean, std, features, sigma) if with_features else (mean, std)


def make_policy_network(param_size: int, obs_size: int, preprocess_observations_fn, hidden_layer_sizes,
                        obs_key: str, init_noise_std: float, mean_kernel_init,
                        activation=linen.swish, kernel_init=jax.nn.initializers.lecun_uniform()):
    """A ``brax.training.networks.FeedForwardNetwork`` as Brax's ``make_policy_network`` builds
    one, with gSDE's std; its ``apply(normalizer, params, obs, with_features=False)``."""
    module = StateDependentNoisePolicy(param_size, tuple(hidden_layer_sizes), activation, kernel_init,
                                       mean_kernel_init, init_noise_std)

    def apply(processor_params, policy_params, obs, with_features: bool = False):
        x = preprocess_observations_fn(obs[obs_key], networks.normalizer_select(processor_params, obs_key))
        return module.apply(policy_params, x, with_features)

    def init(key):
        return module.init(key, jnp.zeros((1, obs_size)))

    return networks.FeedForwardNetwork(init=init, apply=apply)


def noise_matrices(keys, sigma):
    """One ``theta ~ N(0, sigma^2)`` per key: ``[n, features, actions]``."""
    return jax.vmap(lambda k: jax.random.normal(k, sigma.shape, sigma.dtype))(keys) * sigma


def sample(policy_network, distribution, params, obs: dict, keys):
    """Actions of a batch of environments, each with its own key (the key of its current hold):
    ``mean + f @ theta``, and the extras Brax's PPO reads (log-probability under the Gaussian
    of the state-dependent std, raw action, distribution parameters)."""
    mean, std, features, sigma = policy_network.apply(*params, obs, with_features=True)
    raw = mean + jnp.einsum("ef,efa->ea", features, noise_matrices(keys, sigma))
    log_prob = distribution.log_prob((mean, std), raw)
    return distribution.postprocess(raw), {"log_prob": log_prob, "raw_action": raw,
                                           "distribution_params": (mean, std)}


def from_gaussian(policy_params: dict, features: int) -> dict:
    """A Brax Gaussian policy's parameters (``std_logparam``) as gSDE's: the same mean network
    and, for every feature, the action's std, so the warm-started policy acts and explores (in
    std) as before."""
    p = dict(policy_params["params"])
    log_std = p.pop("std_logparam")["log_value"]
    p[PARAM] = jnp.broadcast_to(jnp.asarray(log_std, jnp.float32), (features, log_std.shape[-1]))
    return {**policy_params, "params": p}


def with_std(policy_params: dict, std: float) -> dict:
    """gSDE's parameters with every ``sigma_ij`` set to ``std`` (each action's std then ``std``)."""
    p = dict(policy_params["params"])
    p[PARAM] = jnp.full_like(p[PARAM], np.log(std))
    return {**policy_params, "params": p}
