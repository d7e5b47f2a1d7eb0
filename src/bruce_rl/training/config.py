"""Typed configuration of curriculum training (§IV-E), overridable from the command line.

The paper gives PPO's objective (§IV-C) but not its hyperparameters: every value here is ASSUMED,
chosen for a 2-core CPU (small batches, small networks) and overridable with
``--set ppo.learning_rate=1e-4`` or a JSON ``--config`` file of the same shape.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from bruce_rl.config_io import from_dict, to_dict
from bruce_rl.env.config import STAGES
from bruce_rl.files import UserError


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Brax PPO's hyperparameters (``brax.training.agents.ppo``), ASSUMED for a CPU."""

    num_envs: int = 256
    unroll_length: int = 20
    batch_size: int = 128            # sequences of unroll_length per minibatch
    num_minibatches: int = 4         # env steps per iteration: batch_size * num_minibatches * unroll_length
    num_updates_per_batch: int = 4   # epochs over each batch
    learning_rate: float = 3e-4      # the first one: ADAPTIVE_KL then adapts it
    learning_rate_schedule: str = "ADAPTIVE_KL"  # Brax's LRSchedule: NONE | ADAPTIVE_KL
    # Not rsl_rl / legged_gym's 0.01: a mean step d costs a KL of d^2 / 2 std^2 per action, so with
    # this robot's small std (below) 0.01 holds the mean to steps of ~0.001 and the learning rate
    # near 3e-5. Measured (env.gyro=xyz, std 0.01, ~2.75M kicks steps from a stand policy):
    # 0.01 / 0.05 / 0.2 -> 24 % / 43 % / 50 % survival in the evaluation (docs/training.md).
    desired_kl: float = 0.2
    min_learning_rate: float = 1e-5
    max_learning_rate: float = 1e-2
    entropy_cost: float = 0.0        # exploration comes from the learned std alone (see below)
    discounting: float = 0.99        # a 2 s horizon at 50 Hz: a fall is seen coming
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    max_grad_norm: float = 1.0
    reward_scaling: float = 1.0
    normalize_observations: bool = True
    # A warm start keeps the previous stage's observation statistics with the weight of this many
    # samples (10 iterations), so the new stage's own take over within about 10 iterations
    # (training/ppo.py: forget_observations). 0 keeps them whole.
    warm_start_normaliser_steps: int = 102_400
    # Gaussian with a learned state-independent std, clipped to [-1, 1] by the environment: unlike
    # Brax's default tanh-normal (std ~0.7 at init) its first actions are small enough for the
    # robot to stay up (measured: i.i.d. noise of 0.05 rad on the servo targets topples 94 % of
    # randomised robots within 3 s; kp 65 N m/rad makes it a torque noise of 3 N m on a 5 kg robot).
    distribution: str = "normal"     # normal | tanh_normal
    # x action_scale 0.5 = 25 mrad. Measured under the kicks stage (bench balance, 64 x 10 s): such
    # i.i.d. noise on the zero action cuts survival from 30 % to 17 % (0.01) and 8 % (0.03), and
    # the stand stage needs 676k steps to its criterion instead of 205k with 0.01; but the kicks
    # stage learns from it: 50 % / 67 % / 69 % survival in the evaluation with 0.01 / 0.03 / 0.05
    # after 2.7M / 2.7M / 2.3M kicks steps (env.gyro=xyz, desired KL 0.2; docs/training.md).
    init_noise_std: float = 0.05
    policy_hidden: tuple[int, ...] = (128, 128, 128)
    value_hidden: tuple[int, ...] = (256, 256, 256)
    seed: int = 0

    def __post_init__(self) -> None:
        seqs = self.batch_size * self.num_minibatches
        if seqs % self.num_envs:
            raise UserError(f"ppo.batch_size x ppo.num_minibatches ({seqs}) must be a multiple of ppo.num_envs "
                            f"({self.num_envs}): each iteration rolls out every environment the same number of times")
        if self.learning_rate_schedule not in ("NONE", "ADAPTIVE_KL"):
            raise UserError(f"ppo.learning_rate_schedule must be NONE or ADAPTIVE_KL, got {self.learning_rate_schedule!r}")
        if self.distribution not in ("normal", "tanh_normal"):
            raise UserError(f"ppo.distribution must be normal or tanh_normal, got {self.distribution!r}")
        for name in ("num_envs", "unroll_length", "batch_size", "num_minibatches", "num_updates_per_batch"):
            if getattr(self, name) < 1:
                raise UserError(f"ppo.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def steps_per_iteration(self) -> int:
        return self.batch_size * self.num_minibatches * self.unroll_length


@dataclasses.dataclass(frozen=True)
class StageGoal:
    """When a stage ends: on the measured criterion once ``min_steps`` are done, or on the budget
    (and ``noise_std``, how its policy explores from a warm start).

    ``survival`` is the probability of lasting a whole episode (20 s) that the training shows:
    ``exp(-episode_steps x falls per step)`` over the last ``window`` iterations, with the
    stochastic policy and the training disturbances, once the window holds ``min_episodes``
    episodes' worth of steps; ``tracking`` is the mean velocity-tracking reward per step relative to
    its weight (walking stage only; 0 ignores it).
    """

    min_steps: int = 200_000
    max_steps: int = 5_000_000
    survival: float = 0.97
    tracking: float = 0.0
    window: int = 10
    min_episodes: int = 100
    # > 0: a warm start sets the policy's action std to this (0 keeps the previous stage's, which
    # balancing has shrunk to ~0.04: too little to find a gait)
    noise_std: float = 0.0


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    stages: tuple[str, ...] = STAGES
    engine: str = "mujoco"
    ppo: PPOConfig = PPOConfig()
    stand: StageGoal = StageGoal(survival=0.9)
    kicks: StageGoal = StageGoal(survival=0.95)
    terrain: StageGoal = StageGoal(max_steps=10_000_000)
    walk: StageGoal = StageGoal(min_steps=5_000_000, max_steps=50_000_000, survival=0.9, tracking=0.6)
    checkpoint_every_s: float = 60.0     # and at the end of every stage
    eval_episodes: int = 100             # end-of-stage evaluation in MuJoCo C (20 s each)
    video_seconds: float = 10.0          # end-of-stage MP4 (0: none)
    env: dict = dataclasses.field(default_factory=dict)  # overrides of every stage's EnvConfig, "a.b": value
    init_from: str | None = None         # warm-start the first stage from this checkpoint (file or folder)

    def __post_init__(self) -> None:
        bad = [s for s in self.stages if s not in STAGES]
        if bad:
            raise UserError(f"unknown stage(s) {bad}: stages are {', '.join(STAGES)}")
        if self.engine not in ("mujoco", "mjx", "warp"):
            raise UserError(f"engine must be mujoco, mjx or warp, got {self.engine!r}")

    def goal(self, stage: str) -> StageGoal:
        return getattr(self, stage)


# ---------------------------------------------------------------------- overrides
def _parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text  # a bare string, e.g. engine=mjx


def apply_overrides(cfg: TrainConfig, settings: list[str]) -> TrainConfig:
    """``["ppo.learning_rate=1e-4", "env.action_scale=0.3", "stand.max_steps=1e6"]`` applied in order."""
    data = to_dict(cfg)
    for item in settings:
        if "=" not in item:
            raise UserError(f"--set expects key=value, got {item!r} (e.g. --set ppo.learning_rate=1e-4)")
        key, text = item.split("=", 1)
        value = _parse_value(text)
        if key.startswith("env."):
            data["env"][key[4:]] = value  # checked against EnvConfig when a stage is built
            continue
        _set_path(data, key, value, f"unknown setting {key!r}")
    return from_dict(TrainConfig, data)


def _set_path(tree: dict, key: str, value, unknown: str) -> None:
    """``tree["a"]["b"] = value`` for ``key="a.b"``, refusing keys the tree does not have."""
    node, parts = tree, key.split(".")
    for p in parts[:-1]:
        if not isinstance(node.get(p), dict):
            raise UserError(f"{unknown}: {p!r} is not a group of settings")
        node = node[p]
    if parts[-1] not in node:
        raise UserError(f"{unknown}: valid keys here are {', '.join(sorted(node))}")
    node[parts[-1]] = value


def load(path: str | Path | None, settings: list[str]) -> TrainConfig:
    cfg = TrainConfig()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise UserError(f"config file {path} does not exist")
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise UserError(f"config file {path} is not valid JSON: {e}") from None
        cfg = from_dict(TrainConfig, data)
    return apply_overrides(cfg, settings)


def env_config(cfg: TrainConfig, stage: str):
    """The stage's EnvConfig (env/config.py) with the run's ``env`` overrides applied."""
    from bruce_rl.env.config import EnvConfig, stage as stage_config

    base = to_dict(stage_config(stage))
    for key, value in cfg.env.items():
        _set_path(base, key, value, f"unknown environment setting env.{key}")
    return from_dict(EnvConfig, base, "env.")
