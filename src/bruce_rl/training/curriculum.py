"""The curriculum (§IV-E): its stages in order, each a ``Stage`` of its environment and the goal
that ends it.

The environment part is ``env/config.py: stage`` (the environment layer, which cannot import
training, reads it there too), the goal part is here; ``CURRICULUM`` is the one list of stages
and refuses, at import, an environment stage without a goal or the other way round.
``TrainConfig`` keeps one goal slot per stage, this goal its default, because a run's
``config.json`` and ``--set stand.max_steps=...`` name a stage's goal by the stage's name.
"""

from __future__ import annotations

import dataclasses

from bruce_rl.env.config import STAGES, EnvConfig
from bruce_rl.env.config import stage as stage_env_config
from bruce_rl.files import UserError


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
    # Push curriculum (ours; paper: the stage's kicks at full speed from its start = 1.0): the
    # kicks, large and small, start at ``kick_scale_start`` x their speed and grow by
    # ``kick_scale_step`` each time a full window at the current scale shows
    # ``kick_scale_survival``; the criterion above counts only at full speed
    kick_scale_start: float = 1.0
    kick_scale_step: float = 0.1
    kick_scale_survival: float = 0.5
    # Assist curriculum (ours; only where ``env.assist_gain`` > 0, the propelling assistant): its
    # share of the gain starts at 1 and falls by ``assist_step`` each time a full window at the
    # current share shows ``assist_survival``; the criterion above counts only once it is 0
    assist_step: float = 0.1
    assist_survival: float = 0.5
    # Command curriculum (ours; paper: the stage's command ranges from its start = 1.0): the
    # commands are drawn from ``env.commands.start_*`` at 0, moving linearly to the stage's ranges
    # at 1; the scale starts at ``command_scale_start`` and grows by ``command_scale_step`` each time
    # a full window at the current scale shows the survival ``kick_scale_survival`` and a tracking
    # gain of ``command_scale_gain``: the share of the linear tracking reward that standing still
    # would not earn, (tracking - at rest) / (1 - at rest), 0 for a robot at rest, 1 for perfect
    # tracking. (The mean tracking itself rises as the box widens towards small commands, which
    # standing tracks: measured, docs/training.md.) The criterion above counts only at 1
    command_scale_start: float = 1.0
    command_scale_step: float = 0.25
    command_scale_gain: float = 0.35
    # Randomisation curriculum (ours; paper: the full randomisation from the first stage = 1.0):
    # each new episode's robot and sensor noise are drawn ``randomization_scale`` of the way from
    # the nominal robot (``LocomotionEnv.randomize``); the scale starts at
    # ``randomization_scale_start`` and, once the kicks are at full speed, grows by
    # ``randomization_scale_step`` each time a full window shows ``kick_scale_survival``; the
    # criterion above counts only at 1
    randomization_scale_start: float = 1.0
    randomization_scale_step: float = 0.1

    def __post_init__(self) -> None:
        for name, meaning, grows in _SCALES:
            begin, step = getattr(self, f"{name}_scale_start"), getattr(self, f"{name}_scale_step")
            if not 0.0 <= begin <= 1.0:
                raise UserError(f"{name}_scale_start must be in [0, 1] ({meaning}), got {begin}")
            if begin < 1.0 and step <= 0:
                raise UserError(f"{name}_scale_step must be > 0 for {grows} from {begin}, got {step}")
        if not 0.0 < self.assist_step <= 1.0:
            raise UserError(f"assist_step must be in (0, 1] (the share of env.assist_gain removed per step), "
                            f"got {self.assist_step}")


#: The curriculums whose scale starts at ``<name>_scale_start`` in [0, 1] and grows by ``<name>_scale_step``:
#: what the start's ends mean, and what the step does
_SCALES = (("command", "1: the stage's command ranges, 0: env.commands.start_*", "the commands to widen"),
           ("randomization", "1: the stage's randomisation, 0: the nominal robot", "the randomisation to grow"),
           ("kick", "1: the stage's kicks at full speed", "the kicks to grow"))

@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    goal: StageGoal

    @property
    def env(self) -> EnvConfig:
        """The stage's environment before a run's ``env`` overrides (``config.env_config``)."""
        return stage_env_config(self.name)


CURRICULUM: dict[str, Stage] = {s.name: s for s in (
    # ASSUMED budget: with orders to step in place the stand stage trades survival for weight
    # shifts (docs/training.md, "An end-to-end policy"), so its budget, not 0.9, usually ends it
    Stage("stand", StageGoal(max_steps=1_000_000, survival=0.9)),
    # ASSUMED budgets: stepping in place and the large kicks are learnt here (docs/training.md)
    # ours: the kicks grow from nothing (measured: docs/training.md, "An end-to-end policy")
    Stage("kicks", StageGoal(min_steps=4_000_000, max_steps=12_000_000, survival=0.95, kick_scale_start=0.0)),
    # ours: the paper's kicks (0.2-0.45 m/s every 50 steps) are 3 x as frequent as the kicks
    # stage's large ones; at 0.5 x the kicks stage's best policy trained at survival 0.025 for 2.8M
    # steps, at 0.2 x it grew them (measured: docs/training.md, "The terrain stage's first kicks")
    Stage("terrain", StageGoal(max_steps=8_000_000, kick_scale_start=0.2)),
    # ours: the kicks from 0.2 x as the terrain stage's (from the terrain stage's policy, 0.5 x
    # trained at survival 0.03-0.05 for 1.8M steps, 0.2 x grew to 0.3 x at once: docs/training.md,
    # "The walk stage's first kicks"); forward commands first, widened as the tracking shows (G7)
    Stage("walk", StageGoal(min_steps=5_000_000, max_steps=40_000_000, survival=0.9, tracking=0.6,
                            kick_scale_start=0.2, command_scale_start=0.0)),
)}
if tuple(CURRICULUM) != STAGES:
    raise RuntimeError(f"the curriculum's goals ({', '.join(CURRICULUM)}) and env/config.py's stage environments "
                      f"({', '.join(STAGES)}) must name the same stages in the same order")


def stage(name: str) -> Stage:
    if name not in CURRICULUM:
        raise UserError(f"unknown stage {name!r}: stages are {', '.join(CURRICULUM)}")
    return CURRICULUM[name]
