"""``bruce-rl model ...``: export, info, check, plot and parity of the BRUCE model (``add_cli``
registers the group on ``bruce-rl``'s parser)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bruce_rl.files import UserError, atomic_write
from bruce_rl.model.builder import FIVE_BAR_REPRESENTATIONS, FOUR_BAR_REPRESENTATIONS, TERRAINS


def _add_build_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mechanisms", default="all",
                   help="closed chains: all, none (the serial model), or a comma list of differential,five_bar,four_bar")
    p.add_argument("--four-bar", default="loop", choices=list(FOUR_BAR_REPRESENTATIONS),
                   help="four-bar representation: point constraint (loop) or polynomial coupling, eq. 6 (poly)")
    p.add_argument("--five-bar", default="loop", choices=list(FIVE_BAR_REPRESENTATIONS),
                   help="five-bar representation: point constraint, eq. 4 (loop) or polynomial tendon coupling (poly)")
    p.add_argument("--backlash-deg", default="0",
                   help="backlash of every closed mechanism, degrees of output (0 = none; 'default' = the "
                        "assumed values of params.py)")
    p.add_argument("--terrain", default="flat", choices=list(TERRAINS), help="flat floor or height field")
    p.add_argument("--terrain-seed", type=int, default=0)
    p.add_argument("--no-joint-friction", action="store_true",
                   help="without the BEAR joints' friction loss (assumed from the public model, which does not apply it)")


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
                        terrain=args.terrain, terrain_seed=args.terrain_seed, joint_friction=not args.no_joint_friction)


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
    bad = [r for r in reps if r not in FIVE_BAR_REPRESENTATIONS or r not in FOUR_BAR_REPRESENTATIONS]  # both linkages
    if bad or not reps:
        raise UserError(f"--representation takes a comma list of {', '.join(FIVE_BAR_REPRESENTATIONS)} "
                        f"(e.g. loop,rod,poly); got {args.representation!r}")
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


def add_cli(subparsers) -> None:
    """``bruce-rl model export|info|check|plot|parity``."""
    model = subparsers.add_parser("model", help="the BRUCE MuJoCo model and its parallel mechanisms")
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
    p.add_argument("--representation", default="loop,rod,poly",
                   help="linkage representations to check (five-bar and four-bar together), a comma list of "
                        "loop (point constraints), rod (distance constraints), poly (polynomial couplings)")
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
