"""MJX reproduces MuJoCo C on the closed-chain BRUCE (all mechanisms closed, no backlash).

One 1 s rollout from the ``home`` keyframe under the same noisy controls in both engines, MJX in
float32 (JAX's default, what training uses). About 25-45 s on a 2-core CPU, almost all of it JAX
compiling the scan. ``python -m bruce_rl.model.parity`` prints the full report (``--x64`` runs
MJX in float64, to tell precision from the engines' model differences).
"""

from __future__ import annotations

import math

import pytest

pytest.importorskip("mujoco.mjx")

from bruce_rl.model import BuildOptions, build  # noqa: E402
from bruce_rl.model.parity import mjx_vs_mujoco  # noqa: E402


def test_mjx_matches_mujoco_closed_chains():
    model = build(BuildOptions(mechanisms="all", backlash_deg={})).model
    report = mjx_vs_mujoco(model, seconds=1.0, key=0, ctrl_noise=0.05, seed=0)

    assert report["mjx_finite"], report
    assert report["c_finite"], report
    assert report["base_pos_max_diff_m"] is not None and report["base_pos_max_diff_m"] < 0.02, report
    # a gap is accepted only against motion well beyond it: the noisy controls move the robot
    assert report["base_travel_max_m"] > 5 * report["base_pos_max_diff_m"], report
    assert report["qpos_travel_max"] > 5 * report["qpos_max_diff"], report
    violation = report["eq_violation_mjx"]
    # Loop closures (five-bar, four-bar): point constraints, m.
    assert math.isfinite(violation["connect_max_m"]) and violation["connect_max_m"] < 1e-3, violation
    # Hip differential: joint-space tendon couplings, rad; the same bound, 1 mrad.
    assert violation["tendon_max"] < 1e-3, violation
