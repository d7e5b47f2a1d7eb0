"""PNG figures of a suite (matplotlib, Agg): the paper's push figure and one per scenario."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bruce_rl.evaluation import metrics
from bruce_rl.files import atomic_path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return path


def push_velocity(trajs, title: str, path: Path) -> Path:
    """Base linear velocity vs time (the paper's Fig. "Perturbation disturbance rejection from
    standstill"): x and y of every episode, the push time marked."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    for n, tr in enumerate(trajs):
        a = 1.0 if n == 0 else 0.25
        ax.plot(tr.t, tr.vel[:, 0], color="C0", alpha=a, label="$\\dot x$" if n == 0 else None)
        ax.plot(tr.t, tr.vel[:, 1], color="C1", alpha=a, label="$\\dot y$" if n == 0 else None)
        if tr.fell_at is not None:
            ax.axvline(tr.fell_at, color="red", ls=":", alpha=a)
    for t, *_ in trajs[0].job.pushes:
        ax.axvline(t, color="k", ls="--", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("base linear velocity (m/s)")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def contacts(tr, title: str, path: Path) -> Path:
    """Foot contact raster and base height of one trajectory (steps, one-leg phases, falls)."""
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.4, 3.4), sharex=True, gridspec_kw={"height_ratios": [1, 2]})
    for i, name in enumerate(("right", "left")):
        a1.fill_between(tr.t, i, i + 0.8 * tr.contact[:, i], step="post", color=f"C{i}", label=name)
    a1.set_yticks([0.4, 1.4], ["right", "left"])
    a1.set_title(title, fontsize=9)
    a2.plot(tr.t, tr.base_pos[:, 2], color="k")
    a2.set_ylabel("base z (m)")
    a2.set_xlabel("time (s)")
    for t, *_ in tr.job.pushes[:20]:
        a2.axvline(t, color="grey", ls="--", lw=0.6)
    a2.grid(alpha=0.3)
    return _save(fig, path)


def surfaces(trajs_by_surface: dict, path: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.0))
    for n, (name, trajs) in enumerate(trajs_by_surface.items()):
        for e, tr in enumerate(trajs):
            ax.plot(tr.t, tr.base_pos[:, 2], color=f"C{n}", alpha=1.0 if e == 0 else 0.3, label=name if e == 0 else None)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("base z (m)")
    ax.set_title("In-place stepping on each surface (base height; a line that stops fell)", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def sweep(rows: list[dict], path: Path) -> Path:
    """Measured against commanded velocity over the sweep."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(8.0, 2.8))
    for ax, i, name in zip(axes, range(3), ("vx (m/s)", "vy (m/s)", "yaw rate (rad/s)")):
        c = [r["command"][i] for r in rows if r["measured"] is not None]
        m = [r["measured"][i] for r in rows if r["measured"] is not None]
        ax.scatter(c, m, s=14)
        lim = [min(c + m + [-0.1]) - 0.05, max(c + m + [0.1]) + 0.05]
        ax.plot(lim, lim, "k--", lw=0.8)
        ax.set_xlabel(f"commanded {name}", fontsize=8)
        ax.set_ylabel("measured", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle("Velocity tracking over the command sweep (mean after the settling time)", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def walking(tr, path: Path) -> Path:
    plt = _plt()
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(6.4, 3.4), sharex=True)
    yaw = np.unwrap(metrics.yaw_of(tr.base_quat))
    v = metrics.heading_velocity(tr.vel[:, :2], yaw)
    a1.plot(tr.t, metrics.moving_average(v[:, 0], int(round(1.0 / tr.dt))), label="forward speed (1-s mean)")
    a1.axhline(tr.job.command[0], color="k", ls="--", lw=0.8, label="command")
    a1.set_ylabel("m/s")
    a1.legend(fontsize=7)
    a1.grid(alpha=0.3)
    for i in range(2):
        a2.fill_between(tr.t, i, i + 0.8 * tr.contact[:, i], step="post", color=f"C{i}")
    a2.set_yticks([0.4, 1.4], ["right", "left"])
    a2.set_xlabel("time (s)")
    a1.set_title(f"Walking at command vx = {tr.job.command[0]:.2f} m/s", fontsize=9)
    return _save(fig, path)
