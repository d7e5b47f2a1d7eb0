"""``bruce-rl train``: curriculum PPO, resumable (``add_cli`` registers it on ``bruce-rl``'s parser)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bruce_rl.engines import ENGINES
from bruce_rl.env.config import STAGES
from bruce_rl.files import UserError, refuse_flags


def _settings(args: argparse.Namespace) -> list[str]:
    """``--set`` with ``--stage``, ``--engine`` and ``--init-from`` appended as settings."""
    settings = list(args.set or [])
    if args.stage not in (None, "all"):
        stages = [s.strip() for s in args.stage.split(",")]
        bad = [s for s in stages if s not in STAGES]
        if bad:
            raise UserError(f"--stage {args.stage}: unknown stage(s) {bad}; choose from {', '.join(STAGES)} or all")
        settings.append("stages=" + json.dumps(stages))
    if args.engine:
        settings.append(f"engine={args.engine}")
    if args.init_from:
        settings.append("init_from=" + json.dumps(str(args.init_from)))
    return settings


def cmd_train(args: argparse.Namespace) -> int:
    from bruce_rl.training import config as tconfig
    from bruce_rl.training.run import copy_policy, train

    if args.steps is not None and args.minutes is not None:
        raise UserError("give --steps or --minutes, not both")
    if args.resume:
        refuse_flags({"--config": args.config, "--set": args.set, "--stage": args.stage, "--engine": args.engine,
                      "--init-from": args.init_from},
                     "--resume continues a run with the configuration it was started with",
                     "or start a new run in another --run-dir")
    cfg = tconfig.load(args.config, _settings(args))
    run_dir = Path(args.run_dir)
    result = train(cfg, run_dir, resume=args.resume, steps=args.steps, minutes=args.minutes,
                   say=lambda m: print(m, flush=True))
    if args.export:
        done = [s for s, r in result["stages"].items() if r.get("status") == "done"]
        if not done:
            raise UserError("--export: no stage has finished yet")
        dest = copy_policy(run_dir, done[-1], Path(args.export))
        print(f"exported the {done[-1]} policy to {dest}")
    return 0


def add_cli(subparsers) -> None:
    """``bruce-rl train``."""
    p = subparsers.add_parser("train", help=f"curriculum PPO (Brax): {', '.join(STAGES)}; resumable")
    p.add_argument("--stage", default=None,
                   help=f"{', '.join(STAGES)}, a comma list of them, or all (the default)")
    p.add_argument("--engine", default=None, choices=list(ENGINES), help="physics (default mujoco)")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, help="env steps this invocation may spend (then --resume)")
    budget.add_argument("--minutes", type=float, help="wall time this invocation may spend (then --resume)")
    p.add_argument("--run-dir", default="runs/bruce", help="run folder (checkpoints, logs, plots, videos)")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its last checkpoint")
    p.add_argument("--config", help="JSON file of TrainConfig settings")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a setting, e.g. ppo.learning_rate=1e-4, kicks.max_steps=2e6, env.action_scale=0.3")
    p.add_argument("--export", help="copy the last finished stage's policy to this folder (e.g. policies/walk)")
    p.add_argument("--init-from", help="warm-start the first stage from this checkpoint (a step_*.msgpack, a "
                                       "checkpoints folder or a stage folder of another run)")
    p.set_defaults(func=cmd_train)
