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
    from bruce_rl.training.config import parse_stages

    settings = list(args.set or [])
    stages = parse_stages(args.stage)
    if stages is not None:
        settings.append("stages=" + json.dumps(list(stages)))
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
    run_dir = _join_hosts(args, Path(args.run_dir))
    result = train(cfg, run_dir, resume=args.resume, steps=args.steps, minutes=args.minutes,
                   say=lambda m: print(m, flush=True))
    if args.export:
        done = [s for s, r in result["stages"].items() if r.get("status") == "done"]
        if not done:
            raise UserError("--export: no stage has finished yet")
        dest = copy_policy(run_dir, done[-1], Path(args.export))
        print(f"exported the {done[-1]} policy to {dest}")
    return 0


def _join_hosts(args: argparse.Namespace, run_dir: Path) -> Path:
    """With ``--coordinator``: join the other hosts (``jax.distributed.initialize``) before anything
    builds a learner; each host trains ``ppo.num_envs`` of its own and keeps its own run folder
    (host 0 ``--run-dir``, host i ``--run-dir/host<i>``: the same parameters, written apart)."""
    given = {"--num-processes": args.num_processes, "--process-id": args.process_id}
    if args.coordinator is None:
        refuse_flags(given, "without --coordinator this is the only host", "or give --coordinator HOST:PORT too")
        return run_dir
    missing = [k for k, v in given.items() if v is None]
    if missing:
        raise UserError(f"--coordinator needs {' and '.join(missing)}: e.g. --num-processes 2 --process-id 0 on "
                        "the first host and --process-id 1 on the second")
    if not 0 <= args.process_id < args.num_processes:
        raise UserError(f"--process-id must be in [0, {args.num_processes}), got {args.process_id}")
    if args.minutes is not None:
        raise UserError("--minutes across hosts: each host's clock would stop it at another iteration and leave "
                        "the others waiting; give --steps (the same on every host)")
    import jax

    # CPU devices reduce across processes through gloo (no effect on GPU or TPU devices); asked
    # before anything starts a JAX backend, as initialize must be
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=args.coordinator, num_processes=args.num_processes,
                               process_id=args.process_id)
    return run_dir if args.process_id == 0 else run_dir / f"host{args.process_id}"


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
    hosts = p.add_argument_group("several hosts (jax.distributed)")
    hosts.add_argument("--coordinator", metavar="HOST:PORT", help="address of host 0, the same on every host")
    hosts.add_argument("--num-processes", type=int, help="how many hosts train together")
    hosts.add_argument("--process-id", type=int, help="this host's index, 0 on the coordinator")
    p.set_defaults(func=cmd_train)
