"""Latency of the paper's Table "Parameter specifications": observation and action delays.

* Action delay: ``Uniform{0, 1, 2}`` control steps (0-40 ms at 50 Hz), drawn per episode. The
  actions of the last ``max_delay + 1`` steps are kept in a ring buffer; the one applied is the
  action of ``delay`` steps ago.
* Observation delay: ``N(0, (10 ms)^2)`` on the 20 ms step, its magnitude clipped to one step,
  drawn per step; the observation is interpolated between the last two control steps' readings.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def action_buffer_init(action0: jnp.ndarray, max_delay: int) -> jnp.ndarray:
    """Buffer ``[max_delay + 1, nu]`` holding ``action0`` everywhere; row 0 is the newest."""
    return jnp.broadcast_to(action0, (max_delay + 1, *jnp.shape(action0)))


def action_buffer_push(buffer: jnp.ndarray, action: jnp.ndarray, delay: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Push this step's action; return ``(buffer', the action issued `delay` steps ago)``."""
    buffer = jnp.concatenate([action[None], buffer[:-1]], axis=0)
    return buffer, buffer[delay]


def lowest_share(key: jax.Array, top: int, scale=1.0) -> jnp.ndarray:
    """An integer uniform in ``{0, ..., top}``; below ``scale`` 1 (a randomisation curriculum),
    uniform in its lowest ``scale x top + 1`` values instead (0 alone at scale 0)."""
    scale = jnp.asarray(scale, jnp.float32)
    low = jnp.minimum(jnp.floor(jax.random.uniform(key) * (scale * top + 1.0)).astype(jnp.int32), top)
    return jnp.where(scale >= 1.0, jax.random.randint(key, (), 0, top + 1), low)


def sample_action_delay(key: jax.Array, max_delay: int, scale=1.0) -> jnp.ndarray:
    """Steps of action delay, Uniform{0, ..., max_delay} ([P] "Latency"; ``lowest_share``)."""
    return lowest_share(key, max_delay, scale)


def sample_observation_delay(key: jax.Array, std_s: float, step_s: float, scale=1.0) -> jnp.ndarray:
    """Delay in seconds: ``|N(0, (scale x std)^2)|`` clipped to one control step."""
    return jnp.minimum(jnp.abs(std_s * jax.random.normal(key, ())) * scale, step_s)


def delayed_observation(obs_now: jnp.ndarray, obs_previous: jnp.ndarray, delay_s: jnp.ndarray,
                        step_s: float) -> jnp.ndarray:
    """Reading ``delay_s`` in the past, linear between the previous and the current control step."""
    w = delay_s / step_s
    return (1.0 - w) * obs_now + w * obs_previous
