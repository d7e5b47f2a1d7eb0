"""``bruce-rl mpc ...``: run the model-based baseline (wire ``add_cli``/``run_cli`` into the CLI)."""

from __future__ import annotations

import argparse
import dataclasses
import json

from bruce_rl.files import refuse_flags

MAX_VX = 0.30         # --max-vx
RECORD_HZ = 1.9       # --hz: the walk stage's gait clock


def add_cli(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("mpc", help="model-based walking baseline: footstep QP + whole-body QP at 500 Hz")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--vx", type=float, default=0.0, help="forward velocity command (m/s)")
    p.add_argument("--vy", type=float, default=0.0)
    p.add_argument("--yaw-rate", type=float, default=0.0)
    p.add_argument("--ramp", type=float, default=0.0,
                   help="if > 0: ramp vx from --vx upwards by this many m/s per 4 s (peak-speed test)")
    # --max-vx and --hz default to None, so that a mode they do not apply to can refuse them
    p.add_argument("--max-vx", type=float, default=None, help=f"clip of the forward command (m/s, default {MAX_VX})")
    p.add_argument("--stand", action="store_true", help="balance on both feet only (no stepping)")
    p.add_argument("--state", choices=("true", "estimated"), default="true",
                   help="what the controller reads: the simulator's state (default) or the state estimated from "
                        "the IMU and motor encoders with the evaluation's sensor noise (control/estimator.py)")
    p.add_argument("--json", default=None, help="write the result to this file")
    p.add_argument("--record-reference", metavar="FILE", default=None,
                   help="record the walk stage's gait reference (env/gait_reference.py) from --seconds of stepping "
                        "at --vx/--vy/--yaw-rate and write its Fourier fit to FILE")
    p.add_argument("--hz", type=float, default=None,
                   help=f"gait frequency of --record-reference (the env's gait clock, default {RECORD_HZ})")
    p.set_defaults(func=run_cli)
    r = subparsers.add_parser("recovery-starts", help="states of the sampling oracle's recoveries from standstill "
                                                      "pushes, for training episodes that start inside one "
                                                      "(env.start_states)")
    r.add_argument("--out", required=True, help="the .npz to write (qpos, qvel, ctrl, since_push_s, push)")
    r.add_argument("--speeds", default="0.3,0.45", help="comma list of push speeds (m/s)")
    r.add_argument("--directions", type=int, default=8, help="push directions, evenly spaced from +x")
    r.add_argument("--record", type=float, default=1.5, help="seconds after each push whose states are kept")
    r.add_argument("--hold", type=float, default=1.5,
                   help="seconds the robot must stay up after the recorded ones for its recovery to be kept")
    r.add_argument("--population", type=int, default=64, help="the sampler's rollouts per decision")
    r.set_defaults(func=run_recovery_cli)
    return p


def run_recovery_cli(args) -> int:
    """``bruce-rl recovery-starts``: the oracle's recoveries (control/sampling.py) written to one .npz."""
    import io

    import numpy as np

    from bruce_rl.control.sampling import SamplingConfig, recovery_states
    from bruce_rl.files import UserError, atomic_write
    from bruce_rl.model import build

    try:
        speeds = [float(v) for v in args.speeds.split(",")]
    except ValueError:
        raise UserError(f"--speeds takes a comma list of numbers (m/s), got {args.speeds!r}") from None
    if not args.out.endswith(".npz"):
        raise UserError(f"--out must name a .npz file, got {args.out!r}")
    if args.directions < 1 or not all(0 < v <= 1.5 for v in speeds) or args.record <= 0 or args.hold < 0:
        raise UserError(f"need --directions >= 1, speeds in (0, 1.5] m/s, --record > 0 and --hold >= 0; got "
                        f"{args.directions}, {args.speeds}, {args.record}, {args.hold}")
    angles = 2 * np.pi * np.arange(args.directions) / args.directions
    pushes = [np.array([v * np.cos(a), v * np.sin(a)]) for v in speeds for a in angles]
    bm = build()
    print(f"[recovery-starts] {len(pushes)} pushes on the all-closed model, sampling oracle "
          f"(population {args.population})", flush=True)
    res = recovery_states(bm.model, bm.q_nom, pushes, record_s=args.record, hold_s=args.hold,
                          config=SamplingConfig(population=args.population), progress=lambda m: print(m, flush=True))
    buf = io.BytesIO()
    np.savez_compressed(buf, **res)
    atomic_write(args.out, buf.getvalue())
    print(f"[recovery-starts] wrote {args.out}: {len(res['qpos'])} states from {int(res['kept'].sum())} of "
          f"{len(pushes)} recoveries", flush=True)
    return 0


def _record(args) -> int:
    """``--record-reference FILE``: the gait reference's Fourier fit from stepping at a constant command."""
    from bruce_rl.control.reference import record

    refuse_flags({"--ramp": args.ramp or None, "--max-vx": args.max_vx, "--stand": args.stand, "--json": args.json,
                  "--state": None if args.state == "true" else args.state},
                 "--record-reference steps at the constant --vx/--vy/--yaw-rate command and writes only FILE")
    hz = RECORD_HZ if args.hz is None else args.hz
    print(f"mpc: recording a gait reference at {hz} Hz for {args.seconds:.0f} s", flush=True)
    ref = record(hz, (args.vx, args.vy, args.yaw_rate), seconds=args.seconds)
    ref.save(args.record_reference)
    print(json.dumps({"file": args.record_reference, "harmonics": ref.harmonics, **ref.source}, indent=2))
    return 0


def run_cli(args) -> int:
    from bruce_rl.control.controller import ControllerConfig
    from bruce_rl.control.closed_loop import run

    if args.record_reference:
        return _record(args)
    refuse_flags({"--hz": args.hz}, "--hz is the gait frequency of --record-reference", "or add --record-reference FILE")
    if args.stand:
        refuse_flags({"--vx": args.vx or None, "--vy": args.vy or None, "--yaw-rate": args.yaw_rate or None,
                      "--ramp": args.ramp or None, "--max-vx": args.max_vx},
                     "--stand balances on both feet and never steps, so it follows no velocity command")
    if args.ramp > 0:
        def command(t, v0=args.vx, r=args.ramp):
            return (v0 + r * int(max(0.0, t - 2.0) // 4.0),
                    args.vy, args.yaw_rate)
    else:
        command = (args.vx, args.vy, args.yaw_rate)
    print(f"mpc: {args.seconds:.0f} s, {args.state} state, command vx={args.vx} vy={args.vy} yaw={args.yaw_rate}"
          + (f", ramp +{args.ramp} m/s every 4 s" if args.ramp > 0 else ""), flush=True)
    max_vx = MAX_VX if args.max_vx is None else args.max_vx
    from bruce_rl.control.estimator import EstimatorConfig

    res = run(args.seconds, command, ControllerConfig(walk=not args.stand, max_command=(max_vx, 0.15, 0.6)),
              estimator=EstimatorConfig() if args.state == "estimated" else None)
    out = dataclasses.asdict(res)
    print(json.dumps(out, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0 if res.fell_at is None else 1
