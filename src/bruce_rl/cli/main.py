"""``bruce-rl``: the command line. Each subcommand group lives with the concern it drives."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path


class UserError(Exception):
    """A problem with the user's input: printed without a traceback, exit status 2."""


def _atomic_write(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file in the same folder: never a partial file."""
    path = Path(path)
    if path.exists() and path.is_dir():
        raise UserError(f"{path} is a directory: give a file name, e.g. {path / 'bruce.xml'}")
    if not path.parent.exists():
        raise UserError(f"folder {path.parent} does not exist: create it first or choose another path")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------- model
def _add_build_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mechanisms", default="all",
                   help="closed chains: all, none (the serial model), or a comma list of differential,five_bar,four_bar")
    p.add_argument("--four-bar", default="loop", choices=["loop", "poly"],
                   help="four-bar representation: point constraint (loop) or polynomial coupling, eq. 6 (poly)")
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
    return BuildOptions(mechanisms=mechanisms, four_bar=args.four_bar, backlash_deg=backlash, terrain=args.terrain,
                        terrain_seed=args.terrain_seed)


def cmd_model_export(args: argparse.Namespace) -> int:
    import mujoco

    from bruce_rl.model import build

    bm = build(_options(args))
    xml = bm.to_xml()
    mujoco.MjModel.from_xml_string(xml)  # refuse to write a file that does not load back
    _atomic_write(Path(args.output), xml)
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

    reps = tuple(r.strip() for r in args.four_bar.split(",") if r.strip())
    bad = [r for r in reps if r not in ("loop", "poly")]
    if bad or not reps:
        raise UserError(f"--four-bar takes loop, poly or loop,poly; got {args.four_bar!r}")
    reports = check.run_checks(four_bar_reps=reps, progress=lambda msg: print(msg, flush=True))
    print(check.format_table(reports))
    if args.json:
        check.write_json(reports, args.json)
        print(f"wrote {args.json}")
    return 0


def cmd_model_plot(args: argparse.Namespace) -> int:
    from bruce_rl.model import build
    from bruce_rl.model.plots import write_plots

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out} exists and is not a folder: choose a folder for the plots")
    for path in write_plots(build().kinematics, out):
        print(f"wrote {path}")
    return 0


def cmd_model_bench(args: argparse.Namespace) -> int:
    from bruce_rl.model.bench import run_benchmark

    rows = run_benchmark(variants=tuple(v.replace("+", ",") for v in args.variants.split(",")), nsims=args.sims,
                         nthreads=args.threads, steps=args.steps, repeats=args.repeats)
    if args.json:
        _atomic_write(Path(args.json), json.dumps(rows, indent=2))
        print(f"wrote {args.json}")
    return 0


def cmd_model_parity(args: argparse.Namespace) -> int:
    from bruce_rl.model import build
    from bruce_rl.model.parity import mjx_vs_mujoco

    bm = build(_options(args))
    print(f"rolling out {args.seconds} s in MuJoCo C and MJX (MJX compiles first, ~30-60 s on a CPU) ...", flush=True)
    result = mjx_vs_mujoco(bm.model, seconds=args.seconds, x64=args.x64)
    print(json.dumps(result, indent=2))
    if args.json:
        _atomic_write(Path(args.json), json.dumps(result, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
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
    p.add_argument("--four-bar", default="loop,poly", help="representations to check: loop, poly or loop,poly")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.set_defaults(func=cmd_model_check)

    p = sub.add_parser("plot", help="PNG plots of the mechanisms' kinematics")
    p.add_argument("-o", "--output", required=True, help="folder for the PNGs")
    p.set_defaults(func=cmd_model_plot)

    p = sub.add_parser("bench", help="MuJoCo C physics steps per second (a benchmark: prints numbers)")
    p.add_argument("--variants", default="none,all", help="comma list: none, all, or mechanism subsets joined by +")
    p.add_argument("--sims", type=int, default=256)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--repeats", type=int, default=3, help="time each variant this many times, keep the fastest")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.set_defaults(func=cmd_model_bench)

    p = sub.add_parser("parity", help="roll out the same model in MuJoCo C and MJX and report the gap")
    _add_build_args(p)
    p.add_argument("--seconds", type=float, default=1.0)
    p.add_argument("--x64", action="store_true", help="run MJX in float64")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.set_defaults(func=cmd_model_parity)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (UserError, ValueError) as exc:
        print(f"bruce-rl: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
