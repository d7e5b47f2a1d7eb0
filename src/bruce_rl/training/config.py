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
from bruce_rl.engines import ENGINES
from bruce_rl.files import UserError
from bruce_rl.training.curriculum import CURRICULUM, StageGoal
from bruce_rl.training.curriculum import stage as curriculum_stage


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
    # this robot's small std (below) 0.01 holds the mean to tiny steps (measured: docs/training.md,
    # "Settings")
    desired_kl: float = 0.2
    min_learning_rate: float = 1e-5
    max_learning_rate: float = 1e-2
    entropy_cost: float = 0.0        # exploration comes from the learned std alone (see below)
    discounting: float = 0.99        # a 2 s horizon at 50 Hz: a fall is seen coming
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    # Brax's default: advantages normalised over each device's minibatch (per device, not across
    # devices: 2 devices then update as 1 does only with this off)
    normalize_advantage: bool = True
    max_grad_norm: float = 1.0
    reward_scaling: float = 1.0
    normalize_observations: bool = True
    # A warm start keeps the previous stage's observation statistics with the weight of this many
    # samples (10 iterations), so the new stage's own take over within about 10 iterations
    # (training/ppo.py: forget_observations). 0 keeps them whole.
    warm_start_normaliser_steps: int = 102_400
    # Gaussian with a learned state-independent std, clipped to [-1, 1] by the environment: unlike
    # Brax's default tanh-normal (std ~0.7 at init) its first actions are small enough for the
    # robot to stay up (measured: docs/training.md, "Settings")
    distribution: str = "normal"     # normal | tanh_normal
    # x action_scale 0.5 = 25 mrad on the targets: such noise costs survival on this robot, yet the
    # kicks stage learns best from it (measured: docs/training.md, "Settings")
    init_noise_std: float = 0.05
    # ours (Brax: 1, new noise every step): the exploration noise is held for this many control
    # steps (training/ppo.py, _per_env_sampling)
    noise_hold_steps: int = 1
    # gaussian (Brax's, the paper's PPO: i.i.d. noise of a learned std per action) | sde (ours:
    # gSDE, noise = the policy's normalised last hidden layer @ a matrix drawn every
    # noise_hold_steps; training/sde.py). Needs distribution=normal.
    exploration: str = "gaussian"
    # Brax's (and the paper's PPO): the action std is learned. false: it stays at its initial (or a
    # stage's noise_std) value, so exploration cannot shrink away (training/ppo.py, _frozen_std)
    learn_noise_std: bool = True
    # ours (paper, Brax: none): Yu, Turk & Liu's mirror loss |mu(o) - M mu(M o)|^2 on the policy's
    # mean, with this weight (training/ppo.py; env/symmetry.py gives BRUCE's mirror)
    symmetry_weight: float = 0.0
    # ours (env.gait.trigger_hold_s > 0): the gait trigger's initial mean and std, for a fresh
    # policy and for one warm-started without a trigger. ASSUMED: mean / std = -2.33 fires ~1 % of
    # the control steps (the clock runs ~25 % of the time at 0.6 s a fire): the trigger is tried,
    # not always on
    trigger_init_mean: float = -0.7
    trigger_init_std: float = 0.3
    # ours: 0 = the trigger's std is learned (from trigger_init_std); > 0 = held at this value from
    # every start (fresh, warm start, resume), so that a grown std cannot run the held clock by
    # noise where the trigger's mean would not (measured: docs/training.md, BT / BT2)
    trigger_std: float = 0.0
    # ours: > 0 adds this weight x mean (trigger mean - target)^2 to the loss, the target +1 within
    # env.gait.push_hold_s after a large kick (the critic's push allowance) and -1 otherwise: the
    # trigger learns to detect a push from the policy's own observation (training/ppo.py,
    # trigger_loss), where PPO's return alone did not teach when to fire (docs/training.md, BT2)
    trigger_supervision: float = 0.0
    # Not in the paper: > 0 adds ``teacher_weight x mean |mu(o) - mu_teacher(o)|^2`` over the batch's
    # zero-command steps (standing, stepping in place, pushed), ``mu_teacher`` the mean of the
    # policy folder ``teacher_policy`` on the same observation: a stage that learns new commands
    # keeps what an earlier policy did at zero command (training/ppo.py, teacher_loss)
    teacher_policy: str = ""
    teacher_weight: float = 0.0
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
        if self.exploration not in ("gaussian", "sde"):
            raise UserError(f"ppo.exploration must be gaussian or sde, got {self.exploration!r}")
        if not self.trigger_init_std > 0:
            raise UserError(f"ppo.trigger_init_std must be > 0, got {self.trigger_init_std}")
        if not self.trigger_std >= 0:
            raise UserError(f"ppo.trigger_std must be >= 0 (0: learned, from ppo.trigger_init_std), got {self.trigger_std}")
        if not self.trigger_supervision >= 0:
            raise UserError(f"ppo.trigger_supervision must be >= 0 (0: the trigger learnt from the return alone), "
                            f"got {self.trigger_supervision}")
        if not self.teacher_weight >= 0:
            raise UserError(f"ppo.teacher_weight must be >= 0 (0: no teacher), got {self.teacher_weight}")
        if self.teacher_weight > 0 and not self.teacher_policy:
            raise UserError("ppo.teacher_weight > 0 needs ppo.teacher_policy: a policy folder (policy.json + "
                            "policy.msgpack) whose zero-command actions the policy is to keep")
        if self.exploration == "sde" and self.distribution != "normal":
            raise UserError("ppo.exploration=sde adds its noise before any squashing: set ppo.distribution=normal "
                            "(or ppo.exploration=gaussian for tanh_normal)")
        if self.symmetry_weight < 0:
            raise UserError(f"ppo.symmetry_weight must be >= 0 (0: no mirror loss), got {self.symmetry_weight}")
        for name in ("num_envs", "unroll_length", "batch_size", "num_minibatches", "num_updates_per_batch",
                     "noise_hold_steps"):
            if getattr(self, name) < 1:
                raise UserError(f"ppo.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def steps_per_iteration(self) -> int:
        return self.batch_size * self.num_minibatches * self.unroll_length


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    stages: tuple[str, ...] = tuple(CURRICULUM)
    engine: str = "mujoco"
    ppo: PPOConfig = PPOConfig()
    # One goal per stage of the curriculum (training/curriculum.py, which sets the defaults), by the
    # stage's name: the shape of a run's config.json and of --set stand.max_steps=...
    stand: StageGoal = CURRICULUM["stand"].goal
    kicks: StageGoal = CURRICULUM["kicks"].goal
    terrain: StageGoal = CURRICULUM["terrain"].goal
    walk: StageGoal = CURRICULUM["walk"].goal
    checkpoint_every_s: float = 60.0     # and at the end of every stage
    # ours: every this many iterations of a stage with walking commands, the policy's mode under
    # fixed commands (training/survival.py: command_response) into probe.csv; 0 = never
    probe_every: int = 20
    eval_episodes: int = 100             # end-of-stage evaluation in MuJoCo C (20 s each)
    video_seconds: float = 10.0          # end-of-stage MP4 (0: none)
    # overrides of every stage's EnvConfig, "a.b": value (checked against each stage's EnvConfig here,
    # so a typo fails when the configuration is read; a dict, as config.json and policy files hold it)
    env: dict = dataclasses.field(default_factory=dict)
    init_from: str | None = None         # warm-start the first stage from this checkpoint (file or folder)

    def __post_init__(self) -> None:
        if self.probe_every < 0:
            raise UserError(f"probe_every must be >= 0 iterations (0: no probe), got {self.probe_every}")
        bad = [s for s in self.stages if s not in CURRICULUM]
        if bad:
            raise UserError(f"unknown stage(s) {bad}: stages are {', '.join(CURRICULUM)}")
        if self.engine not in ENGINES:
            raise UserError(f"engine must be mujoco, mjx or warp, got {self.engine!r}")
        for stage in self.stages:
            try:
                env_config(self, stage)
            except ValueError as e:
                raise UserError(f"stage {stage}: {e}") from None

    def goal(self, stage: str) -> StageGoal:
        """The stage's goal with this run's settings."""
        return getattr(self, curriculum_stage(stage).name)


if [f.name for f in dataclasses.fields(TrainConfig) if f.type in ("StageGoal", StageGoal)] != list(CURRICULUM):
    raise RuntimeError("TrainConfig needs one StageGoal field per stage of training/curriculum.py, in its order")


# ---------------------------------------------------------------------- overrides
def parse_stages(text: str | None) -> tuple[str, ...] | None:
    """A ``--stage`` argument: a comma list of stages, or None for ``all`` (or none given)."""
    if text in (None, "all"):
        return None
    stages = tuple(s.strip() for s in text.split(","))
    bad = [s for s in stages if s not in CURRICULUM]
    if bad:
        raise UserError(f"--stage {text}: unknown stage(s) {list(bad)}; choose from {', '.join(CURRICULUM)} or all")
    return stages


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
            data["env"][key[4:]] = value  # checked against every stage's EnvConfig by TrainConfig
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
        if not isinstance(data, dict):
            raise UserError(f"config file {path} must hold a JSON object of settings, e.g. {{\"ppo\": {{\"num_envs\": 256}}}}")
        cfg = from_dict(TrainConfig, _merged(to_dict(cfg), data))
    return apply_overrides(cfg, settings)


def _merged(base: dict, over: dict) -> dict:
    """``over`` laid on ``base`` group by group: a file that names one key of a group (``{"walk":
    {"kick_scale_start": 1}}``) keeps the group's other defaults (the walk stage's own budget and
    criterion), not the bare dataclass's."""
    out = dict(base)
    for key, value in over.items():
        out[key] = _merged(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
    return out


def env_config(cfg: TrainConfig, stage: str):
    """The stage's EnvConfig (training/curriculum.py) with the run's ``env`` overrides applied."""
    from bruce_rl.env.config import EnvConfig

    base = to_dict(curriculum_stage(stage).env)
    for key, value in _dotted(cfg.env):
        _set_path(base, key, value, f"unknown environment setting env.{key}")
    return from_dict(EnvConfig, base, "env.")


def _dotted(tree: dict, prefix: str = ""):
    """``{"a": {"b": 1}}`` as ``("a.b", 1)``: a group given in a config file overrides only the keys
    it names, so ``{"reward_scales": {"tracking_lin_vel": 3}}`` keeps the stage's other weights."""
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from _dotted(value, f"{prefix}{key}.")
        else:
            yield f"{prefix}{key}", value
