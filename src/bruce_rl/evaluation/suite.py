"""Run a suite on a policy (or the MPC) and write its results: ``results.json``, ``results.md``,
``runs.csv`` (one row per run), PNG plots and MP4 videos in one folder.

Every scenario's success is "no fall" within its duration (``metrics.survived``); the paper's
numbers are kept beside ours in ``PAPER`` (hardware, §V-C).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bruce_rl.evaluation import figures, metrics, scenarios
from bruce_rl.evaluation import surfaces as surf
from bruce_rl.files import UserError, atomic_write

#: The paper's reported values (§V-C, on hardware), for the tables.
PAPER = {
    "surfaces": {"rl": {"synthetic_grass": True, "foam": True, "smooth_concrete": True},
                 "mpc": {"synthetic_grass": True, "foam": False, "smooth_concrete": False}},
    "push_forward": {"velocity_mps": 0.38, "time_s": 0.66, "recovery_s": 5.0, "steps": 2},
    "one_leg_air_s": 1.07,
    "gait_frequency_hz": {"set": 1.9, "measured": 1.91},
    "peak_forward_speed_mps": {"rl": 0.18, "mpc": 0.25},
}


def load(policy: str):
    """``(batched policy fn or None, EnvConfig, meta)`` of ``zero`` or a policy folder."""
    from bruce_rl.env.config import stage

    if policy == "zero":
        return None, stage("stand"), {"stage": "stand", "policy": "zero"}
    path = Path(policy)
    if not (path / "policy.json").is_file():
        raise UserError(f"--policy {policy}: no policy.json there. Give a policy folder (e.g. runs/NAME/stand/policy, "
                        f"written at the end of a training stage) or 'zero'")
    from bruce_rl.policy import load as load_trained

    trained = load_trained(path)
    return trained.act, trained.env_config, trained.meta


# ---------------------------------------------------------------------- summaries
def _mean(xs):
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else None


def _by_label(trajs):
    out = defaultdict(list)
    for tr in trajs:
        out[tr.job.label].append(tr)
    return dict(out)


def _run_row(tr) -> dict:
    j = tr.job
    t_push = j.pushes[0][0] if j.pushes and j.scenario != "robustness" else 0.0
    return {"label": j.label, "episode": j.episode, "engine": tr.engine, "seconds": round(float(tr.t[-1]), 3),
            "fell_at_s": None if tr.fell_at is None else round(tr.fell_at, 3), "success": metrics.survived(tr.fell_at),
            "steps_taken": metrics.steps_taken(tr.contact, tr.dt, t_push),
            "gait_frequency_hz": metrics.gait_frequency_both(tr.contact, tr.dt), "solver_fallbacks": tr.solver_fallbacks,
            **(_mpc_columns(tr) if tr.state is not None else {})}


def _mpc_columns(tr) -> dict:
    """The MPC's state (true / estimated) and, estimated, the estimator's error over the run."""
    e = tr.estimate or {}

    def r(key, digits):
        return None if e.get(key) is None else round(e[key], digits)

    return {"state": tr.state, "estimate_tilt_deg_rms": r("estimate_tilt_deg_rms", 3),
            "estimate_tilt_deg_max": r("estimate_tilt_deg_max", 3),
            "estimate_velocity_mps_rms": r("estimate_velocity_rms", 4),
            "estimate_velocity_mps_max": r("estimate_velocity_max", 4)}


def estimator_errors(trajs) -> dict:
    """Per run label, the estimator's error against the simulator's truth, the mean over its
    episodes of each run's RMS and the largest max (the MPC with ``state="estimated"``)."""
    out = {}
    for label, tr in _by_label(trajs).items():
        est = [t.estimate for t in tr if t.estimate and t.estimate.get("estimate_tilt_deg_rms") is not None]
        if est:
            out[label] = {"episodes": len(est),
                          "tilt_deg_rms": _mean([e["estimate_tilt_deg_rms"] for e in est]),
                          "tilt_deg_max": float(max(e["estimate_tilt_deg_max"] for e in est)),
                          "velocity_mps_rms": _mean([e["estimate_velocity_rms"] for e in est]),
                          "velocity_mps_max": float(max(e["estimate_velocity_max"] for e in est))}
    return out


def summarize(trajs, s: scenarios.Suite, gait_hz: float) -> dict:
    """Every scenario's figures from its trajectories (plain numbers, JSON-ready); a scenario
    without runs is left out."""
    lab = _by_label(trajs)
    parts = {"surfaces": _surfaces(lab, s, gait_hz), "standing": _standing(lab, s), "push": _pushes(lab, s), "one_leg": _one_leg(lab, s),
             "walking": _walking(lab, s, gait_hz), "sweep": _sweep(lab, s), "robustness": _robustness(lab),
             "envelope": _envelope(lab, s)}
    return {k: v for k, v in parts.items() if v}


def _success_rate(tr) -> float:
    return float(np.mean([metrics.survived(t.fell_at) for t in tr]))


def _surfaces(lab, s: scenarios.Suite, gait_hz: float | None) -> dict:
    """In-place stepping: success = no fall and at least ``min_step_share`` of the touchdowns of a
    gait at the clock's frequency (both feet) over the run."""
    sc = {}
    for name in s.surfaces.surfaces:
        tr = lab.get(f"surfaces/{name}", [])
        if tr:
            steps = [metrics.steps_taken(t.contact, t.dt) for t in tr]
            needed = s.surfaces.min_step_share * 2 * (gait_hz or 0.0) * s.surfaces.duration_s
            ok = [metrics.survived(t.fell_at) and n >= needed for t, n in zip(tr, steps)]
            sc[name] = {"episodes": len(tr), "success_rate": float(np.mean(ok)), "survival": _success_rate(tr),
                        "seconds": float(np.mean([t.t[-1] for t in tr])), "steps_needed": needed,
                        "fell_at_s": [t.fell_at for t in tr], "steps_taken": steps,
                        "steps_taken_mean": _mean(steps),
                        "gait_frequency_hz": _mean([metrics.gait_frequency_both(t.contact, t.dt) for t in tr])}
    return sc


def _standing(lab, s: scenarios.Suite) -> dict:
    """Zero command, no push: success = no fall; a policy that stands still makes no touchdowns."""
    out = {}
    for label, tr in lab.items():
        if label.startswith("standing/"):
            per10 = [10.0 * metrics.steps_taken(t.contact, t.dt) / max(float(t.t[-1]), t.dt) for t in tr]
            out[label.split("/", 1)[1]] = {"episodes": len(tr), "success_rate": _success_rate(tr),
                                           "seconds": float(np.mean([t.t[-1] for t in tr])),
                                           "touchdowns_per_10s_mean": _mean(per10),
                                           "touchdowns_per_10s_max": float(max(per10))}
    return out


def _pushes(lab, s: scenarios.Suite) -> dict:
    pu = {}
    for p in s.pushes:
        tr = lab.get(f"push/{p.name}", [])
        if not tr:
            continue
        rec = [metrics.recovery_time(t.t, t.vel[:, :2], p.time_s, p.settle_threshold_mps) if t.fell_at is None else None
               for t in tr]
        rec = [None if r is None else round(r, 3) for r in rec]
        k = int(round(p.time_s / tr[0].dt))
        pu[p.name] = {"push_mps": list(p.velocity_mps), "time_s": p.time_s, "episodes": len(tr),
                      "success_rate": _success_rate(tr),
                      "recovery_time_s": rec, "recovery_time_s_mean": _mean(rec),
                      "never_settled": int(sum(r is None and t.fell_at is None for r, t in zip(rec, tr))),
                      "steps_taken_mean": _mean([metrics.steps_taken(t.contact, t.dt, p.time_s) for t in tr]),
                      "velocity_jump_mps": _mean([float(np.linalg.norm(t.vel[k, :2] - t.vel[k - 1, :2]))
                                                  for t in tr if len(t.vel) > k]),
                      "peak_speed_after_mps": _mean([float(np.max(np.linalg.norm(t.vel[k:, :2], axis=1)))
                                                     for t in tr if len(t.vel) > k])}
    return pu


def _envelope(lab, s: scenarios.Suite) -> dict:
    """Per direction: survival at each speed and the largest speed recovered in every episode at
    it and at every speed below (0: not even the smallest)."""
    out = {}
    for name, _ in s.envelope.directions:
        rows = []
        for v in s.envelope.speeds_mps:
            tr = lab.get(f"envelope/{name}/{v:g}", [])
            if tr:
                rows.append({"speed_mps": v, "episodes": len(tr), "survival": _success_rate(tr),
                             "steps_taken_mean": _mean([metrics.steps_taken(t.contact, t.dt, s.envelope.time_s) for t in tr]),
                             "fell_at_s": [t.fell_at for t in tr]})
        if rows:
            largest = 0.0
            for r in rows:
                if r["survival"] < 1.0:
                    break
                largest = r["speed_mps"]
            out[name] = {"speeds": rows, "largest_recovered_mps": largest}
    return out


def _one_leg(lab, s: scenarios.Suite) -> dict | None:
    tr = lab.get("one_leg", [])
    if not tr:
        return None
    o = s.one_leg
    air = [metrics.longest_air_time(t.contact, t.dt, o.time_s) for t in tr]
    return {"push_mps": list(o.velocity_mps), "time_s": o.time_s, "episodes": len(tr),
            "success_rate": _success_rate(tr),
            "air_time_s": air, "air_time_s_mean": _mean(air), "air_time_s_max": float(max(air))}


def _walking(lab, s: scenarios.Suite, gait_hz: float) -> dict | None:
    tr = lab.get("walking", [])
    if not tr:
        return None
    w = s.walking
    freq, peak, mean_v, steps = [], [], [], []
    for t in tr:
        keep = t.t >= w.settle_s
        freq.append(metrics.gait_frequency_both(t.contact[keep], t.dt))
        yaw = np.unwrap(metrics.yaw_of(t.base_quat))
        fwd = np.cumsum(metrics.heading_velocity(t.vel[:, :2], yaw)[:, 0]) * t.dt   # distance along the heading
        if t.fell_at is not None:       # a falling base is fast but not walking: drop the last second
            fwd = fwd[:max(0, len(fwd) - int(round(1.0 / t.dt)))]
        peak.append(metrics.peak_speed(fwd, t.dt))
        mean_v.append(metrics.tracking(t.t, t.vel[:, :2], t.base_quat, t.job.command, w.settle_s)["measured"])
        steps.append(metrics.steps_taken(t.contact, t.dt, w.settle_s))
    return {"command_vx_mps": tr[0].job.command[0], "set_gait_frequency_hz": gait_hz,
            "episodes": len(tr), "success_rate": _success_rate(tr),
            "fell_at_s": [t.fell_at for t in tr], "gait_frequency_hz": freq, "gait_frequency_hz_mean": _mean(freq),
            "peak_forward_speed_mps": _mean(peak),
            "mean_forward_speed_mps": _mean([m[0] if m else None for m in mean_v]),
            "steps_taken_mean": _mean(steps), "measured_s": w.measure_s}


def _sweep(lab, s: scenarios.Suite) -> dict | None:
    rows = []
    for c in s.sweep.commands:
        tr = lab.get(f"sweep/{c[0]:+.2f},{c[1]:+.2f},{c[2]:+.2f}", [])
        if not tr:
            continue
        m = [metrics.tracking(t.t, t.vel[:, :2], t.base_quat, c, s.sweep.settle_s) for t in tr if t.fell_at is None]
        meas = np.mean([x["measured"] for x in m if x["measured"]], axis=0).tolist() if m and all(x["measured"] for x in m) else None
        rows.append({"command": list(c), "episodes": len(tr), "falls": int(sum(t.fell_at is not None for t in tr)),
                     "fell_at_s": [t.fell_at for t in tr],
                     "measured": meas, "error_lin_mps": _mean([x["error_lin"] for x in m]),
                     "error_yaw_rad_s": _mean([x["error_yaw"] for x in m]), "rms_lin_mps": _mean([x["rms_lin"] for x in m])})
    if not rows:
        return None
    errs = [r["rms_lin_mps"] for r in rows if r["rms_lin_mps"] is not None]
    return {"commands": rows, "rms_lin_mps_mean": _mean(errs)}


def _robustness(lab) -> dict:
    rb = {}
    for label, tr in lab.items():
        if label.startswith("robustness/"):
            rb[label.split("/", 1)[1]] = {"episodes": len(tr), "survival": _success_rate(tr),
                                          "mean_time_to_fall_s": _mean([t.fell_at for t in tr]),
                                          "seconds": float(max(t.job.duration_s for t in tr))}
    return rb


def engine_gap(a, b) -> dict:
    """Per run label, the figures in two engines and how far the base drifts apart (same jobs,
    seeds and pushes: the difference is the physics)."""
    la, lb = _by_label(a), _by_label(b)
    out = {}
    for label in sorted(set(la) & set(lb)):
        ra, rb_ = [_run_row(t) for t in la[label]], [_run_row(t) for t in lb[label]]
        drift, when = [], []
        for ta, tb in zip(la[label], lb[label]):
            n = min(len(ta.qpos), len(tb.qpos))
            d = np.linalg.norm(ta.base_pos[:n] - tb.base_pos[:n], axis=1)
            drift.append(float(d.max()))
            when.append(float(np.argmax(d) * ta.dt))

        def side(rows, trs):
            return {"success_rate": _mean([r["success"] for r in rows]), "steps": _mean([r["steps_taken"] for r in rows]),
                    "gait_frequency_hz": _mean([r["gait_frequency_hz"] for r in rows]),
                    "fell_at_s": _mean([t.fell_at for t in trs])}

        out[label] = {a[0].engine: side(ra, la[label]), b[0].engine: side(rb_, lb[label]),
                      "max_base_position_difference_m": _mean(drift), "at_s": _mean(when)}
    return out


# ---------------------------------------------------------------------- markdown
def _f(x, fmt="{:.2f}"):
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    return fmt.format(x)


def markdown(results: dict) -> str:
    r, sc = results, results["scenarios"]
    who = "mpc" if r["controller"] == "mpc" else "rl"
    state = f", {r['mpc_state']} state" if r.get("mpc_state") else ""
    lines = [f"# Evaluation: {r['policy']} ({r['controller']}{state}, stage {r['stage']}), suite {r['suite']}, "
             f"engine {r['engine']}", "",
             f"{r['episodes']} episode(s) per scenario; wall time {r['wall_s']:.0f} s; {r['host']}.", ""]
    if r.get("mpc_state"):
        lines += [f"The MPC reads the {MPC_STATE_LABEL[r['mpc_state']]}.", ""]
    sections = (("surfaces", lambda v: _md_surfaces(v, who)), ("standing", _md_standing), ("push", _md_pushes), ("one_leg", _md_one_leg),
                ("walking", _md_walking), ("sweep", _md_sweep), ("robustness", _md_robustness),
                ("envelope", _md_envelope))
    for key, section in sections:
        if key in sc:
            lines += section(sc[key]) + [""]
    if r.get("estimator"):
        lines += _md_estimator(r["estimator"]) + [""]
    if r.get("engine_gap"):
        lines += _md_engine_gap(r["engine_gap"]) + [""]
    for note in r.get("notes", []):
        lines.append(f"* {note}")
    return "\n".join(lines) + "\n"


def _md_surfaces(surfaces: dict, who: str) -> list[str]:
    lines = ["## In-place stepping success (paper: Table \"In-place stepping success\")", "",
             "Ordered to step in place (zero velocity, the gait clock running); success = no fall and at least "
             "the steps given.", "",
             "| surface | success rate | no fall | seconds | steps taken (needed) | gait (Hz) | paper (hardware) |",
             "|---|---|---|---|---|---|---|"]
    for name, v in surfaces.items():
        paper = PAPER["surfaces"][who].get(name)
        lines.append(f"| {name} | {v['success_rate']:.0%} ({v['episodes']}) | {v['survival']:.0%} | {v['seconds']:.0f} | "
                     f"{_f(v['steps_taken_mean'], '{:.1f}')} ({v['steps_needed']:.0f}) | "
                     f"{_f(v['gait_frequency_hz'])} | {'✓' if paper else '✗'} |")
    return lines


def _md_standing(standing: dict) -> list[str]:
    lines = ["## Standing at zero command (no push)", "",
             "| surface | no fall | seconds | touchdowns per 10 s: mean | max |", "|---|---|---|---|---|"]
    for name, v in standing.items():
        lines.append(f"| {name} | {v['success_rate']:.0%} ({v['episodes']}) | {v['seconds']:.0f} | "
                     f"{_f(v['touchdowns_per_10s_mean'], '{:.1f}')} | {_f(v['touchdowns_per_10s_max'], '{:.1f}')} |")
    return lines


def _md_pushes(pushes: dict) -> list[str]:
    lines = ["## Standstill pushes (paper: Fig. \"Perturbation disturbance rejection\": 0.38 m/s at 0.66 s, "
             "steady after 5 s, two steps)", "",
             "| push | velocity (m/s) | at (s) | measured jump (m/s) | success | recovery (s) | steps | peak speed (m/s) |",
             "|---|---|---|---|---|---|---|---|"]
    for name, v in pushes.items():
        lines.append(f"| {name} | {v['push_mps']} | {v['time_s']} | {_f(v['velocity_jump_mps'])} | "
                     f"{v['success_rate']:.0%} | {_f(v['recovery_time_s_mean'])}"
                     f"{' (%d never settled)' % v['never_settled'] if v['never_settled'] else ''} | "
                     f"{_f(v['steps_taken_mean'], '{:.1f}')} | {_f(v['peak_speed_after_mps'])} |")
    return lines


def _md_envelope(v: dict) -> list[str]:
    speeds = [r["speed_mps"] for r in next(iter(v.values()))["speeds"]]
    lines = ["## Push-recovery envelope (beyond the paper): standstill pushes by direction and speed", "",
             "Survival (steps taken after the push) per push speed; largest = the largest speed recovered in "
             "every episode at it and below. The ankles alone absorb about 0.26 m/s forward, 0.18 backward, 0.45 sideways.", "",
             "| direction | " + " | ".join(f"{x:g} m/s" for x in speeds) + " | largest recovered (m/s) |",
             "|---|" + "---|" * (len(speeds) + 1)]
    for name, d in v.items():
        cells = [f"{r['survival']:.0%} ({_f(r['steps_taken_mean'], '{:.1f}')})" for r in d["speeds"]]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {d['largest_recovered_mps']:g} |")
    return lines


def _md_one_leg(v: dict) -> list[str]:
    return ["## One-leg balance after a sideways push (paper: left leg in the air 1.07 s)", "",
            f"push {v['push_mps']} m/s at {v['time_s']} s: success {v['success_rate']:.0%}, longest single-foot "
            f"support {_f(v['air_time_s_mean'])} s mean, {_f(v['air_time_s_max'])} s max."]


def _md_walking(v: dict) -> list[str]:
    return ["## Walking (paper: set 1.9 Hz, measured 1.91 Hz; peak forward speed 0.18 m/s on hardware)", "",
            f"command vx = {v['command_vx_mps']:.2f} m/s for {v['measured_s']:.0f} s after settling: success "
            f"{v['success_rate']:.0%}, gait frequency {_f(v['gait_frequency_hz_mean'])} Hz (set "
            f"{_f(v['set_gait_frequency_hz'], '{}')} Hz; '—' = no periodic stepping), peak forward speed "
            f"{_f(v['peak_forward_speed_mps'], '{:.3f}')} m/s, mean {_f(v['mean_forward_speed_mps'], '{:.3f}')} m/s, "
            f"{_f(v['steps_taken_mean'], '{:.1f}')} steps"
            + (f"; falls at {', '.join(f'{x:.2f}' for x in v['fell_at_s'] if x is not None)} s" if v["success_rate"] < 1 else "")
            + "."]


def _md_sweep(sweep: dict) -> list[str]:
    lines = ["## Velocity tracking over a command sweep", "",
             "| command (vx, vy, yaw) | falls | measured (vx, vy, yaw) | error of mean (m/s) | RMS 1-s error (m/s) |",
             "|---|---|---|---|---|"]
    for row in sweep["commands"]:
        meas = "—" if row["measured"] is None else ", ".join(f"{x:+.3f}" for x in row["measured"])
        lines.append(f"| {', '.join(f'{x:+.2f}' for x in row['command'])} | {row['falls']}/{row['episodes']} | "
                     f"{meas} | {_f(row['error_lin_mps'], '{:.3f}')} | {_f(row['rms_lin_mps'], '{:.3f}')} |")
    return lines


def _md_robustness(robustness: dict) -> list[str]:
    lines = ["## Robustness (survival)", "", "| condition | episodes | survival | mean time to fall (s) |",
             "|---|---|---|---|"]
    for name, v in robustness.items():
        lines.append(f"| {name} | {v['episodes']} | {v['survival']:.0%} | {_f(v['mean_time_to_fall_s'])} |")
    return lines


#: The markdown's words for the MPC's ``state``.
MPC_STATE_LABEL = {"true": "true state: the simulator's qpos, qvel and touch sensors",
                   "estimated": "estimated state: IMU and motor encoders with the policy's sensor noise, IMU tilt "
                                "and observation delay (control/estimator.py)"}


def _md_estimator(errors: dict) -> list[str]:
    lines = ["## State estimator error against the simulator's truth (MPC, estimated state)", "",
             "Every 2-ms control tick: tilt = angle between the estimated and the true base z axes; velocity = "
             "the base's linear velocity (world). RMS: the mean over the episodes of each run's RMS.", "",
             "| run | episodes | tilt RMS (deg) | tilt max (deg) | velocity RMS (m/s) | velocity max (m/s) |",
             "|---|---|---|---|---|---|"]
    for label, v in errors.items():
        lines.append(f"| {label} | {v['episodes']} | {v['tilt_deg_rms']:.2f} | {v['tilt_deg_max']:.2f} | "
                     f"{v['velocity_mps_rms']:.3f} | {v['velocity_mps_max']:.3f} |")
    return lines


def _md_engine_gap(gap: dict) -> list[str]:
    first = next(iter(gap.values()))
    e0, e1 = [k for k in first if isinstance(first[k], dict)]
    lines = ["## Engine gap (same runs, seeds and pushes on both engines)", "",
             f"| run | success {e0} | success {e1} | fall {e0} (s) | fall {e1} (s) | steps {e0} | steps {e1} | "
             f"max base position difference (m) | at (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for label, v in gap.items():
        a, b = v[e0], v[e1]
        lines.append(f"| {label} | {_f(a['success_rate'])} | {_f(b['success_rate'])} | {_f(a['fell_at_s'])} | "
                     f"{_f(b['fell_at_s'])} | {_f(a['steps'], '{:.1f}')} | {_f(b['steps'], '{:.1f}')} | "
                     f"{_f(v['max_base_position_difference_m'], '{:.5f}')} | {_f(v['at_s'])} |")
    return lines


# ---------------------------------------------------------------------- driver
def _write_csv(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    atomic_write(path, buf.getvalue())


def _figures(trajs, s, out: Path, results: dict) -> list[str]:
    lab = _by_label(trajs)
    files = []
    for p in s.pushes:
        if f"push/{p.name}" in lab:
            files.append(figures.push_velocity(lab[f"push/{p.name}"], f"Push {p.name}: {p.velocity_mps} m/s at "
                                             f"{p.time_s} s ({trajs[0].engine})", out / f"push_{p.name}.png").name)
    by_surface = {n: lab[f"surfaces/{n}"] for n in s.surfaces.surfaces if f"surfaces/{n}" in lab}
    if by_surface:
        files.append(figures.surfaces(by_surface, out / "surfaces.png").name)
    if "one_leg" in lab:
        files.append(figures.contacts(lab["one_leg"][0], "One-leg balance after a sideways push: foot contacts",
                                    out / "one_leg.png").name)
    if "walking" in lab:
        files.append(figures.walking(lab["walking"][0], out / "walking.png").name)
    if "sweep" in results["scenarios"]:
        files.append(figures.sweep(results["scenarios"]["sweep"]["commands"], out / "sweep.png").name)
    return files


def _videos(trajs, model, out: Path, progress, max_s: float = 10.0) -> list[str]:
    """MP4 of the runs marked ``video``, their first ``max_s`` (software rendering: ~25 frames/s here)."""
    from bruce_rl.render import write_video

    files = []
    for tr in trajs:
        if not tr.job.video:
            continue
        name = tr.job.label.replace("/", "_") + ".mp4"
        n = int(round(max_s / tr.dt)) + 1
        # every second control step at 25 fps is real time; 320x240 keeps software rendering short
        write_video(model, tr.qpos[:n:2].astype(np.float64), out / name, fps=25, width=320, height=240)
        files.append(name)
        progress(f"  video {name}")
    return files


#: Who acts in a suite: the policy, the model-based baseline, the predictive-sampling oracle.
CONTROLLERS = ("rl", "mpc", "sampling")


def run_suite(policy: str = "zero", engine: str = "mujoco", suite_name: str | scenarios.Suite = "quick",
             episodes: int | None = None,
             out: str | Path = "eval", controller: str = "rl", engine_gap_engine: str | None = None,
             only: tuple[str, ...] = scenarios.DEFAULT_SCENARIOS, videos: bool = True,
             progress: Callable[[str], None] | None = None, trajectories: list | None = None,
             mpc_state: str = "true", sampling_population: int = 64, push_stepping: bool = False) -> dict:
    """Run suite ``suite_name`` (a name, or a ``scenarios.Suite`` as it stands: ``episodes`` is then
    ignored) and write everything into ``out``; return the results dict (``trajectories``: a list
    that receives every run's ``rollout.Trajectory``). ``mpc_state``: what the MPC reads, the
    simulator's state ("true") or the estimator's ("estimated"; ``rollout.run_mpc``);
    ``sampling_population``: the sampling oracle's rollouts per decision; ``push_stepping``: the push
    and one-leg runs with the order to step in place (``scenarios.jobs``; the policy only)."""
    import platform

    from bruce_rl.evaluation import rollout

    progress = progress or rollout.say
    if push_stepping and controller != "rl":
        raise UserError(f"--push-stepping orders the policy to step in place; --controller {controller} has no "
                        f"such order: drop --push-stepping or use --controller rl")
    t0 = time.time()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = suite_name if isinstance(suite_name, scenarios.Suite) else scenarios.suite(suite_name, episodes)
    if not videos:
        s = dataclasses.replace(s, videos=False)
    if controller not in CONTROLLERS:
        raise UserError(f"--controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
    if mpc_state not in rollout.MPC_STATES:
        raise UserError(f"--state must be one of {', '.join(rollout.MPC_STATES)}, got {mpc_state!r}")
    act, cfg, meta = load(policy) if controller == "rl" else (None, None, {"stage": "-"})
    if cfg is None:
        from bruce_rl.env.config import stage

        cfg = stage("stand")
    job_list = scenarios.jobs(s, cfg.commands.vx_mps[1], cfg.disturbances, cfg.control_dt_s, only, push_stepping)
    if not job_list:
        raise UserError(f"nothing to run: --only {','.join(only)} leaves no runs in suite {s.name}")
    progress(f"[eval] {controller} {policy} (stage {meta.get('stage')}), suite {s.name}, {s.episodes} episode(s), "
             f"engine {engine if controller == 'rl' else 'mujoco (own loop)'}"
             + (f", {mpc_state} state" if controller == "mpc" else ""))
    gap, notes = None, []
    if controller == "rl":
        trajs, model, gap = _run_rl(act, cfg, job_list, engine, engine_gap_engine, progress)
    elif controller == "sampling":
        trajs, model, notes = _run_sampling(cfg, s, job_list, progress, sampling_population)
    else:
        trajs, model, notes = _run_mpc(cfg, s, job_list, progress, mpc_state)
    if trajectories is not None:
        trajectories.extend(trajs)
    if push_stepping:
        notes.append("--push-stepping: the push and one-leg runs were ordered to step in place (the gait clock "
                     "running at zero velocity); the paper's pushes find the robot standing")
    if act is None and controller == "rl":
        notes.append("policy 'zero': the servos hold the nominal pose (a fresh policy's behaviour)")
    if act is not None and meta.get("stage") in ("stand", "kicks", "terrain") and cfg.commands.step_probability == 0:
        notes.append(f"stage-{meta.get('stage')} policy: trained with zero commands and no stepping reward, so the "
                     f"walking, sweep and in-place stepping scenarios measure what it does (it may not step)")
    results = {"policy": str(policy), "controller": controller, "stage": meta.get("stage"), "engine": engine if controller == "rl" else "mujoco",
               "suite": s.name, "episodes": s.episodes, "host": f"{platform.node()} {platform.processor() or platform.machine()}",
               "scenarios": summarize(trajs, s, cfg.reward_shape.gait_frequency_hz if controller == "rl" else None), "paper": PAPER,
               "config": {"suite": dataclasses.asdict(s), "surfaces": {k: surf.as_dict(v) for k, v in surf.SURFACES.items()},
                          "nominal_action_delay_steps": min(1, cfg.latency.max_action_delay_steps)},
               "engine_gap": gap, "notes": notes, "policy_meta": {k: v for k, v in meta.items() if k in ("stage", "provenance")},
               "mpc_state": mpc_state if controller == "mpc" else None, "push_stepping": push_stepping,
               "estimator": estimator_errors(trajs) if controller == "mpc" and mpc_state == "estimated" else None}
    _write_results(results, trajs, s, model, out, progress, t0)
    return results


def _run_rl(act, cfg, job_list, engine: str, engine_gap_engine: str | None, progress):
    """The policy's trajectories through the environment, the model they ran on and, with
    ``engine_gap_engine``, the gap to that engine on the training floor's runs."""
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.evaluation import rollout

    dt = cfg.control_dt_s
    env = LocomotionEnv.from_config(rollout.eval_config(cfg, max(j.steps(dt) for j in job_list)), engine)
    trajs = rollout.run_policy(env, act, job_list, progress=progress)
    gap = None
    if engine_gap_engine:
        other = [dataclasses.replace(j, video=False) for j in job_list if j.surface.name == "training"]
        env2 = LocomotionEnv.from_config(rollout.eval_config(cfg, max(j.steps(dt) for j in other)), engine_gap_engine)
        progress(f"[eval] engine gap: the {len(other)} runs on the training floor again on {engine_gap_engine}")
        trajs2 = rollout.run_policy(env2, act, other, progress=progress)
        gap = engine_gap([t for t in trajs if t.job.surface.name == "training"], trajs2)
    return trajs, env.model, gap


def _run_mpc(cfg, s: scenarios.Suite, job_list, progress, state: str = "true"):
    """The model-based baseline's trajectories, the model they ran on and the notes they need."""
    from bruce_rl.env.locomotion import robot
    from bruce_rl.evaluation import rollout

    trajs = rollout.run_mpc(job_list, s.mpc_max_s, cfg, progress, state)
    notes = [f"MPC {tr.job.label} #{tr.job.episode}: {tr.solver_fallbacks} control ticks fell back on a QP "
             f"without a solution (the last plan / torques held; control/wbc.py)" for tr in trajs if tr.solver_fallbacks]
    notes.append(f"MPC runs are capped at {s.mpc_max_s:g} s each; randomised runs meet the policy's robot of the "
                 f"same seed (masses, CoM, feet, backlash; servo gains do not apply to its torque motors)")
    if state == "true":
        notes.append("MPC on the true state: it reads the simulator's qpos/qvel and touch sensors (no sensor "
                     "noise or delay; --state estimated for the robot's own sensors)")
    else:
        d, lat = cfg.disturbances, cfg.latency
        notes.append(f"MPC on the estimated state (control/estimator.py): IMU and motor encoders with uniform noise "
                     f"+-{d.obs_noise:g} (x 9.81 m/s^2 on the accelerometer), the job's IMU tilt and displacement "
                     f"(none on the nominal robot), observation delay |N(0, {lat.obs_delay_std_s * 1e3:g} ms)| "
                     f"clipped to {cfg.control_dt_s * 1e3:g} ms, drawn every {cfg.control_dt_s * 1e3:g} ms; "
                     f"contact from kinematics")
    return trajs, robot(rollout.eval_config(cfg, 0)).model, notes       # the flat-floor model, for the videos


def _run_sampling(cfg, s: scenarios.Suite, job_list, progress, population: int = 64):
    """The sampling oracle's trajectories, the model they ran on and the notes they need."""
    from bruce_rl.control.sampling import SamplingConfig
    from bruce_rl.env.locomotion import robot
    from bruce_rl.evaluation import rollout

    c = SamplingConfig(population=population)
    trajs = rollout.run_sampling(job_list, s.mpc_max_s, cfg, progress, c)
    notes = [f"sampling oracle (control/sampling.py): predictive sampling on the exact model from the true state, "
             f"no sensor noise or delay; {c.population} rollouts of {c.horizon_s:g} s every "
             f"{c.decide_steps * cfg.control_dt_s * 1e3:g} ms; motor targets held at {1 / cfg.control_dt_s:g} Hz "
             f"as the policy's. What it recovers is recoverable on this model with these servos; what it does "
             f"not may still be (it is a lower bound on the body's ability)",
             f"oracle runs are capped at {s.mpc_max_s:g} s each; episode e seeds the sampler with e"]
    return trajs, robot(rollout.eval_config(cfg, 0)).model, notes


def _write_results(results: dict, trajs, s: scenarios.Suite, model, out: Path, progress, t0: float) -> None:
    """Figures, videos, ``runs.csv``, ``results.json`` and ``results.md`` (also printed) into ``out``."""
    progress("[eval] figures and videos")
    results["figures"] = _figures(trajs, s, out, results)
    results["videos"] = _videos(trajs, model, out, progress) if s.videos else []
    results["wall_s"] = time.time() - t0
    _write_csv(out / "runs.csv", [_run_row(t) for t in trajs])
    atomic_write(out / "results.json", json.dumps(results, indent=1, default=_json_default))
    md = markdown(results)
    atomic_write(out / "results.md", md)
    progress(md)
    progress(f"[eval] wrote {out}/results.json, results.md, runs.csv, {len(results['figures'])} PNG, "
             f"{len(results['videos'])} MP4 in {results['wall_s']:.0f} s")


def _json_default(x):
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x)}")
