"""``bruce-rl bench formulations``: what closing BRUCE's chains costs on MuJoCo C, option by option.

Each formulation is the all-mechanism model with one choice changed (constraint representation,
Jacobian storage, warm start, solver, iterations), stepped under the ``bench sim`` protocol on
MuJoCo C. Two costs are reported: wall time per env step (median of interleaved repeats, noisy on a
shared machine) and, with ``--callgrind``, the instructions ``mj_step`` executes for one simulation
(valgrind counts instructions, which repeat exactly whatever else the machine does). ``--check``
also runs ``bruce-rl model check``'s accuracy criteria on each formulation.
"""

from __future__ import annotations

import dataclasses
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bruce_rl.files import UserError
from bruce_rl.benchmarks import sim
from bruce_rl.model import BuildOptions, build, parse_mechanisms
from bruce_rl.model.params import OG_BRUCE, BruceParams


@dataclasses.dataclass(frozen=True)
class Formulation:
    name: str
    mechanisms: str = "all"
    five_bar: str = "loop"
    four_bar: str = "loop"
    params: dict = dataclasses.field(default_factory=dict)
    note: str = ""
    backlash_deg: float = 0.0             # of every closed mechanism
    joint_friction: bool = True

    def bruce_params(self) -> BruceParams:
        return dataclasses.replace(OG_BRUCE, **self.params)

    def model(self):
        return build(BuildOptions(mechanisms=self.mechanisms, five_bar=self.five_bar, four_bar=self.four_bar,
                                  backlash_deg=dict.fromkeys(parse_mechanisms(self.mechanisms), self.backlash_deg),
                                  joint_friction=self.joint_friction), self.bruce_params()).model


FORMULATIONS = (
    Formulation("serial", mechanisms="none", note="baseline: kinematic joint space"),
    Formulation("all: point constraints", note="default: connect for both linkages, tendon couplings for the differential"),
    Formulation("all: five-bar poly", five_bar="poly", note="five-bar as q2 = P(p4 - q1) on two tendons"),
    Formulation("all: four-bar poly", four_bar="poly", note="four-bar as motor = P(crank), eq. 6 inverted"),
    Formulation("all: both poly", five_bar="poly", four_bar="poly", note="both linkages as polynomial couplings"),
    Formulation("all: rods", five_bar="rod", four_bar="rod",
                note="both couplers as distance constraints: the loops' kinematics, one row each, no coupler dof"),
    Formulation("all: sparse Jacobian", params={"jacobian": "sparse"}),
    Formulation("all: dense Jacobian", params={"jacobian": "dense"}),
    Formulation("all: no warm start", params={"warmstart": False}),
    Formulation("all: Newton 5/10 iterations", params={"solver_iterations": 5, "solver_ls_iterations": 10}),
    Formulation("all: CG solver", params={"solver": "cg"}),
    Formulation("all: island discovery on", params={"islands": True}, note="MuJoCo's default; one robot is one island"),
    Formulation("all: no joint friction", joint_friction=False, note="the BEAR joints' 10 friction rows off"),
    Formulation("all + 0.5 deg backlash", backlash_deg=0.5, note="the training robot's play, every mechanism"),
    Formulation("all + 0.5 deg backlash: island discovery on", backlash_deg=0.5, params={"islands": True}),
    Formulation("all + 0.5 deg backlash: no joint friction", backlash_deg=0.5, joint_friction=False),
    Formulation("all + 0.5 deg backlash: rods", backlash_deg=0.5, five_bar="rod", four_bar="rod"),
    Formulation("all + 0.5 deg backlash: rods + no joint friction", backlash_deg=0.5, five_bar="rod", four_bar="rod",
                joint_friction=False),
)


def _by_name(name: str) -> Formulation:
    for f in FORMULATIONS:
        if f.name == name:
            return f
    raise ValueError(f"unknown formulation {name!r}")


# What valgrind runs: the saved model stepped through the saved targets. It imports mujoco and numpy
# only (valgrind slows Python ~50x, so importing and building the model there cost a minute).
_COUNTED = """
import sys, mujoco, numpy as np
m = mujoco.MjModel.from_binary_path(sys.argv[1])
d = mujoco.MjData(m)
mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
for a in np.load(sys.argv[2]):
    d.ctrl[:] = a
    for _ in range(int(sys.argv[3])):
        mujoco.mj_step(m, d)
"""


def _model(f: Formulation, sensors: bool):
    import mujoco

    m = f.model()
    if not sensors:  # as in 9 of a training control step's 10 substeps (engines/base.py)
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SENSOR
    return m


def instructions(name: str, steps: int = 400, hold: int = 10, seed: int = 0, sensors: bool = True) -> int:
    """Instructions executed inside ``mj_step`` for ``steps`` steps of one simulation under the
    protocol (valgrind's callgrind, counting only inside ``mj_step``)."""
    if shutil.which("valgrind") is None:
        raise UserError("--callgrind needs valgrind: apt-get install valgrind")
    import mujoco

    m = _model(_by_name(name), sensors)
    with tempfile.TemporaryDirectory() as tmp:
        model_path, actions_path = Path(tmp) / "model.mjb", Path(tmp) / "actions.npy"
        mujoco.mj_saveModel(m, str(model_path), None)
        np.save(actions_path, sim.protocol_actions(m, steps, hold, 1, seed)[:, 0])
        cmd = ["valgrind", "--tool=callgrind", "--toggle-collect=mj_step", "--callgrind-out-file=/dev/null",
               sys.executable, "-c", _COUNTED, str(model_path), str(actions_path), str(hold)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    match = re.search(r"Collected\s*:\s*(\d+)", out.stderr)
    if not match:
        raise RuntimeError(f"valgrind printed no instruction count for {name}: {out.stderr[-500:]}")
    return int(match.group(1))


def passes_check(f: Formulation) -> dict:
    """``model check``'s accuracy criteria (no backlash) on this formulation."""
    from bruce_rl.model import check

    params = f.bruce_params()
    if f.mechanisms == "none":
        return {"passes": True, "note": "serial: no closed chain"}
    if f.five_bar != f.four_bar:
        return {"passes": None, "note": "mixed representations: run check on each linkage's own formulation"}
    rep = f.five_bar
    diff = check.check_differential(params)
    five, four = check.check_linkages(params, rep)
    errs = {"differential_pos_rad": diff.max_position_error_rad, "five_bar_pos_rad": five.max_position_error_rad,
            "four_bar_pos_rad": four.max_position_error_rad, "torque_rel": max(diff.torque_rel_error,
                                                                                five.torque_rel_error,
                                                                                four.torque_rel_error)}
    ok = (errs["differential_pos_rad"] < 1e-4 and errs["five_bar_pos_rad"] < 1e-3 and errs["torque_rel"] < 0.01
          and (errs["four_bar_pos_rad"] < 1e-3 or rep == "poly"))
    return {"passes": bool(ok), **errs}


def run(envs: int = 256, steps: int = 400, repeats: int = 5, callgrind: bool = False, check: bool = False,
        only: tuple[str, ...] | None = None, progress: Callable[[str], None] = print,
        sensors: bool = True) -> list[dict]:
    """Interleave the formulations ``repeats`` times (so drift in machine load hits all alike);
    ``only``: these formulations (by name) and the serial baseline they are compared with;
    ``sensors`` False steps with MuJoCo's sensor stage off."""
    names = [f.name for f in FORMULATIONS]
    if only is not None and any(n not in names for n in only):
        raise UserError(f"--only takes a comma list of {', '.join(names)}; got {', '.join(only)}")
    chosen = [f for f in FORMULATIONS if only is None or f.name in only or f.name == "serial"]
    models = {f.name: _model(f, sensors) for f in chosen}
    prepared = {name: sim.prepare_mujoco(m, sim.protocol_actions(m, steps, 10, envs, 0), 10)
                for name, m in models.items()}
    walls: dict[str, list[float]] = {f.name: [] for f in chosen}
    unstable = dict.fromkeys(walls, 0)
    for rep in range(repeats):
        progress(f"round {rep + 1}/{repeats} ...")
        for name, prep in prepared.items():
            wall, bad = prep.run()
            walls[name].append(wall / (steps * envs) * 1e6)
            unstable[name] += bad
    rows = []
    base = statistics.median(walls["serial"])
    base_ir = None
    for f in chosen:
        m = models[f.name]
        med = statistics.median(walls[f.name])
        row = {"formulation": f.name, "note": f.note, "nv": m.nv, "neq": m.neq, "us_per_step": med,
               "us_min": min(walls[f.name]), "us_max": max(walls[f.name]), "time_change_pct": 100 * (med / base - 1),
               "unstable": unstable[f.name]}
        if callgrind:
            progress(f"counting instructions: {f.name} ...")
            row["instructions_per_step"] = instructions(f.name, steps, sensors=sensors) / steps
            base_ir = base_ir or row["instructions_per_step"]
            row["instructions_change_pct"] = 100 * (row["instructions_per_step"] / base_ir - 1)
        if check:
            progress(f"model check: {f.name} ...")
            row["check"] = passes_check(f)
        rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    has_ir = "instructions_per_step" in rows[0]
    has_check = "check" in rows[0]
    head = "| formulation | nv | neq | us/step (median [min-max]) | vs serial |"
    sep = "|---|---|---|---|---|"
    if has_ir:
        head += " instr./step | vs serial |"
        sep += "---|---|"
    if has_check:
        head += " passes check |"
        sep += "---|"
    head += " unstable |"
    sep += "---|"
    lines = [head, sep]
    for r in rows:
        line = (f"| {r['formulation']} | {r['nv']} | {r['neq']} | {r['us_per_step']:.2f} [{r['us_min']:.2f}-"
                f"{r['us_max']:.2f}] | {r['time_change_pct']:+.1f}% |")
        if has_ir:
            line += f" {r['instructions_per_step']:,.0f} | {r['instructions_change_pct']:+.1f}% |"
        if has_check:
            c = r["check"]["passes"]
            line += f" {'yes' if c else ('-' if c is None else 'no')} |"
        line += f" {r['unstable']} |"
        lines.append(line)
    return "\n".join(lines)
