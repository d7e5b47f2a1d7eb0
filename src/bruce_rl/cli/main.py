"""``bruce-rl``: the command line. Each subcommand group lives with the concern it drives."""

from __future__ import annotations

import argparse
import os
import sys

from bruce_rl.files import UserError


def build_parser() -> argparse.ArgumentParser:
    # Each group registers itself from its own module; their handlers import the heavy parts
    # (JAX, Brax, ONNX) only when run, so ``bruce-rl --help`` stays fast.
    from bruce_rl.benchmarks.cli import add_cli as add_bench_cli
    from bruce_rl.control.cli import add_cli as add_mpc_cli
    from bruce_rl.deploy.cli import add_bench_cli as add_inference_cli, add_cli as add_deploy_cli
    from bruce_rl.evaluation.cli import add_cli as add_eval_cli
    from bruce_rl.model.cli import add_cli as add_model_cli
    from bruce_rl.policy.cli import add_cli as add_play_cli
    from bruce_rl.training.cli import add_cli as add_train_cli

    parser = argparse.ArgumentParser(prog="bruce-rl", description=__doc__)
    groups = parser.add_subparsers(dest="group", required=True)
    add_model_cli(groups)
    add_play_cli(groups)
    add_train_cli(groups)
    add_mpc_cli(groups)
    add_deploy_cli(groups)
    add_eval_cli(groups)
    add_inference_cli(add_bench_cli(groups))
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
