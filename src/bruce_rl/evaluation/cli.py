"""``bruce-rl eval``, ``bruce-rl report`` and ``bruce-rl ablation`` (registered by ``add_cli(subparsers)``)."""

from __future__ import annotations

import argparse
import os

from bruce_rl.engines import ENGINES
from bruce_rl.evaluation.scenarios import DEFAULT_SCENARIOS, SCENARIOS, SUITES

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
    if args.controller != "rl":
        flags = {"--policy": args.policy, "--engine-gap": args.engine_gap,
                 "--engine": args.engine if args.engine != "mujoco" else None}
        if args.controller == "sampling":
            flags["--state"] = args.state
        else:
            flags["--population"] = args.population
        who = "the model-based baseline" if args.controller == "mpc" else "the sampling oracle (true state)"
        flags["--push-stepping"] = args.push_stepping
        refuse_flags(flags, f"--controller {args.controller} runs {who} in its own MuJoCo C loop",
                     "or use --controller rl")
    else:
        refuse_flags({"--state": args.state}, "--state is what the model-based baseline reads (the policy always "
                     "reads its sensors)", "or use --controller mpc")
        refuse_flags({"--population": args.population}, "--population is the sampling oracle's",
                     "or use --controller sampling")
    run_suite(policy=args.policy or "zero", engine=args.engine, suite_name=args.suite, episodes=args.episodes, out=args.out,
              controller=args.controller, engine_gap_engine=args.engine_gap, only=only or DEFAULT_SCENARIOS,
              videos=not args.no_video, mpc_state=args.state or "true", sampling_population=args.population or 64,
              push_stepping=args.push_stepping)
    return 0


def cmd_ablation(args: argparse.Namespace) -> int:
    from bruce_rl.env.config import STAGES
    from bruce_rl.evaluation import ablation

    variants = ablation.parse_list(args.variants, ablation.VARIANTS, "--variants")
    stages = ablation.parse_list(args.stage, STAGES, "--stage")
    try:
        seeds = [int(s) for s in ablation.parse_list(args.seeds, None, "--seeds")]
    except ValueError:
        from bruce_rl.files import UserError

        raise UserError(f"--seeds takes a comma list of integers, got {args.seeds!r}") from None
    minutes = None if args.steps is not None or args.stage_budgets else args.minutes
    ablation.run(args.out, variants, seeds, stages, tuple(args.set or ()), minutes=minutes, steps=args.steps,
                 episodes=args.episodes, seconds=args.seconds, kick_scale=args.kick_scale,
                 say=lambda m: print(m, flush=True), jobs=args.jobs)
    return 0


def cmd_randomization(args: argparse.Namespace) -> int:
    from bruce_rl.evaluation import randomization

    rows = randomization.parse_rows(args.components)
    randomization.run(args.policy, args.out, rows, episodes=args.episodes, seconds=args.seconds,
                      kick_scale=args.kick_scale, seed=args.seed, say=lambda m: print(m, flush=True))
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
    p.add_argument("--controller", default="rl", choices=["rl", "mpc", "sampling"],
                   help="rl: the policy; mpc: the model-based baseline through the same scenarios; sampling: "
                        "the predictive-sampling oracle on the exact model (can this body recover it at all? "
                        "zero-command scenarios only: --only push,envelope,one_leg)")
    p.add_argument("--engine", default="mujoco", choices=list(EVAL_ENGINES), help="physics engine (default MuJoCo C)")
    # default None, so that --controller rl can refuse it
    p.add_argument("--state", default=None, choices=["true", "estimated"],
                   help="--controller mpc: what it reads, the simulator's state (true, the default) or the state "
                        "estimated from the IMU and motor encoders with the policy's sensor noise, IMU tilt and "
                        "observation delay (control/estimator.py)")
    p.add_argument("--population", type=int, default=None,
                   help="--controller sampling: rollouts per decision (default 64)")
    p.add_argument("--engine-gap", default=None, choices=list(EVAL_ENGINES),
                   help="also run the training-floor scenarios on this engine and tabulate the differences "
                        "(MJX compiles for minutes on a CPU)")
    p.add_argument("--suite", default="paper", choices=list(SUITES))
    p.add_argument("--episodes", type=int, default=None, help="episodes per scenario (paper 10, quick 1)")
    p.add_argument("--only", default=None,
                   help=f"comma list of scenarios: {','.join(SCENARIOS)} (default: all but envelope)")
    p.add_argument("--push-stepping", action="store_true",
                   help="the push and one-leg scenarios with the order to step in place: how the policy's stepping "
                        "gait recovers the same pushes (the paper's pushes find the robot standing)")
    p.add_argument("--no-video", action="store_true")
    p.add_argument("--out", default="eval", help="output folder (results.json, results.md, runs.csv, PNG, MP4)")
    p.set_defaults(func=cmd_eval)
    a = subparsers.add_parser("ablation", help="train the same stages on each training model (serial, closed, "
                                               "backlash, poly) and evaluate every policy on the closed-chain test robot")
    a.add_argument("--out", default="runs/ablation", help="folder of the runs and the results")
    a.add_argument("--variants", default="serial,closed,backlash,poly", help="comma list of training models")
    a.add_argument("--seeds", default="0,1,2", help="comma list of PPO seeds (one run per variant and seed)")
    a.add_argument("--stage", default="stand,kicks", help="comma list of the stages every run trains")
    budget = a.add_mutually_exclusive_group()
    budget.add_argument("--minutes", type=float, default=15.0, help="wall time per run (default 15)")
    budget.add_argument("--steps", type=int, default=None, help="env steps per run instead of minutes")
    budget.add_argument("--stage-budgets", action="store_true",
                        help="no per-run limit: every stage trains to its own budget (--set STAGE.max_steps=N, "
                             "STAGE.min_steps=N for the same steps in every run); a resumed run only completes it")
    a.add_argument("--episodes", type=int, default=100, help="evaluation episodes per policy and robot")
    a.add_argument("--seconds", type=float, default=20.0, help="length of an evaluation episode")
    a.add_argument("--kick-scale", type=float, default=1.0,
                   help="the evaluation's kicks at this fraction of the stage's speeds (default 1; the push "
                        "curriculum trains the kicks stage from 0)")
    a.add_argument("--set", action="append", metavar="KEY=VALUE", help="a training setting for every run")
    a.add_argument("--jobs", type=int, default=1,
                   help="runs trained at once, each in its own process on its share of the cores, its output in "
                        "RUN/train.log (default 1: one run at a time on every core)")
    a.set_defaults(func=cmd_ablation)
    d = subparsers.add_parser("randomization", help="survival of a policy on the nominal robot, with each component "
                                                    "of the paper's randomisation alone, with all, and as trained")
    d.add_argument("--policy", required=True, help="policy folder (policy.json + policy.msgpack)")
    d.add_argument("--components", default=None,
                   help="comma list of nominal, mass, kp, com, feet, backlash, constraint_stiffness, action_delay, "
                        "obs_delay, sensor_noise, imu, all, trained (default: every one)")
    d.add_argument("--episodes", type=int, default=100, help="episodes per row (default 100)")
    d.add_argument("--seconds", type=float, default=20.0, help="length of an episode (default 20, one training episode)")
    d.add_argument("--kick-scale", type=float, default=1.0,
                   help="the policy's stage's kicks at this fraction of their speed (default 1)")
    d.add_argument("--seed", type=int, default=1234)
    d.add_argument("--out", default="eval/randomization", help="output folder (randomization.json, .csv, .md, .png)")
    d.set_defaults(func=cmd_randomization)
    r = subparsers.add_parser("report", help="one self-contained HTML page of an evaluation or a training run")
    r.add_argument("dir", help="an eval folder (results.json) or a run folder (runs/NAME)")
    r.add_argument("--output", default=None, help="HTML file (default DIR/report.html)")
    r.set_defaults(func=cmd_report)
