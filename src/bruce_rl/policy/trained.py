"""``load(folder)``: a policy folder (``policy.msgpack`` + ``policy.json``) as a :class:`TrainedPolicy`."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from pathlib import Path


@dataclasses.dataclass(eq=False)
class TrainedPolicy:
    """A loaded policy. ``network``: Brax's PPO networks (``training.ppo.make_networks``);
    ``params``: ``(normalizer, policy_params)``; ``meta``: its ``policy.json``."""

    path: Path
    network: object
    params: tuple
    meta: dict

    @property
    def normalizer(self):
        return self.params[0]

    @property
    def policy_params(self):
        return self.params[1]

    @property
    def stage(self) -> str | None:
        return self.meta.get("stage")

    # Both are built on first use: export reads only the parameters and the raw ``meta["env"]``.
    @functools.cached_property
    def env_config(self):
        """The ``EnvConfig`` the policy was trained with (``meta["env"]``), on BRUCE's own sole:
        training wheels (``model.sole_extension_m``) come off wherever a trained policy runs
        (evaluation, play, deployment), so it is never judged on a robot with longer feet; and so
        does the propelling assistant (``assist_gain``), and the kicks are the stage's, without the
        per-environment levels of their training curriculum (``disturbances.kick_level_*``), the
        trigger its own (no ``gait.trigger_teacher``); its
        episodes start in the standing keyframe (no ``start_states``)."""
        from bruce_rl.config_io import from_dict
        from bruce_rl.env.config import EnvConfig

        cfg = from_dict(EnvConfig, self.meta["env"])
        return dataclasses.replace(cfg.without_training_aids(), model=dataclasses.replace(cfg.model, sole_extension_m=0.0))

    @functools.cached_property
    def act(self) -> Callable:
        """Jitted ``obs [..., obs_size] -> action`` of the policy's mode (``ppo.deterministic_policy``);
        also traceable inside a caller's own ``jit``/``scan``."""
        import jax

        from bruce_rl.training.ppo import deterministic_policy

        return jax.jit(deterministic_policy(self.network, self.params))


def load(path: str | Path) -> TrainedPolicy:
    """The policy of a folder (or its ``policy.msgpack``), format, checksum and shapes checked
    (``training.checkpoint.load_policy``, the reader of the format training writes)."""
    from bruce_rl.training.checkpoint import load_policy

    network, params, meta = load_policy(path)
    return TrainedPolicy(Path(path), network, params, meta)
