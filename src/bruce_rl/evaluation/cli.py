"""``bruce-rl eval`` and ``bruce-rl report`` (registered by ``add_cli(subparsers)``)."""

from __future__ import annotations

import argparse
import os

from bruce_rl.engines import ENGINES
from bruce_rl.evaluation.scenarios import SCENARIOS, SUITES

#: The suite's engines: MuJoCo C and MJX, the two it is tested on (Warp is not offered).
EVAL_ENGINES = tuple(e for e in ENGINES if e != "warp")


def cmd_eval(args: argparse.Namespace) -> int:
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("MUJOCO_GL", "egl")   # videos render offscreen (before mujoco renders)
    from bruce_rl.evaluation.suite import run_suite

    only = tuple(args.only.split(",")) if args.only else None
    from bruce_rl.files import UserError, refuse_flags

    if only and any(o not in SCENARIOS for o in only):
        raise UserError(f"--only takes a comma list of {', '.join(SCENARIOS)}, got {args.only!r}")
    if args.controller == "mpc":
        refuse_flags({"--policy": args.policy, "--engine-gap": args.engine_gap,
                      "--engine": args.engine if args.engine != "mujoco" else None},
                     "--controller mpc runs the model-based baseline in its own MuJoCo C loop",
                     "or use --controller rl")
    run_suite(policy=args.policy or "zero", engine=args.engine, suite_name=args.suite, episodes=args.episodes, out=args.out,
              controller=args.controller, engine_gap_engine=args.engine_gap, only=only or SCENARIOS,
              videos=not args.no_video)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bruce_rl.evaluation.report import write_report

    path = write_report(Path(args.dir), Path(args.output) if args.output else None)
    print(f"wrote {path}")
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser("eval", help="sim-to-sim evaluation suite of a policy (the paper's §V experiments)")
    p.add_argument("--policy", default=None,
                   help="policy folder (policy.json + policy.msgpack) or 'zero' (the default for --controller rl)")
    p.add_argument("--controller", default="rl", choices=["rl", "mpc"],
                   help="rl: the policy; mpc: the model-based baseline through the same scenarios")
    p.add_argument("--engine", default="mujoco", choices=list(EVAL_ENGINES), help="physics engine (default MuJoCo C)")
    p.add_argument("--engine-gap", default=None, choices=list(EVAL_ENGINES),
                   help="also run the training-floor scenarios on this engine and tabulate the differences "
                        "(MJX compiles for minutes on a CPU)")
    p.add_argument("--suite", default="paper", choices=list(SUITES))
    p.add_argument("--episodes", type=int, default=None, help="episodes per scenario (paper 10, quick 1)")
    p.add_argument("--only", default=None, help=f"comma list of scenarios: {','.join(SCENARIOS)}")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--out", default="eval", help="output folder (results.json, results.md, runs.csv, PNG, MP4)")
    p.set_defaults(func=cmd_eval)
    r = subparsers.add_parser("report", help="one self-contained HTML page of an evaluation or a training run")
    r.add_argument("dir", help="an eval folder (results.json) or a run folder (runs/NAME)")
    r.add_argument("--output", default=None, help="HTML file (default DIR/report.html)")
    r.set_defaults(func=cmd_report)
