"""A stage's training curves from its ``metrics.csv`` rows: the run's ``curves.png`` and the
report's figure (``bruce-rl report RUN``) are this one drawing.

matplotlib and numpy only (no JAX), so that the report can draw it cheaply.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np


def as_floats(rows: list[dict]) -> list[dict]:
    """``metrics.csv`` rows (``csv.DictReader``'s strings) as floats; an empty cell is NaN."""
    return [{k: float(v or "nan") for k, v in r.items()} for r in rows]


def read_rows(path: Path) -> list[dict]:
    with open(path) as f:
        return as_floats(list(csv.DictReader(f)))


def draw(rows: list[dict], stage: str, target, **savefig) -> None:
    """Survival, reward, reward terms and PPO losses against environment steps (a column the rows
    lack, in an older run, is left out), saved to ``target`` (a file name or a binary file) with
    matplotlib's ``savefig`` options."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["env_steps"] for r in rows]) / 1e6
    fig, ax = plt.subplots(2, 2, figsize=(11, 7))

    def plot(a, columns, cut=0):
        for k in columns:
            if k in rows[0]:
                a.plot(steps, [r[k] for r in rows], label=k[cut:])

    plot(ax[0, 0], ["survival"])
    # apart for standing and for a gait ordered, where the stage has both
    if any(0.0 < r.get("gait/ordered", 0.0) < 1.0 for r in rows):
        plot(ax[0, 0], ["survival_standing", "survival_gait"])
    # the push curriculum's kick speed, the assist curriculum's share of the assistant, the command
    # and randomisation curriculums' scales
    shown = [k for k in ("kick_scale", "assist_scale", "command_scale", "randomization_scale")
             if any(r.get(k, 1.0) < 1.0 for r in rows)]
    if shown:
        plot(ax[0, 0], shown)
    if len(ax[0, 0].lines) > 1:
        ax[0, 0].legend(fontsize=7)
    ax[0, 0].set(title="20 s survival (training episodes)", ylim=(0, 1.02))
    plot(ax[0, 1], ["reward_per_step"])
    ax[0, 1].set(title="reward per step")
    plot(ax[1, 0], sorted(k for k in rows[0] if k.startswith("reward/")), 7)
    ax[1, 0].set(title="reward terms (scaled, per step)")
    ax[1, 0].legend(fontsize=6, ncol=2)
    plot(ax[1, 1], ["loss/policy_loss", "loss/v_loss", "loss/kl_mean"], 5)
    ax[1, 1].set(title="PPO losses", yscale="symlog")
    ax[1, 1].legend(fontsize=7)
    for a in ax.flat:
        a.set_xlabel("env steps (M)")
        a.grid(alpha=0.3)
    fig.suptitle(f"stage {stage}")
    fig.tight_layout()
    fig.savefig(target, **savefig)
    plt.close(fig)
