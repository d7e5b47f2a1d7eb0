"""Model-based walking baseline for BRUCE: DCM footstep QP, swing trajectories, whole-body QP (500 Hz)."""

from bruce_rl.control.controller import Controller, ControllerConfig, torque_actuated

__all__ = ["Controller", "ControllerConfig", "torque_actuated"]
