"""``bruce-rl``: the command line. Each subcommand group lives with the concern it drives."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from bruce_rl.files import UserError, atomic_write, refuse_flags


# ---------------------------------------------------------------------- model
def _add_build_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mechanisms", default="all",
                   help="closed chains: all, none (the serial model), or a comma list of differential,five_bar,four_bar")
    p.add_argument("--four-bar", default="loop", choices=["loop", "poly"],
                   help="four-bar representation: point constraint (loop) or polynomial coupling, eq. 6 (poly)")
    p.add_argument("--five-bar", default="loop", choices=["loop", "poly"],
                   help="five-bar representation: point constraint, eq. 4 (loop) or polynomial tendon coupling (poly)")
    p.add_argument("--backlash-deg", default="0",
                   help="backlash of every closed mechanism, degrees of output (0 = none; 'default' = the "
                        "assumed values of params.py)")
    p.add_argument("--terrain", default="flat", choices=["flat", "rough"], help="flat floor or height field")
    p.add_argument("--terrain-seed", type=int, default=0)


def _options(args: argparse.Namespace):
    from bruce_rl.model import BuildOptions, parse_mechanisms
    from bruce_rl.model.params import OG_BRUCE

    mechanisms = parse_mechanisms(args.mechanisms)
    if args.backlash_deg == "default":
        backlash = {k: v for k, v in OG_BRUCE.default_backlash_deg if k in mechanisms}
    else:
        try:
            value = float(args.backlash_deg)
        except ValueError:
            raise UserError(f"--backlash-deg must be a number of degrees or 'default', got {args.backlash_deg!r}")
        backlash = {k: value for k in mechanisms}
    return BuildOptions(mechanisms=mechanisms, four_bar=args.four_bar, five_bar=args.five_bar, backlash_deg=backlash,
                        terrain=args.terrain, terrain_seed=args.terrain_seed)


def cmd_model_export(args: argparse.Namespace) -> int:
    import mujoco

    from bruce_rl.model import build

    bm = build(_options(args))
    xml = bm.to_xml()
    mujoco.MjModel.from_xml_string(xml)  # refuse to write a file that does not load back
    atomic_write(Path(args.output), xml)
    m = bm.model
    print(f"wrote {args.output}: variant {bm.options.variant}, {m.nu} actuators, {m.njnt} joints, {m.neq} equality "
          f"constraints, {m.ntendon} tendons, total mass {m.body_subtreemass[0]:.4f} kg")
    print(f"view it with: python -m mujoco.viewer --mjcf={args.output}")
    return 0


def _info_dict(bm) -> dict:
    from dataclasses import asdict

    m = bm.model
    return {
        "variant": bm.options.variant,
        "four_bar_representation": bm.options.four_bar,
        "actuators": [m.actuator(i).name for i in range(m.nu)],
        "q_nom": dict(zip([m.actuator(i).name for i in range(m.nu)], map(float, bm.q_nom))),
        "total_mass_kg": float(m.body_subtreemass[0]),
        "timestep_s": float(m.opt.timestep),
        "mechanisms": [asdict(mi) for mi in bm.mechanisms],
    }


def cmd_model_info(args: argparse.Namespace) -> int:
    from bruce_rl.model import build

    bm = build(_options(args))
    info = _info_dict(bm)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"BRUCE, variant {info['variant']} (four-bar: {info['four_bar_representation']}), "
          f"{info['total_mass_kg']:.4f} kg, timestep {info['timestep_s']} s")
    for mi in bm.mechanisms:
        state = "closed" if mi.closed else "ideal serial mapping"
        play = f", deadband {mi.deadband:.3g} {mi.deadband_unit}" if mi.deadband else ""
        print(f"  {mi.kind:<12} {mi.side}  {state:<21} actuators {', '.join(mi.actuators)} -> outputs "
              f"{', '.join(mi.outputs)}; passive {', '.join(mi.passive_joints) or '-'}; "
              f"equalities {', '.join(mi.equalities) or '-'}{play}")
    return 0


def cmd_model_check(args: argparse.Namespace) -> int:
    from bruce_rl.model import check

    reps = tuple(r.strip() for r in args.representation.split(",") if r.strip())
    bad = [r for r in reps if r not in ("loop", "poly")]
    if bad or not reps:
        raise UserError(f"--representation takes loop, poly or loop,poly; got {args.representation!r}")
    reports = check.run_checks(representations=reps, progress=lambda msg: print(msg, flush=True))
    print(check.format_table(reports))
    if args.json:
        check.write_json(reports, args.json)
        print(f"wrote {args.json}")
    return 0


def cmd_model_plot(args: argparse.Namespace) -> int:
    from bruce_rl.model import build
    from bruce_rl.model.mechanism_plots import write_plots

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out} exists and is not a folder: choose a folder for the plots")
    for path in write_plots(build().kinematics, out):
        print(f"wrote {path}")
    return 0


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import sim

    config = sim.SimBenchConfig(engine=args.engine, envs=args.envs, steps=args.steps, hold=args.hold,
                                variants=sim.parse_variants(args.variants), repeats=args.repeats,
                                model_xml=tuple(args.model_xml or ()), seed=args.seed, nthreads=args.threads,
                                four_bar=args.four_bar, five_bar=args.five_bar)
    result = sim.run(config, progress=lambda msg: print(msg, flush=True))
    print()
    print(sim.markdown(result))
    sim.write_outputs(result, args.json, args.markdown)
    for path in (args.json, args.markdown):
        if path:
            print(f"wrote {path}")
    return 0


def cmd_bench_formulations(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import formulations

    only = tuple(n.strip() for n in args.only.split(",")) if args.only else None
    rows = formulations.run(envs=args.envs, steps=args.steps, repeats=args.repeats, callgrind=args.callgrind,
                            check=args.check, only=only, progress=lambda msg: print(msg, flush=True))
    table = formulations.markdown(rows)
    print(table)
    if args.json:
        atomic_write(args.json, json.dumps(rows, indent=2))
    if args.markdown:
        atomic_write(args.markdown, table + "\n")
    return 0


def _write_json(path: str | None, result) -> None:
    """A benchmark's result to ``path`` (atomically), when one was given."""
    if path:
        atomic_write(path, json.dumps(result, indent=2))
        print(f"wrote {path}")


def cmd_bench_env(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import env as env_bench

    result = env_bench.run(engine=args.engine, envs=args.envs, steps=args.steps, repeats=args.repeats,
                           progress=lambda msg: print(msg, flush=True))
    _write_json(args.json, result)
    return 0


def cmd_bench_balance(args: argparse.Namespace) -> int:
    from bruce_rl.benchmarks import balance

    result = balance.run(stage=args.stage, episodes=args.episodes, seconds=args.seconds,
                         noise=tuple(args.noise), gains=tuple(args.gains), policy_dir=args.policy, seed=args.seed,
                         fit_frames=tuple(args.fit_frames), settings=tuple(args.set),
                         progress=lambda msg: print(msg, flush=True))
    _write_json(args.json, result)
    return 0


def cmd_play(args: argparse.Namespace) -> int:
    if args.output is not None:
        os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen; must be set before mujoco is imported
    import numpy as np

    from bruce_rl import render
    from bruce_rl.policy import play

    if args.controller == "mpc":
        refuse_flags({"--policy": args.policy, "--stage": args.stage, "--engine": args.engine, "--seed": args.seed},
                     "--controller mpc films the model-based baseline on the nominal robot in its own MuJoCo C loop")
        from bruce_rl.control.controller import ControllerConfig
        from bruce_rl.control.closed_loop import make_sim, run

        vx = 0.1 if args.vx is None else args.vx
        print(f"running the model-based controller for {args.seconds} s at vx={vx} m/s ...", flush=True)
        model, data = make_sim()
        frames: list = []
        res = run(args.seconds, (vx, 0.0, 0.0), ControllerConfig(), model=model, data=data, frames=frames)
        print(f"{res.steps} steps, fell at {res.fell_at} s, {res.compute_ms_mean:.2f} ms per 2 ms step")
        out = render.write_video(model, np.asarray(frames), args.output or "play.mp4")
        print(f"wrote {out}")
        return 0
    refuse_flags({"--vx": args.vx}, "--vx is the forward command of --controller mpc; a policy plays its own "
                                    "stage's commands")
    policy, engine, seed = args.policy or "zero", args.engine or "mujoco", args.seed or 0
    print(f"running the {policy} policy for {args.seconds} s ({args.stage or 'its'} stage, {engine} "
          f"engine) ...", flush=True)
    qpos, summary = play.rollout_qpos(policy, args.seconds, args.stage, engine, seed,
                                      progress=lambda msg: print(msg, flush=True))
    print(f"{summary['steps']} control steps, {summary['falls']} falls, return {summary['return']:.3f}")
    if args.output is None and os.environ.get("DISPLAY"):
        render.view(summary["model"], qpos)
        return 0
    out = render.write_video(summary["model"], qpos, args.output or "play.mp4")
    print(f"wrote {out}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from bruce_rl.env.config import STAGES
    from bruce_rl.training import config as tconfig
    from bruce_rl.training.run import copy_policy, train

    if args.steps is not None and args.minutes is not None:
        raise UserError("give --steps or --minutes, not both")
    if args.resume:
        refuse_flags({"--config": args.config, "--set": args.set, "--stage": args.stage, "--engine": args.engine,
                      "--init-from": args.init_from},
                     "--resume continues a run with the configuration it was started with",
                     "or start a new run in another --run-dir")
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
    cfg = tconfig.load(args.config, settings)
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


def cmd_model_parity(args: argparse.Namespace) -> int:
    from bruce_rl.model import build
    from bruce_rl.model.parity import mjx_vs_mujoco

    bm = build(_options(args))
    print(f"rolling out {args.seconds} s in MuJoCo C and MJX (MJX compiles first, ~30-60 s on a CPU) ...", flush=True)
    result = mjx_vs_mujoco(bm.model, seconds=args.seconds, x64=args.x64)
    print(json.dumps(result, indent=2))
    if args.json:
        atomic_write(Path(args.json), json.dumps(result, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from bruce_rl.env.config import STAGES as config_stages  # dataclasses only: cheap

    parser = argparse.ArgumentParser(prog="bruce-rl", description=__doc__)
    groups = parser.add_subparsers(dest="group", required=True)

    model = groups.add_parser("model", help="the BRUCE MuJoCo model and its parallel mechanisms")
    sub = model.add_subparsers(dest="command", required=True)

    p = sub.add_parser("export", help="write the MJCF of a model variant")
    _add_build_args(p)
    p.add_argument("-o", "--output", required=True, help="MJCF file to write")
    p.set_defaults(func=cmd_model_export)

    p = sub.add_parser("info", help="mechanism instances: actuators, outputs, passive joints, parameters")
    _add_build_args(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_model_info)

    p = sub.add_parser("check", help="drive every mechanism in MuJoCo C and compare with the closed forms")
    p.add_argument("--representation", default="loop,poly",
                   help="linkage representations to check (five-bar and four-bar together): loop, poly or loop,poly")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.set_defaults(func=cmd_model_check)

    p = sub.add_parser("plot", help="PNG plots of the mechanisms' kinematics")
    p.add_argument("-o", "--output", required=True, help="folder for the PNGs")
    p.set_defaults(func=cmd_model_plot)

    p = sub.add_parser("parity", help="roll out the same model in MuJoCo C and MJX and report the gap")
    _add_build_args(p)
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--x64", action="store_true", help="run MJX in float64")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.set_defaults(func=cmd_model_parity)

    p = groups.add_parser("play", help="run a policy in the environment: the viewer, or an MP4 when headless")
    p.add_argument("--policy", default=None,
                   help="zero (hold the standing pose; the default), random, or a trained policy folder (e.g. policies/walk)")
    p.add_argument("--stage", default=None, choices=list(config_stages),
                   help="play under this stage's kicks and terrain; a trained policy keeps its own observation, "
                        "commands and randomisation (default: the policy's own stage, or stand)")
    p.add_argument("--controller", default="policy", choices=["policy", "mpc"],
                   help="mpc: film the model-based baseline (footstep QP + whole-body QP) instead")
    p.add_argument("--vx", type=float, default=None, help="forward command of --controller mpc (m/s, default 0.1)")
    p.add_argument("--engine", default=None, choices=["mujoco", "mjx", "warp"], help="physics of a policy (default mujoco)")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=None, help="seed of a policy's episode (default 0)")
    p.add_argument("-o", "--output", help="MP4 to write (default when no display: play.mp4)")
    p.set_defaults(func=cmd_play)

    p = groups.add_parser("train", help="curriculum PPO (Brax): stand, kicks, terrain, walk; resumable")
    p.add_argument("--stage", default=None,
                   help="stand, kicks, terrain, walk, a comma list of them, or all (the default)")
    p.add_argument("--engine", default=None, choices=["mujoco", "mjx", "warp"], help="physics (default mujoco)")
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

    from bruce_rl.control.cli import add_cli as add_mpc_cli
    from bruce_rl.deploy.cli import add_bench_cli, add_cli as add_deploy_cli
    from bruce_rl.evaluation.cli import add_cli as add_eval_cli

    add_mpc_cli(groups)
    add_deploy_cli(groups)
    add_eval_cli(groups)

    bench = groups.add_parser("bench", help="benchmarks: commands that print numbers")
    bsub = bench.add_subparsers(dest="command", required=True)
    p = bsub.add_parser("sim", help="the paper's simulation-overhead table on one physics engine")
    p.add_argument("--engine", default="mujoco", choices=["mujoco", "mjx", "warp"])
    p.add_argument("--envs", type=int, default=None,
                   help="parallel simulations (default: 8192 on a GPU; 256 MuJoCo C / 64 MJX or Warp on a CPU)")
    p.add_argument("--steps", type=int, default=400, help="physics steps per simulation (paper: 400)")
    p.add_argument("--hold", type=int, default=10, help="steps between new servo targets (10 = 20 ms)")
    p.add_argument("--variants", default="serial,four_bar,five_bar,differential,all")
    p.add_argument("--four-bar", default="loop", choices=["loop", "poly"])
    p.add_argument("--five-bar", default="loop", choices=["loop", "poly"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--model-xml", nargs="*", help="more MJCF files to step under the same protocol")
    p.add_argument("--threads", type=int, default=0, help="MuJoCo C threads (0: every core)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the results (with the machine description) to this JSON file")
    p.add_argument("--markdown", help="write the table to this markdown file")
    p.set_defaults(func=cmd_bench_sim)

    p = bsub.add_parser("formulations", help="cost of each closed-chain formulation on MuJoCo C")
    p.add_argument("--envs", type=int, default=256)
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--callgrind", action="store_true", help="also count mj_step instructions with valgrind")
    p.add_argument("--check", action="store_true", help="also run the model check's accuracy criteria")
    p.add_argument("--only", help="comma list of formulation names (default all), e.g. 'serial,all: both poly'")
    p.add_argument("--json")
    p.add_argument("--markdown")
    p.set_defaults(func=cmd_bench_formulations)

    p = bsub.add_parser("env", help="control steps/s of the environment vs bare mujoco.batch stepping")
    p.add_argument("--engine", default="mujoco", choices=["mujoco", "mjx", "warp"])
    p.add_argument("--envs", type=int, default=256)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--json")
    p.set_defaults(func=cmd_bench_env)

    p = bsub.add_parser("balance", help="survival of reference controllers (zero action, exploration noise, "
                                        "capture-point feedback on the true state) under a stage's disturbances")
    p.add_argument("--stage", default="kicks", choices=list(config_stages))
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
    add_bench_cli(bsub)
    return parser


def main(argv: list[str] | None = None) -> int:
    if not os.environ.get("DISPLAY"):
        # Offscreen rendering (videos) on a headless machine; must be set before mujoco is imported.
        os.environ.setdefault("MUJOCO_GL", "egl")
    from bruce_rl import smoke

    args = smoke.shrink(build_parser().parse_args(argv))  # BRUCE_RL_SMOKE=1: the smallest run of each command
    try:
        return args.func(args)
    except UserError as exc:  # a crash is a crash: only input errors are printed without a traceback
        print(f"bruce-rl: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
