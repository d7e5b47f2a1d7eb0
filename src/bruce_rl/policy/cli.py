"""``bruce-rl play``: a policy (or the model-based baseline) in the viewer, or as an MP4 when headless
(``add_cli`` registers it on ``bruce-rl``'s parser)."""

from __future__ import annotations

import argparse
import os

from bruce_rl.engines import ENGINES
from bruce_rl.env.config import STAGES
from bruce_rl.files import refuse_flags

CONTROLLERS = ("policy", "mpc")


def _play_mpc(args: argparse.Namespace) -> int:
    """``--controller mpc``: the model-based baseline in its own MuJoCo C loop, filmed."""
    refuse_flags({"--policy": args.policy, "--stage": args.stage, "--engine": args.engine, "--seed": args.seed},
                 "--controller mpc films the model-based baseline on the nominal robot in its own MuJoCo C loop")
    import numpy as np

    from bruce_rl import render
    from bruce_rl.control.closed_loop import make_sim, run
    from bruce_rl.control.controller import ControllerConfig

    vx = 0.1 if args.vx is None else args.vx
    print(f"running the model-based controller for {args.seconds} s at vx={vx} m/s ...", flush=True)
    model, data = make_sim()
    frames: list = []
    res = run(args.seconds, (vx, 0.0, 0.0), ControllerConfig(), model=model, data=data, frames=frames)
    print(f"{res.steps} steps, fell at {res.fell_at} s, {res.compute_ms_mean:.2f} ms per 2 ms step")
    out = render.write_video(model, np.asarray(frames), args.output or "play.mp4")
    print(f"wrote {out}")
    return 0


def _play_policy(args: argparse.Namespace) -> int:
    """A zero, random or trained policy in the environment: the viewer where a display exists, else an MP4."""
    refuse_flags({"--vx": args.vx}, "--vx is the forward command of --controller mpc; a policy plays its own "
                                    "stage's commands")
    from bruce_rl import render
    from bruce_rl.policy import play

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


def cmd_play(args: argparse.Namespace) -> int:
    if args.output is not None:
        os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen; must be set before mujoco is imported
    return _play_mpc(args) if args.controller == "mpc" else _play_policy(args)


def add_cli(subparsers) -> None:
    """``bruce-rl play``."""
    p = subparsers.add_parser("play", help="run a policy in the environment: the viewer, or an MP4 when headless")
    p.add_argument("--policy", default=None,
                   help="zero (hold the standing pose; the default), random, or a trained policy folder (e.g. policies/walk)")
    p.add_argument("--stage", default=None, choices=list(STAGES),
                   help="play under this stage's kicks and terrain; a trained policy keeps its own observation, "
                        "commands and randomisation (default: the policy's own stage, or stand)")
    p.add_argument("--controller", default="policy", choices=list(CONTROLLERS),
                   help="mpc: film the model-based baseline (footstep QP + whole-body QP) instead")
    p.add_argument("--vx", type=float, default=None, help="forward command of --controller mpc (m/s, default 0.1)")
    p.add_argument("--engine", default=None, choices=list(ENGINES), help="physics of a policy (default mujoco)")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--seed", type=int, default=None, help="seed of a policy's episode (default 0)")
    p.add_argument("-o", "--output", help="MP4 to write (default when no display: play.mp4)")
    p.set_defaults(func=cmd_play)
