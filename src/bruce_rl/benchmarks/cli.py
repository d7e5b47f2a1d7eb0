"""``bruce-rl bench sim|compile|formulations|env|balance|gpu-check|mpc``: commands that print numbers (``add_cli`` registers
the group on ``bruce-rl``'s parser and returns its subparsers, for other layers' benchmarks)."""

from __future__ import annotations

import argparse
import json

from bruce_rl.engines import ENGINES
from bruce_rl.env.config import STAGES
from bruce_rl.files import atomic_write, refuse_flags
from bruce_rl.model.builder import FIVE_BAR_REPRESENTATIONS, FOUR_BAR_REPRESENTATIONS


def _progress(msg: str) -> None:
    print(msg, flush=True)


def _write_json(path: str | None, result) -> None:
    """A benchmark's result to ``path`` (atomically), when one was given."""
    if path:
        atomic_write(path, json.dumps(result, indent=2))
        print(f"wrote {path}")


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import sim

    if args.engine != "mujoco":
        refuse_flags({"--threads": args.threads}, f"--engine {args.engine} runs on JAX's devices, not MuJoCo C's "
                                                  "threads", "or use --engine mujoco")
    config = sim.SimBenchConfig(engine=args.engine, envs=args.envs, steps=args.steps, hold=args.hold,
                                variants=sim.parse_variants(args.variants), repeats=args.repeats,
                                model_xml=tuple(args.model_xml or ()), seed=args.seed, nthreads=args.threads or 0,
                                four_bar=args.four_bar, five_bar=args.five_bar)
    result = sim.run(config, progress=_progress)
    print()
    print(sim.markdown(result))
    sim.write_outputs(result, args.json, args.markdown)
    for path in (args.json, args.markdown):
        if path:
            print(f"wrote {path}")
    return 0


def cmd_bench_compile(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import compile as compile_bench
    from bruce_rl.benchmarks import sim

    config = compile_bench.CompileBenchConfig(engine=args.engine, envs=args.envs,
                                              variants=sim.parse_variants(args.variants),
                                              programs=sim.parse_variants(args.only),
                                              unroll_length=args.unroll_length)
    result = compile_bench.run(config, progress=_progress)
    table = compile_bench.markdown(result)
    print()
    print(table)
    _write_json(args.json, result)
    if args.markdown:
        atomic_write(args.markdown, table + "\n")
        print(f"wrote {args.markdown}")
    return 0


def cmd_bench_gpu_check(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import gpu_check, sim
    from bruce_rl.training.config import parse_stages

    stages = parse_stages(args.stage)
    config = gpu_check.GpuCheckConfig(envs=args.envs, steps=args.steps, repeats=args.repeats,
                                      variants=sim.parse_variants(args.variants),
                                      engines=sim.parse_variants(args.engines), train_minutes=args.train_minutes,
                                      train_envs=args.train_envs, stages=stages, settings=tuple(args.set or ()))
    result = gpu_check.run(config, args.out, progress=_progress)
    print()
    print(gpu_check.markdown(result))
    print(f"wrote {args.out}/gpu_check.json, gpu_check.md, sim_*.json/md and the run folder {args.out}/train")
    return 0


def cmd_bench_formulations(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import formulations

    only = tuple(n.strip() for n in args.only.split(",")) if args.only else None
    rows = formulations.run(envs=args.envs, steps=args.steps, repeats=args.repeats, callgrind=args.callgrind,
                            check=args.check, only=only, progress=_progress, sensors=not args.no_sensors)
    table = formulations.markdown(rows)
    print(table)
    if args.json:
        atomic_write(args.json, json.dumps(rows, indent=2))
    if args.markdown:
        atomic_write(args.markdown, table + "\n")
    return 0


def cmd_bench_env(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import env as env_bench

    result = env_bench.run(engine=args.engine, envs=args.envs, steps=args.steps, repeats=args.repeats,
                           progress=_progress)
    _write_json(args.json, result)
    return 0


def cmd_bench_balance(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import balance

    result = balance.run(stage=args.stage, episodes=args.episodes, seconds=args.seconds,
                         noise=tuple(args.noise), gains=tuple(args.gains), policy_dir=args.policy, seed=args.seed,
                         fit_frames=tuple(args.fit_frames), settings=tuple(args.set), progress=_progress)
    _write_json(args.json, result)
    return 0


def _add_sim(sub) -> None:
    from bruce_rl.benchmarks.sim import PAPER_VARIANTS

    p = sub.add_parser("sim", help="the paper's simulation-overhead table on one physics engine")
    p.add_argument("--engine", default="mujoco", choices=list(ENGINES))
    p.add_argument("--envs", type=int, default=None,
                   help="parallel simulations (default: 8192 on a GPU; 256 MuJoCo C / 64 MJX or Warp on a CPU)")
    p.add_argument("--steps", type=int, default=400, help="physics steps per simulation (paper: 400)")
    p.add_argument("--hold", type=int, default=10, help="steps between new servo targets (10 = 20 ms)")
    p.add_argument("--variants", default=",".join(PAPER_VARIANTS))
    p.add_argument("--four-bar", default="loop", choices=list(FOUR_BAR_REPRESENTATIONS))
    p.add_argument("--five-bar", default="loop", choices=list(FIVE_BAR_REPRESENTATIONS))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--model-xml", nargs="*", help="more MJCF files to step under the same protocol")
    # None when not given, so that it can be refused where it does not apply (MJX, Warp)
    p.add_argument("--threads", type=int, default=None, help="MuJoCo C threads (0: every core)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the results (with the machine description) to this JSON file")
    p.add_argument("--markdown", help="write the table to this markdown file")
    p.set_defaults(func=cmd_bench_sim)


def _add_compile(sub) -> None:
    from bruce_rl.benchmarks.compile import PROGRAMS
    from bruce_rl.benchmarks.sim import PAPER_VARIANTS

    p = sub.add_parser("compile", help="lowering and compile time, and program size, of the environment step, a "
                                       "rollout and a training iteration, per model variant")
    p.add_argument("--engine", default="mujoco", choices=list(ENGINES))
    p.add_argument("--envs", type=int, default=None,
                   help="environments (default: 8192 on a GPU; 256 MuJoCo C / 64 MJX or Warp on a CPU)")
    p.add_argument("--variants", default=",".join(PAPER_VARIANTS))
    p.add_argument("--only", default=",".join(PROGRAMS), help=f"comma list of programs: {', '.join(PROGRAMS)}")
    p.add_argument("--unroll-length", type=int, default=20, help="control steps of the rollout (ppo.unroll_length)")
    p.add_argument("--json", help="write the results (with the machine description) to this JSON file")
    p.add_argument("--markdown", help="write the table to this markdown file")
    p.set_defaults(func=cmd_bench_compile)


def _add_formulations(sub) -> None:
    p = sub.add_parser("formulations", help="cost of each closed-chain formulation on MuJoCo C")
    p.add_argument("--envs", type=int, default=256)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--callgrind", action="store_true", help="also count mj_step instructions with valgrind")
    p.add_argument("--check", action="store_true", help="also run the model check's accuracy criteria")
    p.add_argument("--no-sensors", action="store_true",
                   help="step with MuJoCo's sensor stage off (as 9 of training's 10 substeps run)")
    p.add_argument("--only", help="comma list of formulation names (default all), e.g. 'serial,all: both poly'")
    p.add_argument("--json")
    p.add_argument("--markdown")
    p.set_defaults(func=cmd_bench_formulations)


def _add_env(sub) -> None:
    p = sub.add_parser("env", help="control steps/s of the environment vs bare mujoco.batch stepping")
    p.add_argument("--engine", default="mujoco", choices=list(ENGINES))
    p.add_argument("--envs", type=int, default=256)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json")
    p.set_defaults(func=cmd_bench_env)


def _add_balance(sub) -> None:
    p = sub.add_parser("balance", help="survival of reference controllers (zero action, exploration noise, "
                                       "capture-point feedback on the true state) under a stage's disturbances")
    p.add_argument("--stage", default="kicks", choices=list(STAGES))
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--noise", type=float, nargs="*", default=[0.01, 0.03], help="std of the noisy zero actions")
    p.add_argument("--gains", type=float, nargs="*", default=[5.0, 10.0, 20.0],
                   help="capture-point feedback gains, action units per metre")
    p.add_argument("--policy", help="also a trained policy folder (e.g. runs/NAME/kicks/policy)")
    p.add_argument("--fit-frames", type=int, nargs="*", default=[],
                   help="also fit the capture-point feedback linearly from this many frames of the policy's "
                        "observation and run the fit (e.g. 1 5)")
    p.add_argument("--set", action="append", default=[], metavar="env.KEY=VALUE",
                   help="environment setting, as for train (e.g. env.disturbances.obs_noise=0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json")
    p.set_defaults(func=cmd_bench_balance)


def _add_gpu_check(sub) -> None:
    from bruce_rl.benchmarks.gpu_check import CHECK_ENGINES, REDUCED
    from bruce_rl.benchmarks.sim import PAPER_VARIANTS

    p = sub.add_parser("gpu-check", help="on a GPU, in < 10 min: bench sim on MJX and Warp at the paper's size, then "
                                         f"minutes of MJX training with its steps/s (on a CPU reduced: {REDUCED})")
    p.add_argument("--out", required=True, help="folder for the JSON, markdown and the training run (a new one)")
    p.add_argument("--envs", type=int, default=8192, help="bench sim's parallel simulations (paper: 8192)")
    p.add_argument("--steps", type=int, default=400, help="bench sim's physics steps (paper: 400)")
    p.add_argument("--repeats", type=int, default=2, help="bench sim's timed rounds")
    p.add_argument("--variants", default=",".join(PAPER_VARIANTS))
    p.add_argument("--engines", default=",".join(CHECK_ENGINES), help="bench sim's engines")
    p.add_argument("--train-minutes", type=float, default=5.0, help="wall time of the MJX training, compile included")
    p.add_argument("--train-envs", type=int, default=8192, help="ppo.num_envs of the training")
    p.add_argument("--stage", default=None, help=f"stages to train: {', '.join(STAGES)}, a comma list, or all "
                                                 "(the default; the minutes end the run)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="a training setting, as for train --set")
    p.set_defaults(func=cmd_bench_gpu_check)


def cmd_bench_mpc(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import mpc

    config = mpc.MpcBenchConfig(seconds=args.seconds, command=(args.vx, 0.0, 0.0), state=args.state,
                                core=None if args.core < 0 else args.core, replan_ticks=args.replan_ticks,
                                wbc_max_iter=args.wbc_max_iter, planner_max_iter=args.planner_max_iter)
    result = mpc.run(config, progress=_progress)
    print()
    print(mpc.markdown(result))
    _write_json(args.json, result)
    return 0


def _add_mpc(sub) -> None:
    p = sub.add_parser("mpc", help="the model-based baseline's compute per 2 ms tick on one core (median, p99, max, "
                                   "per part)")
    p.add_argument("--seconds", type=float, default=6.0, help="simulated seconds of control (500 ticks each)")
    p.add_argument("--vx", type=float, default=0.0, help="forward velocity command (m/s; 0 steps in place)")
    p.add_argument("--state", choices=("true", "estimated"), default="true",
                   help="the simulator's state or the estimator's (IMU + encoders, control/estimator.py)")
    p.add_argument("--core", type=int, default=0, help="pin the process to this CPU core (-1: do not pin)")
    p.add_argument("--replan-ticks", type=int, help="footstep QP every this many ticks (default: the controller's)")
    p.add_argument("--wbc-max-iter", type=int, help="OSQP's iteration cap of the whole-body QP (default: the controller's)")
    p.add_argument("--planner-max-iter", type=int, help="OSQP's iteration cap of the footstep QP")
    p.add_argument("--json")
    p.set_defaults(func=cmd_bench_mpc)


def add_cli(subparsers):
    """``bruce-rl bench`` and its sim, compile, formulations, env, balance, gpu-check and mpc commands; returns the group's
    subparsers (the deployment adds ``bench inference``)."""
    bench = subparsers.add_parser("bench", help="benchmarks: commands that print numbers")
    sub = bench.add_subparsers(dest="command", required=True)
    _add_sim(sub)
    _add_compile(sub)
    _add_formulations(sub)
    _add_env(sub)
    _add_balance(sub)
    _add_gpu_check(sub)
    _add_mpc(sub)
    return sub
