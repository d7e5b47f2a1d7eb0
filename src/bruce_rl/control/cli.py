"""``bruce-rl mpc ...``: run the model-based baseline (wire ``add_cli``/``run_cli`` into the CLI)."""

from __future__ import annotations

import argparse
import dataclasses
import json


def add_cli(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("mpc", help="model-based walking baseline: footstep QP + whole-body QP at 500 Hz")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--vx", type=float, default=0.0, help="forward velocity command (m/s)")
    p.add_argument("--vy", type=float, default=0.0)
    p.add_argument("--yaw-rate", type=float, default=0.0)
    p.add_argument("--ramp", type=float, default=0.0,
                   help="if > 0: ramp vx from --vx upwards by this many m/s per 4 s (peak-speed test)")
    p.add_argument("--max-vx", type=float, default=0.30, help="clip of the forward command (m/s)")
    p.add_argument("--stand", action="store_true", help="balance on both feet only (no stepping)")
    p.add_argument("--json", default=None, help="write the result to this file")
    p.add_argument("--record-reference", metavar="FILE", default=None,
                   help="record the walk stage's gait reference (env/gait_reference.py) from --seconds of stepping "
                        "at --vx/--vy/--yaw-rate and write its Fourier fit to FILE")
    p.add_argument("--hz", type=float, default=1.9, help="gait frequency of --record-reference (the env's gait clock)")
    p.set_defaults(func=run_cli)
    return p


def run_cli(args) -> int:
    from bruce_rl.control.controller import ControllerConfig
    from bruce_rl.control.closed_loop import run

    if args.record_reference:
        from bruce_rl.control.reference import record
        print(f"mpc: recording a gait reference at {args.hz} Hz for {args.seconds:.0f} s", flush=True)
        ref = record(args.hz, (args.vx, args.vy, args.yaw_rate), seconds=args.seconds)
        ref.save(args.record_reference)
        print(json.dumps({"file": args.record_reference, "harmonics": ref.harmonics, **ref.source}, indent=2))
        return 0
    if args.ramp > 0:
        def command(t, v0=args.vx, r=args.ramp):
            return (v0 + r * int(max(0.0, t - 2.0) // 4.0),
                    args.vy, args.yaw_rate)
    else:
        command = (args.vx, args.vy, args.yaw_rate)
    print(f"mpc: {args.seconds:.0f} s, command vx={args.vx} vy={args.vy} yaw={args.yaw_rate}"
          + (f", ramp +{args.ramp} m/s every 4 s" if args.ramp > 0 else ""), flush=True)
    res = run(args.seconds, command, ControllerConfig(walk=not args.stand, max_command=(args.max_vx, 0.15, 0.6)))
    out = dataclasses.asdict(res)
    print(json.dumps(out, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0 if res.fell_at is None else 1
