"""Which part of the domain randomisation costs a policy its survival (``bruce-rl randomization``).

The policy's own environment (its commands over the stage's full ranges, its kicks, terrain and
filters, without its training aids) on the nominal robot, then with one component of the paper's
randomisation at a time ([P] "Domain randomization", "Latency", "Disturbances": ``EnvConfig``'s
defaults, the backlash and constraint-stiffness ranges ASSUMED there), then with all of them, then
as the policy was trained. Every row is the survival of the same episodes (one seed)
of the policy's mode, in MuJoCo C (``training.survival``).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import time
from collections.abc import Callable
from pathlib import Path

from bruce_rl.env.config import Disturbances, EnvConfig, Latency, Randomization
from bruce_rl.files import UserError, atomic_path, atomic_write

#: Each component: the (section, field) pairs of ``EnvConfig`` it draws, and their nominal values
#: (the robot as built, the sensors exact, no delay).
COMPONENTS: dict[str, tuple[tuple[str, str, object], ...]] = {
    "mass": (("randomization", "mass_scale", (1.0, 1.0)),),
    "kp": (("randomization", "kp_offset", (0.0, 0.0)),),
    "com": (("randomization", "com_offset_m", 0.0),),
    "feet": (("randomization", "foot_contact_offset_m", (0.0, 0.0, 0.0)),),
    "backlash": (("randomization", "backlash_deg", (0.0, 0.0)),),
    "constraint_stiffness": (("randomization", "constraint_timeconst_scale", (1.0, 1.0)),),
    "action_delay": (("latency", "max_action_delay_steps", 0),),
    "obs_delay": (("latency", "obs_delay_std_s", 0.0),),
    "sensor_noise": (("disturbances", "obs_noise", 0.0),),
    "imu": (("disturbances", "imu_tilt_rad", 0.0), ("disturbances", "imu_displacement_m", 0.0)),
}
#: The rows beside the components: the nominal robot, every component at once, the policy's own.
ROWS = ("nominal", *COMPONENTS, "all", "trained")

_PAPER = {"randomization": Randomization(), "latency": Latency(), "disturbances": Disturbances()}


def _with(cfg: EnvConfig, fields) -> EnvConfig:
    """``cfg`` with ``fields`` ((section, field, value), ...) set."""
    sections = {}
    for section, name, value in fields:
        sections.setdefault(section, {})[name] = value
    return dataclasses.replace(cfg, **{s: dataclasses.replace(getattr(cfg, s), **f) for s, f in sections.items()})


def row_config(policy_cfg: EnvConfig, row: str) -> EnvConfig:
    """The environment of one row (``ROWS``): ``policy_cfg`` on the nominal robot, plus the paper's
    values of the row's component (``all``: of every component); ``trained``: ``policy_cfg`` itself."""
    if row not in ROWS:
        raise UserError(f"unknown randomisation component {row!r}: choose from {', '.join(ROWS)}")
    if row == "trained":
        return policy_cfg
    nominal = _with(policy_cfg, [f for fields in COMPONENTS.values() for f in fields])
    drawn = [c for c in COMPONENTS if row in (c, "all")]
    return _with(nominal, [(s, n, getattr(_PAPER[s], n)) for c in drawn for s, n, _ in COMPONENTS[c]])


def parse_rows(text: str | None) -> tuple[str, ...]:
    rows = tuple(r for r in (text or ",".join(ROWS)).split(",") if r)
    bad = [r for r in rows if r not in ROWS]
    if bad or not rows:
        raise UserError(f"--components takes a comma list of {', '.join(ROWS)}, got {text!r}")
    return rows


def run(policy: str | Path, out: str | Path, rows=ROWS, episodes: int = 100, seconds: float = 20.0,
        kick_scale: float = 1.0, seed: int = 1234, say: Callable[[str], None] = print) -> list[dict]:
    """Survival per row of ``policy`` (a policy folder) over ``episodes`` episodes of ``seconds``
    (the kicks at ``kick_scale`` x the policy's stage's); writes ``out``/randomization.json, .csv,
    .md and .png and returns the rows."""
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.evaluation.ablation import test_config, wilson
    from bruce_rl.policy import load
    from bruce_rl.training.survival import survival

    if episodes < 1 or seconds <= 0 or kick_scale < 0:
        raise UserError(f"--episodes must be >= 1, --seconds > 0 and --kick-scale >= 0, got {episodes}, {seconds}, "
                        f"{kick_scale}")
    trained = load(policy)            # refuses a missing or damaged folder before any output
    out = Path(out)
    results = []
    for row in rows:
        cfg = test_config(row_config(trained.env_config, row), None, seconds)   # episodes of ``seconds``
        t0 = time.time()
        say(f"[randomization] {row}: building the environment ({len(results) + 1}/{len(rows)})")
        r = survival(LocomotionEnv.from_config(cfg), trained.act, episodes, seed=seed, kick_scale=kick_scale)
        ok = episodes - r["falls"]
        lo, hi = wilson(ok, episodes)
        results.append({"row": row, "survival": r["survival"], "ci95": [lo, hi], "episodes": episodes,
                        "seconds": seconds, "kick_scale": kick_scale,
                        "mean_time_to_fall_s": r["mean_time_to_fall_s"], "wall_s": time.time() - t0})
        say(f"[randomization] {row}: survival {r['survival']:.0%} [{lo:.0%}, {hi:.0%}]"
            + (f", falls after {r['mean_time_to_fall_s']:.1f} s on average" if r["falls"] else ""))
    out.mkdir(parents=True, exist_ok=True)
    meta = {"policy": str(policy), "seed": seed, "rows": results}
    atomic_write(out / "randomization.json", json.dumps(meta, indent=1))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=["row", "survival", "ci95_lo", "ci95_hi", "episodes", "seconds", "kick_scale",
                                        "mean_time_to_fall_s"])
    w.writeheader()
    for r in results:
        w.writerow({**{k: r[k] for k in w.fieldnames if k in r}, "ci95_lo": r["ci95"][0], "ci95_hi": r["ci95"][1]})
    atomic_write(out / "randomization.csv", buf.getvalue())
    atomic_write(out / "randomization.md", markdown(results, str(policy)))
    plot(results, out / "randomization.png", str(policy))
    say(f"[randomization] wrote {out}/randomization.json, .csv, .md, .png")
    return results


def markdown(results: list[dict], policy: str) -> str:
    r0 = results[0]
    title = (f"Survival of `{policy}` with one component of the paper's randomisation at a time "
             f"({r0['episodes']} episodes of {r0['seconds']:g} s, kicks at {r0['kick_scale']:g} x the stage's)")
    lines = [title, "",
             "| robot | survival | 95 % interval | mean time to fall |", "|---|---|---|---|"]
    for r in results:
        fall = f"{r['mean_time_to_fall_s']:.1f} s" if r["mean_time_to_fall_s"] is not None else "-"
        lines.append(f"| {r['row']} | {r['survival']:.0%} | {r['ci95'][0]:.0%}-{r['ci95'][1]:.0%} | {fall} |")
    return "\n".join(lines) + "\n"


def plot(results: list[dict], path: Path, policy: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.6))
    names = [r["row"] for r in results]
    s = [r["survival"] for r in results]
    err = [[v - r["ci95"][0] for v, r in zip(s, results)], [r["ci95"][1] - v for v, r in zip(s, results)]]
    ax.bar(names, s, yerr=err, capsize=3, color=["0.6" if n in ("nominal", "all", "trained") else "C0" for n in names])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("survival")
    ax.set_title(f"{policy}: one randomisation component at a time", fontsize=9)
    ax.tick_params(axis="x", rotation=40)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    plt.close(fig)
