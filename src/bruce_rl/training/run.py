"""``bruce-rl train``: the four-stage curriculum (§IV-E) as a resumable run.

Run folder::

    RUN/config.json              the TrainConfig (a resumed run keeps it)
    RUN/progress.json            per stage: status, steps, wall time, why it advanced, evaluation
    RUN/tb/                      TensorBoard events of every metric
    RUN/<stage>/metrics.csv      one row per PPO iteration
    RUN/<stage>/checkpoints/     whole TrainingState (parameters, optimiser, normaliser, RNG)
    RUN/<stage>/policy/          the stage's final policy (policy.msgpack + policy.json)
    RUN/<stage>/curves.png, video.mp4

Each stage warm-starts from the previous one's final state: parameters, value function,
normaliser *and* optimiser state (Adam's moments), so the new stage does not start with the
over-sized steps of a fresh Adam (brax issue #655). A stage advances on its measured criterion
(``StageGoal``) or on its step budget; ``progress.json`` records which.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import platform
import shutil
import time
from collections import deque
from pathlib import Path

import jax
import numpy as np

from bruce_rl.config_io import from_dict, to_dict
from bruce_rl.files import UserError, atomic_path, atomic_write
from bruce_rl.training import checkpoint, curves
from bruce_rl.training.config import TrainConfig, env_config


@dataclasses.dataclass
class Budget:
    """What this invocation may spend (the run continues later with --resume)."""

    steps: int | None = None
    minutes: float | None = None
    start: float = dataclasses.field(default_factory=time.time)
    used_steps: int = 0

    def exhausted(self) -> bool:
        if self.steps is not None and self.used_steps >= self.steps:
            return True
        return self.minutes is not None and time.time() - self.start >= 60.0 * self.minutes


def hardware() -> str:
    dev = jax.devices()[0]
    return f"{platform.processor() or platform.machine()}, {jax.local_device_count()} x {dev.device_kind} ({dev.platform})"


class Progress:
    def __init__(self, path: Path, stages):
        self.path = path
        self.data = json.loads(path.read_text()) if path.exists() else {"stages": {s: {"status": "pending"}
                                                                                   for s in stages}}

    def stage(self, name) -> dict:
        return self.data["stages"].setdefault(name, {"status": "pending"})

    def save(self):
        atomic_write(self.path, json.dumps(self.data, indent=1))


def open_run(run_dir: Path, cfg: TrainConfig, resume: bool) -> TrainConfig:
    cfg_path = run_dir / "config.json"
    if resume:
        if not cfg_path.is_file():
            raise UserError(f"--resume: {run_dir} holds no run (no config.json); start it without --resume")
        return from_dict(TrainConfig, json.loads(cfg_path.read_text()))
    if cfg_path.exists():
        raise UserError(f"{run_dir} already holds a run: continue it with --resume, or choose another --run-dir")
    if cfg.init_from:          # a warm start from nowhere fails here, before the run folder exists
        init_source(cfg.init_from)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(cfg_path, json.dumps(to_dict(cfg), indent=1))
    return cfg


def init_source(init_from: str) -> Path:
    """The checkpoint ``--init-from`` names: a ``step_*.msgpack``, or the latest in a checkpoints
    folder or a stage folder holding one."""
    src = Path(init_from)
    for folder in (src, src / "checkpoints"):
        newest = checkpoint.latest(folder) if folder.is_dir() else None
        if newest is not None:
            return newest
    if not (src.is_file() and src.with_suffix(".json").is_file()):
        raise UserError(f"--init-from {init_from}: no training checkpoint there (a policy folder holds no value "
                        f"function or optimiser state): give a step_*.msgpack of a run's checkpoints folder, "
                        f"or that folder, or its stage folder")
    return src


def stage_env(cfg: TrainConfig, stage: str, engine: str | None = None, run_dir: Path | None = None):
    """The stage's environment. In a run folder its EnvConfig is frozen at the stage's start
    (``<stage>/env.json``), so a resumed run trains on the same task even if the defaults change."""
    from bruce_rl.env.config import EnvConfig
    from bruce_rl.env.locomotion import LocomotionEnv

    snapshot = run_dir / stage / "env.json" if run_dir is not None else None
    if snapshot is not None and snapshot.is_file():
        ecfg = from_dict(EnvConfig, json.loads(snapshot.read_text()), "env.")
    else:
        ecfg = env_config(cfg, stage)
        if snapshot is not None:
            snapshot.parent.mkdir(parents=True, exist_ok=True)
            atomic_write(snapshot, json.dumps(to_dict(ecfg), indent=1))
    return LocomotionEnv.from_config(ecfg, engine=engine or cfg.engine)


class Logger:
    """CSV + TensorBoard, one row per iteration."""

    def __init__(self, run_dir: Path, stage: str):
        from tensorboardX import SummaryWriter

        self.csv_path = run_dir / stage / "metrics.csv"
        self.tb = SummaryWriter(str(run_dir / "tb"))
        self.stage = stage
        self.rows = []
        if self.csv_path.exists():  # resumed: keep the earlier rows
            self.rows = curves.read_rows(self.csv_path)

    def log(self, row: dict, total_steps: int):
        self.rows.append(row)
        for k, v in row.items():
            if np.isfinite(v):     # NaN: not measured this iteration (e.g. no gait ordered), not a value
                self.tb.add_scalar(f"{self.stage}/{k}", v, total_steps)
        new = not self.csv_path.exists()
        # a resumed run's file keeps its header: a column this version adds is left out, not shifted
        keys = list(row) if new else _header(self.csv_path)
        with open(self.csv_path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)
            f.flush()

    def close(self):
        self.tb.flush()
        self.tb.close()


def _header(path: Path) -> list[str]:
    with open(path, newline="") as f:
        return next(csv.reader(f), [])


def plot_curves(rows: list[dict], path: Path, stage: str) -> None:
    if rows:
        with atomic_path(path) as tmp:
            curves.draw(rows, stage, tmp, dpi=90)


def _window_stats(window: deque, episode_steps: int) -> tuple[float, float]:
    """Survival over a full episode from the fall rate: ``exp(-episode_steps * falls / steps)``.

    Counting falls per step rather than per finished episode keeps the estimate honest while the
    episodes are young (early on, only falls can finish one). Also returns how many episodes' worth
    of steps the window holds.
    """
    steps = sum(w["steps"] for w in window)
    falls = sum(w["falls"] for w in window)
    return float(np.exp(-episode_steps * falls / max(steps, 1))), steps / episode_steps


def _survival_per_order(window: deque, episode_steps: int) -> dict:
    """``_window_stats``' survival apart for the steps standing and those with a gait ordered (a
    command or stepping in place; ``gait/ordered`` is their share of an iteration's steps): the
    balancing stages pool both, and their falls are mostly the stepping episodes' (measured:
    docs/training.md, "The stepping orders"). NaN where the window holds no such steps, or rows
    of a version that did not count them."""
    if not window or any("falls_gait" not in w for w in window):
        return {"survival_standing": float("nan"), "survival_gait": float("nan")}
    out = {}
    for name, ordered in (("survival_standing", False), ("survival_gait", True)):
        steps = sum(w["steps"] * (w["gait_share"] if ordered else 1.0 - w["gait_share"]) for w in window)
        falls = sum(w["falls_gait"] if ordered else w["falls"] - w["falls_gait"] for w in window)
        out[name] = float(np.exp(-episode_steps * falls / steps)) if steps > 0 else float("nan")
    return out


def train(cfg: TrainConfig, run_dir: str | Path, resume: bool = False, steps: int | None = None,
          minutes: float | None = None, say=print) -> dict:
    run_dir = Path(run_dir)
    cfg = open_run(run_dir, cfg, resume)
    progress = Progress(run_dir / "progress.json", cfg.stages)
    budget = Budget(steps, minutes)
    previous = None
    for stage in cfg.stages:
        rec = progress.stage(stage)
        if rec["status"] == "done":
            previous = stage
            continue
        finished = _train_stage(cfg, run_dir, stage, previous, rec, progress, budget, say)
        if not finished:
            _evaluate_pending(cfg, run_dir, progress, say)
            say(f"budget of this invocation reached in stage {stage}: continue with "
                f"`bruce-rl train --run-dir {run_dir} --resume`")
            return progress.data
        previous = stage
    _evaluate_pending(cfg, run_dir, progress, say)
    say(f"curriculum complete: {', '.join(cfg.stages)}")
    return progress.data


def _evaluate_pending(cfg, run_dir: Path, progress, say) -> None:
    """Each stage's evaluation and video, run once this invocation's training is over.

    Deferred so that ``--minutes`` goes to training: evaluating a finished stage in the middle
    of the curriculum (100 episodes of policy and zero action, then a video) took 79 s of the
    README job's 15 minutes. A stage whose evaluation is pending keeps ``eval_pending`` in
    ``progress.json`` until it is done, so a run killed before it is evaluated on ``--resume``.
    """
    for stage in cfg.stages:
        rec = progress.stage(stage)
        if rec.pop("eval_pending", False):
            _end_of_stage(cfg, stage, run_dir / stage, rec, progress, say, stage_env(cfg, stage, "mujoco", run_dir))
            progress.save()


def _warm_started(ts, ppo_cfg, goal):
    """A previous stage's state as the start of a new one: its own step count at 0, the
    observation statistics open to the new stage's observations (``ppo.forget_observations``)
    and, where the stage sets ``noise_std``, the policy's std reset to it."""
    from bruce_rl.training.ppo import forget_observations, with_noise_std

    params = ts.params
    if goal.noise_std > 0:
        params = params.replace(policy=with_noise_std(params.policy, goal.noise_std))
    return ts.replace(env_steps=np.zeros((), np.int32), params=params,
                      normalizer_params=forget_observations(ts.normalizer_params, ppo_cfg.warm_start_normaliser_steps))


def _train_stage(cfg, run_dir, stage, previous, rec, progress, budget, say) -> bool:
    """Train ``stage`` until its goal, its step budget or this invocation's ``budget``; export its
    policy and curves either way. True when the stage is done."""
    goal = cfg.goal(stage)
    stage_dir = run_dir / stage
    stage_dir.mkdir(parents=True, exist_ok=True)
    env = stage_env(cfg, stage, run_dir=run_dir)
    learner = _learner(env, cfg.ppo)
    ts, warm_start, wall0 = _starting_state(cfg, run_dir, stage, previous, learner.init(cfg.ppo.seed), goal, say,
                                            learner)
    ts = learner.held_trigger_std(ts)
    rec["status"] = "running"
    if warm_start is not None or "warm_start" not in rec:
        rec["warm_start"] = warm_start
    progress.save()

    loop = _StageLoop(cfg, run_dir, stage, env, learner, ts, wall0=wall0)
    reason = loop.run(budget)
    done = reason is not None
    if done:
        loop.save()
        wall = loop.current_wall_s()
        say(f"[{stage}] advanced after {loop.steps:,} steps, {wall / 60:.1f} min: {reason} "
            f"(evaluated once training is over)")
    else:
        # Out of budget mid-stage: export (and, after training, evaluate) the policy as it stands, so
        # a run cut short still says what it reached (``--resume`` continues training and overwrites both).
        wall = loop.wall_s
        rec.update(steps=loop.steps, wall_s=wall)
        progress.save()
        say(f"[{stage}] budget reached after {loop.steps:,} steps: exporting the policy as it stands "
            f"(evaluated once training is over)")
    export_policy(stage_dir / "policy", cfg, stage, env, learner.unreplicate(loop.rts), loop.steps, wall,
                  warm_start=rec.get("warm_start"))
    plot_curves(loop.logger.rows, stage_dir / "curves.png", stage)
    if done:
        rec.update(status="done", steps=loop.steps, wall_s=wall, reason=reason,
                   steps_per_s=loop.steps / max(wall, 1e-9))
    else:
        rec["eval_steps"] = loop.steps
    rec["eval_pending"] = True
    progress.save()
    return done


def _learner(env, ppo_cfg):
    """The learner of ``env`` (an instance ``LocomotionEnv.from_config`` keeps) and ``ppo_cfg``:
    one per process and pair, so a second run of the same stage in the process (a resumed run,
    another command) does not compile its training iteration again."""
    from bruce_rl.training.ppo import Learner

    key = (env, ppo_cfg)            # the environment by identity: the key keeps it alive
    if key not in _LEARNERS:
        _LEARNERS[key] = Learner(env, ppo_cfg)
        while len(_LEARNERS) > 4:
            _LEARNERS.pop(next(iter(_LEARNERS)))
    return _LEARNERS[key]


_LEARNERS: dict = {}


def _warm_state(path: Path, ts, learner):
    """``(state, meta)`` of a checkpoint read into this stage's state (``ts``'s shapes), converted where it was saved
    by another version of the same networks: a Gaussian policy into a gSDE learner's
    (``ppo.gaussian_to_sde``); a policy without this environment's command x clock products, or a
    critic without its ``tracked_velocity`` (checkpoints before 2026-12-18), with zero weights for
    the new entries (``ppo.widen_inputs``)."""
    from bruce_rl.env.locomotion import privileged_columns
    from bruce_rl.training import ppo, sde

    env = learner.env
    shapes = checkpoint.stored_shapes(path)
    stored_sde = any(sde.PARAM in k for k in shapes)
    stored_obs = shapes.get("normalizer_params/mean/state", [env.observation_size])[0]
    stored_priv = shapes.get("normalizer_params/mean/privileged_state", [env.privileged_size])[0]
    stored_act = shapes.get("params/policy/params/std_logparam/log_value", [env.action_size])[0]
    want_sde = learner.cfg.exploration == "sde"
    if stored_sde == want_sde and (stored_obs, stored_priv, stored_act) == (env.observation_size, env.privileged_size,
                                                                            env.action_size):
        return checkpoint.load(path, ts)
    if stored_sde and not want_sde:
        raise UserError(f"checkpoint {path} has a gSDE policy: continue it with ppo.exploration=sde")
    if stored_act != env.action_size and not (env.gait_trigger and stored_act == env.action_size - 1):
        raise UserError(f"checkpoint {path} has {stored_act} actions, this environment {env.action_size}: "
                        "use the env.gait.trigger_hold_s it was trained with (0: no gait trigger)")
    state, meta = checkpoint.load(path, ppo.stored_template(learner, ts, stored_sde, stored_obs, stored_priv,
                                                            stored_act))
    if stored_act != env.action_size:
        state = ppo.add_trigger(learner, state)
    policy_cols = critic_cols = ()
    if stored_obs != env.observation_size:
        if not env.layout.clock_command:
            raise UserError(f"checkpoint {path} reads {stored_obs} observation entries, this environment "
                            f"{env.observation_size}: use the observation settings it was trained with")
        policy_cols = env.layout.columns("clock_command", env.cfg.history)
    if stored_priv != env.privileged_size:
        critic_cols = privileged_columns("tracked_velocity")
    state = ppo.widen_inputs(learner, state, policy_cols, critic_cols)
    return (ppo.gaussian_to_sde(learner, state) if want_sde and not stored_sde else state), meta


def _starting_state(cfg, run_dir: Path, stage: str, previous: str | None, ts, goal, say, learner):
    """The stage's first ``TrainingState`` (its own latest checkpoint, else a warm start from the
    previous stage or ``--init-from``, else ``ts``), what it warm-started from, and the stage's
    wall time so far (the checkpoint's: a killed run's progress file is older). Resumed, the
    warm start is None: the stage's record keeps what it started from."""
    own = checkpoint.latest(run_dir / stage / "checkpoints")
    if own is not None:
        ts, meta = _warm_state(own, ts, learner)
        say(f"[{stage}] resuming from {own.name} ({int(ts.env_steps):,} steps)")
        return ts, None, float(meta.get("wall_s", 0.0))
    if previous is not None:
        prev = checkpoint.latest(run_dir / previous / "checkpoints")
        if prev is None:
            raise UserError(f"stage {previous} has no checkpoint to warm-start {stage} from: run it first")
        ts, _ = _warm_state(prev, ts, learner)
        ts = _warm_started(ts, cfg.ppo, goal)
        say(f"[{stage}] warm start from {previous} ({prev.name}): parameters, value, normaliser, optimiser state")
    elif cfg.init_from:
        src = init_source(cfg.init_from)
        ts, _ = _warm_state(src, ts, learner)
        ts = _warm_started(ts, cfg.ppo, goal)
        previous = str(src)
        say(f"[{stage}] warm start from {src}: parameters, value, normaliser, optimiser state")
    return ts, previous, 0.0


class _StageLoop:
    """One stage's PPO iterations in this invocation: each logged (CSV, TensorBoard, progress bar),
    checkpointed every ``checkpoint_every_s``, until the stage's goal or step budget (``run``'s
    reason) or the invocation's budget (None, after a checkpoint)."""

    def __init__(self, cfg, run_dir: Path, stage: str, env, learner, ts, wall0: float):
        self.cfg, self.stage, self.env, self.learner = cfg, stage, env, learner
        self.goal = cfg.goal(stage)
        self.ckpt_dir = run_dir / stage / "checkpoints"
        self.wall0, self.t_stage = wall0, time.time()
        self.logger = Logger(run_dir, stage)
        self.window = deque(maxlen=self.goal.window)
        rows = self.logger.rows
        # each environment's own push curriculum (env.disturbances.kick_level_*) instead of the stage's
        self.kick_levels = env.cfg.disturbances.kick_levels
        # the push curriculum's scale (with kick levels: their mean): where the logged iterations left it
        self.kick_scale = float(rows[-1].get("kick_scale", self.goal.kick_scale_start)) if rows \
            else self.goal.kick_scale_start
        # the assist curriculum's share of env.assist_gain (without an assistant it stays 1 and acts on nothing)
        self.assist_scale = float(rows[-1].get("assist_scale", 1.0)) if rows else 1.0
        # the command curriculum's scale (1: the stage's command ranges)
        self.command_scale = float(rows[-1].get("command_scale", self.goal.command_scale_start)) if rows \
            else self.goal.command_scale_start
        # the randomisation curriculum's scale (1: the stage's randomisation, the paper's)
        self.randomization_scale = float(rows[-1].get("randomization_scale", self.goal.randomization_scale_start)) \
            if rows else self.goal.randomization_scale_start
        for r in rows[-self.goal.window:]:
            if all(float(r.get(k, now)) == now for k, now in self._scales(moving=False).items()):
                self.window.append({"steps": cfg.ppo.steps_per_iteration, "falls": r["falls"],
                                    "gain": self._tracking_gain(r), **self._order_counts(r)})
        key = jax.random.PRNGKey(cfg.ppo.seed + int(ts.env_steps))
        self.rts = learner.replicate(ts)
        self.env_state = learner.reset_envs(key)
        self._apply_scales(self._scales())
        self.steps = int(ts.env_steps)
        self.wall_s = wall0   # the stage's wall time at the last iteration
        self._iterations = 0  # in this invocation: the probe's clock
        self._probe_act = None

    def current_wall_s(self) -> float:
        return self.wall0 + time.time() - self.t_stage

    @property
    def assisted(self) -> bool:
        """Whether the propelling assistant still acts (``env.assist_gain`` > 0 and its share > 0)."""
        return self.env.cfg.assist_gain > 0.0 and self.assist_scale > 0.0

    def _scales(self, moving: bool = True) -> dict[str, float]:
        """The curriculums' current scales, as ``EnvState`` and ``metrics.csv`` name them; without
        ``moving``, only those set between iterations (not the kick levels' mean, which moves in them)."""
        scales = {"kick_scale": self.kick_scale, "assist_scale": self.assist_scale, "command_scale": self.command_scale,
                  "randomization_scale": self.randomization_scale}
        if self.kick_levels and not moving:
            del scales["kick_scale"]
        return scales

    def _tracking(self, stats: dict) -> float:
        """The mean velocity-tracking reward per step relative to its weight (``StageGoal.tracking``)."""
        return float(stats.get("reward/tracking_lin_vel", 0.0)) / max(cfg_scale(self.env, "tracking_lin_vel"), 1e-9)

    def _tracking_gain(self, stats: dict) -> float:
        return tracking_gain(self._tracking(stats), float(stats.get("command/at_rest_tracking", 1.0)))

    def _apply_scales(self, scales: dict[str, float]) -> None:
        """Every environment takes ``scales`` (the stage's start: all of them; later: those set
        between iterations, so the kick levels keep each environment's own)."""
        ps = self.env_state.pipeline_state
        shape = np.shape(ps.kick_scale)
        self.env_state = self.env_state.replace(pipeline_state=dataclasses.replace(
            ps, **{k: np.full(shape, v, np.float32) for k, v in scales.items()}))

    @property
    def _window_full(self) -> bool:
        return len(self.window) == self.window.maxlen

    def _moved(self, message: str) -> None:
        """A curriculum moved one step: the window restarts at the new scales, which the
        environments take now; ``message`` says so on the screen."""
        from tqdm import tqdm

        self.window.clear()
        self._apply_scales(self._scales(moving=False))
        tqdm.write(f"[{self.stage}] {message} from {self.steps:,} steps")

    def _lower_assist(self, surv: float) -> None:
        """The assist curriculum (``StageGoal.assist_*``): a full window of iterations at the
        current share of the assistant with the survival asked for lowers it by one step."""
        goal = self.goal
        if not self.assisted or not self._window_full or surv < goal.assist_survival:
            return
        self.assist_scale = max(0.0, round(self.assist_scale - goal.assist_step, 6))
        self._moved(f"survival {surv:.2f} >= {goal.assist_survival}: the assistant at "
                    f"{self.assist_scale:.0%} of env.assist_gain")

    def _grow_kicks(self, surv: float) -> None:
        """The push curriculum (``StageGoal.kick_scale_*``): a full window of iterations at the
        current scale with the survival asked for raises the kicks' speed by one step."""
        goal = self.goal
        if self.kick_levels or self.kick_scale >= 1.0 or not self._window_full or surv < goal.kick_scale_survival:
            return
        self.kick_scale = min(1.0, round(self.kick_scale + goal.kick_scale_step, 6))
        self._moved(f"survival {surv:.2f} >= {goal.kick_scale_survival}: kicks at {self.kick_scale:.0%} of their speed")

    def _grow_randomization(self, surv: float) -> None:
        """The randomisation curriculum (``StageGoal.randomization_scale_*``): once the kicks are at
        full speed, a full window of iterations at the current scale with the survival asked for
        draws the new episodes' robots one step further from the nominal one."""
        goal = self.goal
        if self.randomization_scale >= 1.0 or self.kick_scale < 1.0 or not self._window_full \
                or surv < goal.kick_scale_survival:
            return
        self.randomization_scale = min(1.0, round(self.randomization_scale + goal.randomization_scale_step, 6))
        self._moved(f"survival {surv:.2f} >= {goal.kick_scale_survival}: robots drawn at "
                    f"{self.randomization_scale:.0%} of the randomisation")

    def _widen_commands(self, surv: float) -> None:
        """The command curriculum (``StageGoal.command_scale_*``): a full window of iterations at the
        current scale with the tracking and survival asked for widens the command ranges by one step.
        Commands already drawn stand until their resampling (``commands.resample_steps``)."""
        goal = self.goal
        if self.command_scale >= 1.0 or not self._window_full or surv < goal.kick_scale_survival:
            return
        gain = float(np.mean([w["gain"] for w in self.window]))
        if gain < goal.command_scale_gain:
            return
        self.command_scale = min(1.0, round(self.command_scale + goal.command_scale_step, 6))
        self._moved(f"tracking gain {gain:.2f} >= {goal.command_scale_gain}: commands at "
                    f"{self.command_scale:.0%} of the way to the stage's ranges")

    def save(self) -> None:
        cfg = self.cfg
        meta = {"config": to_dict(cfg), "stage": self.stage, "git": checkpoint.git_revision(), "hardware": hardware(),
                "wall_s": self.current_wall_s(), "engine": cfg.engine}
        checkpoint.save(self.ckpt_dir, self.learner.unreplicate(self.rts), meta)

    def run(self, budget: Budget) -> str | None:
        from tqdm import tqdm

        n = self.cfg.ppo.steps_per_iteration
        bar = tqdm(total=self.goal.max_steps, initial=self.steps, unit="step", unit_scale=True, desc=self.stage,
                   dynamic_ncols=True, mininterval=2.0)
        last_ckpt = time.time()
        try:
            while True:
                row, stats, surv, n_ep = self.iteration()
                budget.used_steps += n
                bar.update(n)
                bar.set_postfix(survival=f"{surv:.2f}", reward=f"{stats['reward_per_step']:.3f}",
                                sps=f"{row['steps_per_s']:.0f}", refresh=False)
                reason = self.advanced(stats, surv, n_ep)
                self._grow_kicks(surv)
                self._grow_randomization(surv)
                self._widen_commands(surv)
                self._lower_assist(surv)
                if reason is not None:
                    return reason
                if time.time() - last_ckpt >= self.cfg.checkpoint_every_s:
                    self.save()
                    last_ckpt = time.time()
                if budget.exhausted():
                    self.save()
                    return None
        finally:
            bar.close()
            self.logger.close()

    def iteration(self):
        """One PPO iteration, logged: its row, the learner's statistics, the window's survival and
        how many episodes' worth of steps the window holds."""
        n = self.cfg.ppo.steps_per_iteration
        t0 = time.time()
        self.rts, self.env_state, stats = self.learner.iteration(self.rts, self.env_state)
        stats = {k: float(np.asarray(v)[0]) for k, v in stats.items()}
        dt = time.time() - t0
        if self.kick_levels:
            levels = np.asarray(self.env_state.pipeline_state.kick_scale)
            self.kick_scale = float(np.mean(levels))
            stats["kick_level_full"] = float(np.mean(levels >= 1.0))   # the share of environments at full kicks
        self.steps += n
        self.window.append({"steps": n, "falls": stats["falls"], "gain": self._tracking_gain(stats),
                            **self._order_counts(stats)})
        surv, n_ep = _window_stats(self.window, self.env.cfg.episode_steps)
        self.wall_s = self.current_wall_s()
        row = {"env_steps": self.steps, "wall_s": self.wall_s, "steps_per_s": n / dt, "survival": surv,
               **_survival_per_order(self.window, self.env.cfg.episode_steps),
               "window_episodes": n_ep, **self._scales(), "tracking_gain": self._tracking_gain(stats),
               "mean_episode_length": stats["episode_length_sum"] / max(stats["episodes"], 1.0), **stats}
        self.logger.log(row, self.steps)
        self._iterations += 1
        if self.cfg.probe_every > 0 and self.env.cfg.commands.zero_probability < 1.0 \
                and self._iterations % self.cfg.probe_every == 0:
            self.probe()
        return row, stats, surv, n_ep

    @staticmethod
    def _order_counts(r: dict) -> dict:
        """An iteration's falls with a gait ordered and its share of such steps, where its row or
        statistics have them (a run logged by an older version has not)."""
        if "falls_gait" not in r or not np.isfinite(r["falls_gait"]):
            return {}
        return {"falls_gait": r["falls_gait"], "gait_share": r["gait/ordered"]}

    @functools.cached_property
    def _probe_env(self):
        """The stage's environment without the propelling assistant: the probe reads the policy alone."""
        return unassisted(self.env, self.cfg.engine)

    def probe(self) -> list[dict]:
        """The current policy's mode under fixed commands (``survival.command_response``): a row of
        ``probe.csv`` beside ``metrics.csv``, TensorBoard scalars and one line on the screen."""
        from tqdm import tqdm

        from bruce_rl.training.ppo import deterministic_policy
        from bruce_rl.training.survival import command_response

        if self._probe_act is None:   # compiled once: the parameters are an argument
            network = self.learner.network
            self._probe_act = jax.jit(lambda params, obs: deterministic_policy(network, params)(obs))
        ts = self.learner.unreplicate(self.rts)
        params = (ts.normalizer_params, ts.params.policy)
        result = command_response(self._probe_env, lambda obs: self._probe_act(params, obs))
        row = {"env_steps": self.steps, "wall_s": self.wall_s}
        for r in result:
            label = probe_label(r["command"])
            row.update({f"{label}/{k}": r[k] for k in ("vx", "vy", "yaw_rate", "falls")})
            for k in ("vx", "vy", "yaw_rate"):
                if np.isfinite(r[k]):   # NaN: every robot of the command fell
                    self.logger.tb.add_scalar(f"{self.stage}/probe/{label}/{k}", r[k], self.steps)
        path = self.logger.csv_path.with_name("probe.csv")
        new = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            if new:
                w.writeheader()
            w.writerow(row)
        falls = sum(r["falls"] for r in result)
        tqdm.write(f"[{self.stage}] probe at {self.steps:,} steps: " + ", ".join(
            f"{probe_label(r['command'])} -> {_probe_reading(r)}" for r in result)
            + f" (falls {falls}/{sum(r['episodes'] for r in result)})")
        return result

    def advanced(self, stats: dict, surv: float, n_ep: float) -> str | None:
        """Why the stage ends after this iteration (its criterion or its step budget), or None."""
        goal, steps = self.goal, self.steps
        tracking = self._tracking(stats)
        if self.kick_scale >= 1.0 and self.command_scale >= 1.0 and self.randomization_scale >= 1.0 \
                and not self.assisted and steps >= goal.min_steps and n_ep >= goal.min_episodes and surv >= goal.survival and \
                (goal.tracking <= 0 or tracking >= goal.tracking):
            return (f"criterion: survival {surv:.3f} >= {goal.survival} over {n_ep:.0f} episodes' steps"
                    + (f", tracking {tracking:.2f} >= {goal.tracking}" if goal.tracking > 0 else ""))
        if steps >= goal.max_steps:
            kicks = f", kicks at {self.kick_scale:.0%} of their speed" if self.kick_scale < 1.0 else ""
            kicks += f", the assistant at {self.assist_scale:.0%}" if self.assisted else ""
            kicks += f", commands at {self.command_scale:.0%}" if self.command_scale < 1.0 else ""
            kicks += f", robots at {self.randomization_scale:.0%} of the randomisation" \
                if self.randomization_scale < 1.0 else ""
            return f"step budget: {steps:,} >= {goal.max_steps:,} (survival {surv:.3f}{kicks})"
        return None


def tracking_gain(tracking: float, at_rest: float) -> float:
    """The share of the tracking reward that standing still would not earn, ``(tracking - at_rest) /
    (1 - at_rest)`` (``StageGoal.command_scale_gain``): 0 at rest, 1 tracking perfectly; 0 where
    every command is zero (nothing to follow) or ``at_rest`` is missing (rows before the metric)."""
    return 0.0 if at_rest > 1.0 - 1e-6 else (tracking - at_rest) / (1.0 - at_rest)


def probe_label(command) -> str:
    """``vx+0.2``, ``yaw+0.5``, ``zero``: the probe's name for a command [vx, vy, yaw rate]."""
    parts = [f"{name}{value:+g}" for name, value in zip(("vx", "vy", "yaw"), command) if value != 0.0]
    return ",".join(parts) or "zero"


def _probe_reading(r: dict) -> str:
    """The reading of the commanded axis (vx, vy or yaw rate; planar speed for zero)."""
    c = r["command"]
    if c[2] != 0.0:
        return f"{r['yaw_rate']:+.2f} rad/s"
    if c[1] != 0.0:
        return f"{r['vy']:+.3f} m/s"
    if c[0] != 0.0:
        return f"{r['vx']:+.3f} m/s"
    return f"{np.hypot(r['vx'], r['vy']):.3f} m/s"


def cfg_scale(env, term: str) -> float:
    return float(getattr(env.cfg.reward_scales, term))


def export_policy(directory: Path, cfg: TrainConfig, stage: str, env, ts, steps: int, wall_s: float,
                  command: str | None = None, warm_start: str | None = None) -> Path:
    """``warm_start``: what the stage started from (the previous stage's name or a checkpoint path),
    so a policy trained over several runs can be traced back through them."""
    import sys

    meta = {"ppo": to_dict(cfg.ppo), "env": to_dict(env.cfg), "stage": stage,
            "observation_size": env.observation_size, "privileged_size": env.privileged_size,
            "action_size": env.action_size, "actuators": list(_actuators()),
            "provenance": {"command": command or " ".join(["bruce-rl", *sys.argv[1:]]),
                           "git": checkpoint.git_revision(), "stage_steps": steps, "stage_wall_s": wall_s,
                           "warm_start": warm_start,
                           "engine": cfg.engine, "hardware": hardware(),
                           "date": time.strftime("%Y-%m-%dT%H:%M:%S")}}
    return checkpoint.save_policy(directory, ts.normalizer_params, ts.params.policy, meta)


def _actuators():
    from bruce_rl.model import ACTUATORS

    return ACTUATORS


def unassisted(env, engine: str = "mujoco"):
    """``env`` without the training aids that move during training, the propelling assistant
    (``env.assist_gain``), the per-environment kick levels (``disturbances.kick_level_up``) and
    the trigger's teacher (``gait.trigger_teacher``), every episode from the standing keyframe (no ``start_states``): what the policy does alone,
    under the kicks it is given (``env`` itself where it has none of them)."""
    from bruce_rl.env.locomotion import LocomotionEnv

    alone = env.cfg.without_training_aids()
    return env if alone == env.cfg else LocomotionEnv.from_config(alone, engine)


def _end_of_stage(cfg, stage, stage_dir, rec, progress, say, env) -> None:
    """Evaluation in MuJoCo C (policy and zero action under the stage's disturbances, without the
    propelling assistant) and a video."""
    from bruce_rl.training.checkpoint import load_policy
    from bruce_rl.training.ppo import deterministic_policy
    from bruce_rl.training.survival import survival

    env = unassisted(env)
    network, params, _ = load_policy(stage_dir / "policy")
    policy = deterministic_policy(network, params)
    video_steps = min(int(round(cfg.video_seconds / env.cfg.control_dt_s)), env.cfg.episode_steps)
    if cfg.eval_episodes <= 0 and video_steps <= 0:
        return
    n = max(cfg.eval_episodes, 1)
    say(f"[{stage}] evaluating {n} episodes of {env.cfg.episode_steps * env.cfg.control_dt_s:.0f} s in MuJoCo C ...")
    result = survival(env, policy, n, progress=say, record_steps=video_steps)
    frames = result.pop("frames", None)
    if cfg.eval_episodes > 0:
        rec["eval"] = {"policy": result, "zero_action": survival(env, None, n, progress=say)}
        say(f"[{stage}] survival: policy {rec['eval']['policy']['survival']:.0%}, "
            f"zero action {rec['eval']['zero_action']['survival']:.0%}")
        progress.save()
    if frames is not None:
        try:
            from bruce_rl.render import write_video

            write_video(env.model, frames, stage_dir / "video.mp4")  # the first evaluation episode
            say(f"[{stage}] video: {stage_dir / 'video.mp4'}")
        except Exception as e:  # a machine without an OpenGL context still trains
            say(f"[{stage}] no video ({type(e).__name__}: {e}); set MUJOCO_GL=egl or osmesa")


def copy_policy(run_dir: Path, stage: str, dest: Path) -> Path:
    src = Path(run_dir) / stage / "policy"
    if not (src / "policy.json").is_file():
        raise UserError(f"stage {stage} of {run_dir} has no exported policy yet")
    dest.mkdir(parents=True, exist_ok=True)
    for f in ("policy.msgpack", "policy.json"):
        shutil.copy2(src / f, dest / f)
    return dest
