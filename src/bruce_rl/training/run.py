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
import json
import platform
import shutil
import time
from collections import deque
from pathlib import Path

import jax
import numpy as np

from bruce_rl.config_io import from_dict, to_dict
from bruce_rl.files import UserError, atomic_write
from bruce_rl.training import checkpoint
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
    for stage in cfg.stages:   # a bad env setting fails here, before the run folder exists
        try:
            env_config(cfg, stage)
        except ValueError as e:
            raise UserError(f"stage {stage}: {e}") from None
    if cfg.init_from:          # and so does a warm start from nowhere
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
            with open(self.csv_path) as f:
                self.rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]

    def log(self, row: dict, total_steps: int):
        self.rows.append(row)
        for k, v in row.items():
            self.tb.add_scalar(f"{self.stage}/{k}", v, total_steps)
        keys = list(row)
        new = not self.csv_path.exists()
        with open(self.csv_path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)
            f.flush()

    def close(self):
        self.tb.flush()
        self.tb.close()


def plot_curves(rows: list[dict], path: Path, stage: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        return
    steps = np.array([r["env_steps"] for r in rows]) / 1e6
    fig, ax = plt.subplots(2, 2, figsize=(11, 7))
    ax[0, 0].plot(steps, [r["survival"] for r in rows])
    ax[0, 0].set(title="20 s survival (training episodes)", ylim=(0, 1.02))
    ax[0, 1].plot(steps, [r["reward_per_step"] for r in rows])
    ax[0, 1].set(title="reward per step")
    for k in sorted(k for k in rows[0] if k.startswith("reward/")):
        ax[1, 0].plot(steps, [r[k] for r in rows], label=k[7:])
    ax[1, 0].set(title="reward terms (scaled, per step)")
    ax[1, 0].legend(fontsize=6, ncol=2)
    for k in ("loss/policy_loss", "loss/v_loss", "loss/kl_mean"):
        ax[1, 1].plot(steps, [r[k] for r in rows], label=k[5:])
    ax[1, 1].set(title="PPO losses", yscale="symlog")
    ax[1, 1].legend(fontsize=7)
    for a in ax.flat:
        a.set_xlabel("env steps (M)")
        a.grid(alpha=0.3)
    fig.suptitle(f"stage {stage}")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


def _window_stats(window: deque, episode_steps: int) -> tuple[float, float]:
    """Survival over a full episode from the fall rate: ``exp(-episode_steps * falls / steps)``.

    Counting falls per step rather than per finished episode keeps the estimate honest while the
    episodes are young (early on, only falls can finish one). Also returns how many episodes' worth
    of steps the window holds.
    """
    steps = sum(w["steps"] for w in window)
    falls = sum(w["falls"] for w in window)
    return float(np.exp(-episode_steps * falls / max(steps, 1))), steps / episode_steps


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
    from tqdm import tqdm

    from bruce_rl.training.ppo import Learner

    goal = cfg.goal(stage)
    stage_dir = run_dir / stage
    ckpt_dir = stage_dir / "checkpoints"
    stage_dir.mkdir(parents=True, exist_ok=True)
    env = stage_env(cfg, stage, run_dir=run_dir)
    learner = Learner(env, cfg.ppo)
    ts = learner.init(cfg.ppo.seed)
    own = checkpoint.latest(ckpt_dir)
    if own is not None:
        ts, meta = checkpoint.load(own, ts)
        say(f"[{stage}] resuming from {own.name} ({int(ts.env_steps):,} steps)")
    elif previous is not None:
        prev = checkpoint.latest(run_dir / previous / "checkpoints")
        if prev is None:
            raise UserError(f"stage {previous} has no checkpoint to warm-start {stage} from: run it first")
        ts, _ = checkpoint.load(prev, ts)
        ts = _warm_started(ts, cfg.ppo, goal)
        say(f"[{stage}] warm start from {previous} ({prev.name}): parameters, value, normaliser, optimiser state")
    elif cfg.init_from:
        src = init_source(cfg.init_from)
        ts, _ = checkpoint.load(src, ts)
        ts = _warm_started(ts, cfg.ppo, goal)
        previous = str(src)
        say(f"[{stage}] warm start from {src}: parameters, value, normaliser, optimiser state")
    rec.update(status="running", warm_start=previous)
    progress.save()

    wall0 = float(rec.get("wall_s", 0.0))
    t_stage = time.time()
    logger = Logger(run_dir, stage)
    window = deque(maxlen=goal.window)
    for r in logger.rows[-goal.window:]:
        window.append({"steps": cfg.ppo.steps_per_iteration, "falls": r["falls"]})
    key = jax.random.PRNGKey(cfg.ppo.seed + int(ts.env_steps))
    rts = learner.replicate(ts)
    env_state = learner.reset_envs(key)
    steps = int(ts.env_steps)
    bar = tqdm(total=goal.max_steps, initial=steps, unit="step", unit_scale=True, desc=stage, dynamic_ncols=True,
               mininterval=2.0)
    last_ckpt = time.time()
    reason = None

    def save():
        meta = {"config": to_dict(cfg), "stage": stage, "git": checkpoint.git_revision(), "hardware": hardware(),
                "wall_s": wall0 + time.time() - t_stage, "engine": cfg.engine}
        checkpoint.save(ckpt_dir, learner.unreplicate(rts), meta)

    try:
        while True:
            t0 = time.time()
            rts, env_state, stats = learner.iteration(rts, env_state)
            stats = {k: float(np.asarray(v)[0]) for k, v in stats.items()}
            dt = time.time() - t0
            steps += cfg.ppo.steps_per_iteration
            budget.used_steps += cfg.ppo.steps_per_iteration
            window.append({"steps": cfg.ppo.steps_per_iteration, "falls": stats["falls"]})
            surv, n_ep = _window_stats(window, env.cfg.episode_steps)
            row = {"env_steps": steps, "wall_s": wall0 + time.time() - t_stage,
                   "steps_per_s": cfg.ppo.steps_per_iteration / dt, "survival": surv, "window_episodes": n_ep,
                   "mean_episode_length": stats["episode_length_sum"] / max(stats["episodes"], 1.0), **stats}
            logger.log(row, steps)
            bar.update(cfg.ppo.steps_per_iteration)
            bar.set_postfix(survival=f"{surv:.2f}", reward=f"{stats['reward_per_step']:.3f}",
                            sps=f"{row['steps_per_s']:.0f}", refresh=False)
            tracking = stats.get("reward/tracking_lin_vel", 0.0) / max(cfg_scale(env, "tracking_lin_vel"), 1e-9)
            if steps >= goal.min_steps and n_ep >= goal.min_episodes and surv >= goal.survival and \
                    (goal.tracking <= 0 or tracking >= goal.tracking):
                reason = (f"criterion: survival {surv:.3f} >= {goal.survival} over {n_ep:.0f} episodes' steps"
                          + (f", tracking {tracking:.2f} >= {goal.tracking}" if goal.tracking > 0 else ""))
                break
            if steps >= goal.max_steps:
                reason = f"step budget: {steps:,} >= {goal.max_steps:,} (survival {surv:.3f})"
                break
            if time.time() - last_ckpt >= cfg.checkpoint_every_s:
                save()
                last_ckpt = time.time()
            if budget.exhausted():
                save()
                rec.update(steps=steps, wall_s=row["wall_s"])
                progress.save()
                break
    finally:
        bar.close()
        logger.close()

    done = reason is not None
    if done:
        save()
        wall = wall0 + time.time() - t_stage
        say(f"[{stage}] advanced after {steps:,} steps, {wall / 60:.1f} min: {reason} "
            f"(evaluated once training is over)")
    else:
        # Out of budget mid-stage: export (and, after training, evaluate) the policy as it stands, so
        # a run cut short still says what it reached (``--resume`` continues training and overwrites both).
        wall = rec["wall_s"]
        say(f"[{stage}] budget reached after {steps:,} steps: exporting the policy as it stands "
            f"(evaluated once training is over)")
    export_policy(stage_dir / "policy", cfg, stage, env, learner.unreplicate(rts), steps, wall,
                  warm_start=rec.get("warm_start"))
    plot_curves(logger.rows, stage_dir / "curves.png", stage)
    if done:
        rec.update(status="done", steps=steps, wall_s=wall, reason=reason, steps_per_s=steps / max(wall, 1e-9))
    else:
        rec["eval_steps"] = steps
    rec["eval_pending"] = True
    progress.save()
    return done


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


def _end_of_stage(cfg, stage, stage_dir, rec, progress, say, env) -> None:
    """Evaluation in MuJoCo C (policy and zero action under the stage's disturbances) and a video."""
    from bruce_rl.training.checkpoint import load_policy
    from bruce_rl.training.ppo import deterministic_policy
    from bruce_rl.training.survival import survival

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
