"""The BRUCE robot model: published parameters (:mod:`params`) and the MjSpec builder (:mod:`builder`)."""

from bruce_rl.model.builder import ACTUATORS, MECHANISMS, BruceModel, BuildOptions, build, parse_mechanisms

__all__ = ["ACTUATORS", "MECHANISMS", "BruceModel", "BuildOptions", "build", "parse_mechanisms"]
