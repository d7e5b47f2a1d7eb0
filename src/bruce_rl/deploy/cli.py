"""Command line of the deployment: ``bruce-rl export``, ``bruce-rl bench inference`` and a
sim-as-hardware run. ``add_cli`` / ``add_bench_cli`` register them on ``bruce-rl``'s parsers;
``bruce-rl`` runs them stand-alone."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np

from bruce_rl.files import UserError, atomic_write


def _write_json(path, data) -> None:
    if path:
        atomic_write(Path(path), json.dumps(data, indent=1))
        print(f"wrote {path}")


def cmd_export(args) -> int:
    from bruce_rl.deploy.export import export

    out = export(args.policy, args.output, imu_rate_hz=args.imu_rate_hz, madgwick_beta=args.madgwick_beta)
    print(f"wrote {out['output']} ({out['bytes']} bytes): {out['history']} frames -> {out['observation_size']} "
          f"inputs, {out['action_size']} actions; max |ONNX - JAX| = {out['max_abs_error_vs_jax']:.2e}")
    return 0


def _onnx_of(path: str, keep: list) -> Path:
    """An ONNX file, or a policy folder exported to a temporary one."""
    p = Path(path)
    if p.is_dir():
        from bruce_rl.deploy.export import export

        tmp = tempfile.TemporaryDirectory()
        keep.append(tmp)
        return Path(export(p, Path(tmp.name) / "policy.onnx")["output"])
    return p


def cmd_bench_inference(args) -> int:
    from bruce_rl.deploy.bench import bench_inference, report

    keep: list = []
    r = bench_inference(_onnx_of(args.policy, keep), n=args.calls, warmup=args.warmup, core=args.core)
    print(report(r))
    _write_json(args.json, r)
    return 0


def cmd_sim(args) -> int:
    from bruce_rl.deploy.sim_eval import env_survival, sim_survival

    keep: list = []
    onnx_path = _onnx_of(args.policy, keep)
    out = {"runtime": sim_survival(onnx_path, args.episodes, args.seconds, seed=args.seed, backend=args.backend,
                                   command=tuple(args.command), step_in_place=args.step_in_place)}
    if args.compare_env:
        if not Path(args.policy).is_dir():
            raise UserError("--compare-env needs the policy folder (the JAX policy), not an ONNX file")
        out["env"] = env_survival(args.policy, args.episodes, args.seconds, seed=args.seed, command=tuple(args.command),
                                  step_in_place=args.step_in_place)
    for k, v in out.items():
        print(f"{v['where']}: survival {v['survival']:.0%} over {v['episodes']} episodes of {v['seconds']} s "
              f"at command {v['command']}, seed {v['seed']} ({v['falls']} falls, mean time to fall "
              f"{v['mean_time_to_fall_s']})")
    v = out["runtime"]
    if v["mean_velocity_xy_mps"] is not None:
        print(f"runtime: command {v['command']}, mean base velocity (x, y) "
              f"{np.round(v['mean_velocity_xy_mps'], 3).tolist()} m/s over the episodes that stayed up")
    _write_json(args.json, out)
    return 0


def add_cli(subparsers) -> None:
    """``bruce-rl export`` (top level) and ``bruce-rl deploy-sim``."""
    p = subparsers.add_parser("export", help="policy folder -> ONNX file with its deployment metadata")
    p.add_argument("--policy", required=True, help="policy folder (policy.msgpack + policy.json)")
    p.add_argument("-o", "--output", required=True, help="ONNX file to write, e.g. policy.onnx")
    p.add_argument("--imu-rate-hz", type=float, default=500.0, help="rate the runtime feeds the Madgwick filter at")
    p.add_argument("--madgwick-beta", type=float, default=None,
                   help="Madgwick filter gain (rad/s; default: the policy's env.madgwick_beta, else 0.05)")
    p.set_defaults(func=cmd_export)
    s = subparsers.add_parser("deploy-sim", help="run the deployment runtime against the simulated robot "
                                                 "(MuJoCo C at 500 Hz) and report standing survival")
    s.add_argument("--policy", required=True, help="ONNX file or policy folder")
    s.add_argument("--episodes", type=int, default=10)
    s.add_argument("--seconds", type=float, default=20.0)
    s.add_argument("--seed", type=int, default=0, help="episodes' seed, both sides (the runtime's SimRobot seeds "
                                                       "SEED + i, the environment PRNGKey(SEED): the same "
                                                       "randomisation ranges, not the same episodes)")
    s.add_argument("--backend", choices=["onnx", "numpy"], default="onnx")
    s.add_argument("--command", type=float, nargs=3, default=(0.0, 0.0, 0.0), metavar=("VX", "VY", "YAW_RATE"),
                   help="constant velocity command (m/s, m/s, rad/s); default standing")
    s.add_argument("--step-in-place", action="store_true",
                   help="order the policy to step in place (its gait clock runs at zero velocity; policies trained "
                        "with env.commands.step_probability > 0)")
    s.add_argument("--compare-env", action="store_true", help="also evaluate the JAX policy in the training env "
                                                              "(same --command, --seed, --episodes, --seconds)")
    s.add_argument("--json", help="write the figures to this JSON file")
    s.set_defaults(func=cmd_sim)


def add_bench_cli(bench_subparsers) -> None:
    """``bruce-rl bench inference``."""
    p = bench_subparsers.add_parser("inference", help="latency per policy inference: onnxruntime (1 thread) and numpy")
    p.add_argument("--policy", required=True, help="ONNX file or policy folder")
    p.add_argument("--calls", type=int, default=5000)
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--core", type=int, default=None, help="pin to this CPU core (Linux)")
    p.add_argument("--json", help="write the figures to this JSON file")
    p.set_defaults(func=cmd_bench_inference)
