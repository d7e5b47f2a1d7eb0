"""A trained policy folder, loaded: the one way in for everything that runs a trained policy.

``load(folder)`` -> :class:`TrainedPolicy`: the network and its parameters (normaliser + policy
network), the jitted deterministic action ``obs -> action``, the environment configuration the
policy was trained on and the rest of its ``policy.json``. ``play`` runs one in the environment
for ``bruce-rl play``.

Layer: above ``env`` and ``training`` (the network is the learner's, training/ppo.py, and the
file format is training/checkpoint.py's, which writes it), below ``evaluation``, ``deploy`` and
``benchmarks``, which all load policies through here.
"""

from bruce_rl.policy.trained import TrainedPolicy, load

__all__ = ["TrainedPolicy", "load"]
