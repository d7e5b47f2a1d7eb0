"""Smoke mode: ``BRUCE_RL_SMOKE=1`` runs every ``bruce-rl`` command at the smallest size that
still goes through its whole code path (tests/test_docs_commands.py runs the documentation's
commands so).

One hook: ``bruce-rl``'s ``main`` passes the parsed arguments through ``shrink`` before running
the command, which caps environments, steps, episodes, seconds, repeats and lists; nothing below
the command line reads the variable. What a command writes keeps its format (a run folder with
checkpoints, policies, evaluation and video; an eval folder; JSON, MP4, ONNX), only its numbers
mean nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import os

from bruce_rl.env.config import STAGES

ENV = "BRUCE_RL_SMOKE"

# One PPO iteration per stage on a tiny batch (8 envs x 10 steps x 2 minibatches = 160 env steps)
# and tiny networks; every stage ends on its step budget and exports its policy. The end-of-stage
# evaluation and video are off (each compiles another batched step: ~8 s a stage);
# tests/test_training.py runs them.
TRAIN_SETTINGS = (
    "ppo.num_envs=8", "ppo.unroll_length=10", "ppo.batch_size=8", "ppo.num_minibatches=2",
    "ppo.num_updates_per_batch=1", "ppo.policy_hidden=[16, 16]", "ppo.value_hidden=[16, 16]",
    "env.episode_steps=20", "eval_episodes=0", "video_seconds=0",
    *(f"{stage}.{key}" for stage in STAGES
      for key in ("max_steps=160", "min_steps=0")),
)
SECONDS = 0.2              # simulated time of play, mpc, deploy-sim, bench balance, model parity
RECORD_SECONDS = 2.4       # mpc --record-reference: the controller starts stepping at 2.0 s (stand,
#                            shift, settle) and the 4-harmonic fit needs >= 9 samples at 50 Hz after it


def active() -> bool:
    return os.environ.get(ENV, "") not in ("", "0")


def _cap(value, cap):
    return cap if value is None else min(value, cap)


def eval_suite(name: str, episodes: int | None):
    """Suite ``name`` with one episode of about a second per run (past the pushes at 0.66 s), every
    scenario, surface, push, command and friction kept; the model-based baseline's runs (Python
    QPs, slower than real time) stop at 0.3 s, before the pushes."""
    from bruce_rl.evaluation import scenarios

    s = scenarios.suite(name, episodes)
    r = dataclasses.replace
    return r(s, episodes=1, surfaces=r(s.surfaces, duration_s=1.0),
             pushes=tuple(r(p, duration_s=1.0) for p in s.pushes), one_leg=r(s.one_leg, duration_s=1.0),
             walking=r(s.walking, settle_s=0.5, measure_s=0.5), sweep=r(s.sweep, duration_s=0.6, settle_s=0.3),
             robustness=r(s.robustness, randomized_s=1.0, friction_s=1.0), mpc_max_s=0.3)


def shrink(args: argparse.Namespace) -> argparse.Namespace:
    """``args`` as smoke mode runs them (unchanged unless ``BRUCE_RL_SMOKE`` is set)."""
    if not active():
        return args
    group = args.group
    command = getattr(args, "command", None) if group in ("model", "bench") else None
    a = args
    if group == "train":
        a.minutes = a.steps = None          # the stages' step budgets below end the run
        if not a.resume:                    # a resumed run keeps the settings it was started with
            a.set = [*(a.set or []), *TRAIN_SETTINGS]
    elif group == "ablation":
        a.minutes = a.steps = None
        a.set = [*(a.set or []), *TRAIN_SETTINGS]
        a.episodes, a.seconds = min(a.episodes, 2), min(a.seconds, SECONDS)
        a.seeds, a.variants = a.seeds.split(",")[0], ",".join(a.variants.split(",")[:2])
    elif group == "play":
        a.seconds = min(a.seconds, SECONDS)
    elif group == "mpc":
        a.seconds = min(a.seconds, RECORD_SECONDS if a.record_reference else SECONDS)
    elif group == "eval":
        a.suite = eval_suite(a.suite, a.episodes)
        if a.controller == "sampling":
            a.population = min(a.population or 64, 4)
    elif group == "randomization":
        # one row (each builds and compiles its own environment)
        a.episodes, a.seconds = min(a.episodes, 2), min(a.seconds, SECONDS)
        a.components = (a.components or "nominal").split(",")[0]
    elif group == "recovery-starts":
        a.speeds, a.directions = a.speeds.split(",")[0], 1
        a.record, a.hold, a.population = min(a.record, 0.1), min(a.hold, 0.1), min(a.population, 4)
    elif group == "deploy-sim":
        a.episodes, a.seconds = min(a.episodes, 1), min(a.seconds, SECONDS)
    elif (group, command) == ("model", "parity"):
        a.seconds = min(a.seconds, SECONDS)
    elif (group, command) == ("bench", "sim"):
        a.envs, a.steps, a.repeats = _cap(a.envs, 2), min(a.steps, 10), 1
    elif (group, command) == ("bench", "compile"):
        # one variant, the step only: the rollout and the iteration hold the same step and cost
        # 2-3 x its compile (docs/benchmarks.md, "Compile time")
        a.envs, a.variants, a.only = _cap(a.envs, 2), a.variants.split(",")[0], "step"
    elif (group, command) == ("bench", "formulations"):
        # callgrind runs one valgrind'ed Python per formulation (~25 s each): the baseline alone
        a.envs, a.steps, a.repeats, a.only = min(a.envs, 2), min(a.steps, 10), 1, a.only or "serial"
    elif (group, command) == ("bench", "env"):
        a.envs, a.steps, a.repeats = min(a.envs, 2), min(a.steps, 5), 1
    elif (group, command) == ("bench", "balance"):
        a.episodes, a.seconds = min(a.episodes, 2), min(a.seconds, SECONDS)
        a.noise, a.gains, a.fit_frames = a.noise[:1], a.gains[:1], a.fit_frames[:1]
    elif (group, command) == ("bench", "mpc"):
        a.seconds = min(a.seconds, 0.3)     # 150 ticks: 50 of warm-up, 100 timed
    elif (group, command) == ("bench", "inference"):
        a.calls, a.warmup = min(a.calls, 20), min(a.warmup, 2)
    return a
