"""MJX reproduces MuJoCo C on the closed-chain BRUCE (all mechanisms closed, no backlash).

One 1 s rollout from the ``home`` keyframe under the same noisy controls in both engines (about
30-45 s on a 2-core CPU, almost all of it JAX compiling the scan).

MJX runs in float64 here. In float32 (JAX's default) the same rollout meets the base-position
bound (~5 mm) and stays finite, but the worst connect residual reaches ~1.06 mm, just over the
1 mm bound, against ~0.18 mm in float64: the 2 g mechanism links make the constraint problem
badly conditioned for float32. Run ``python -m bruce_rl.model.parity`` (add ``--x64``) for the
full report.
"""

from __future__ import annotations

import math

import pytest

pytest.importorskip("mujoco.mjx")

from bruce_rl.model import BuildOptions, build  # noqa: E402
from bruce_rl.model.parity import mjx_vs_mujoco  # noqa: E402


def test_mjx_matches_mujoco_closed_chains():
    model = build(BuildOptions(mechanisms="all", backlash_deg={})).model
    report = mjx_vs_mujoco(model, seconds=1.0, key=0, ctrl_noise=0.05, seed=0, x64=True)

    assert report["mjx_finite"], report
    assert report["c_finite"], report
    assert report["base_pos_max_diff_m"] is not None and report["base_pos_max_diff_m"] < 0.02, report
    violation = report["eq_violation_mjx"]
    assert math.isfinite(violation["connect_max_m"]) and violation["connect_max_m"] < 1e-3, violation
    # Tendon couplings (hip differential) are in joint space, rad: the same bound, 1 mrad.
    assert violation["tendon_max"] < 1e-3, violation
