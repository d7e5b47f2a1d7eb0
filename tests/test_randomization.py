"""``bruce-rl randomization``: one component of the paper's randomisation at a time on the nominal robot."""

from __future__ import annotations

import dataclasses
import json

import pytest

from bruce_rl.env.config import EnvConfig, stage
from bruce_rl.evaluation import randomization as rz
from bruce_rl.files import UserError


def test_each_row_draws_its_component_at_the_papers_values_and_nothing_else():
    trained = stage("walk")     # a policy's own environment: its kicks, commands and randomisation
    trained = dataclasses.replace(trained, disturbances=dataclasses.replace(trained.disturbances, kick_speed_mps=(0.07, 0.35)))
    nominal = rz.row_config(trained, "nominal")
    r, lat, d = nominal.randomization, nominal.latency, nominal.disturbances
    assert (r.mass_scale, r.kp_offset, r.com_offset_m, r.foot_contact_offset_m) == ((1, 1), (0, 0), 0, (0, 0, 0))
    assert (r.backlash_deg, r.constraint_timeconst_scale) == ((0, 0), (1, 1))
    assert (lat.max_action_delay_steps, lat.obs_delay_std_s, d.obs_noise, d.imu_tilt_rad, d.imu_displacement_m) == (0, 0, 0, 0, 0)
    # what is not randomisation stays the policy's: its kicks, commands, terrain
    assert d.kick_speed_mps == (0.07, 0.35) and nominal.commands == trained.commands and nominal.terrain == trained.terrain
    # [P] "Latency": Uniform{0, 1, 2} action steps; only that differs from the nominal robot
    delay = rz.row_config(trained, "action_delay")
    assert delay.latency.max_action_delay_steps == 2
    assert dataclasses.replace(delay, latency=nominal.latency) == nominal
    # [P]: mass (1 +- 0.2), Kp +-20, foot contact (6, 3, 3) mm, COM 15 mm, noise 0.03, obs delay 10 ms, IMU 0.06 rad / 6 mm
    full = rz.row_config(trained, "all")
    assert full.randomization.mass_scale == (0.8, 1.2) and full.randomization.kp_offset == (-20, 20)
    assert full.randomization.foot_contact_offset_m == (0.006, 0.003, 0.003) and full.randomization.com_offset_m == 0.015
    assert (full.disturbances.obs_noise, full.latency.obs_delay_std_s) == (0.03, 0.01)
    assert (full.disturbances.imu_tilt_rad, full.disturbances.imu_displacement_m) == (0.06, 0.006)
    assert full.disturbances.kick_speed_mps == (0.07, 0.35)
    imu = rz.row_config(trained, "imu")
    assert (imu.disturbances.imu_tilt_rad, imu.disturbances.imu_displacement_m, imu.disturbances.obs_noise) == (0.06, 0.006, 0)
    assert rz.row_config(trained, "trained") is trained
    with pytest.raises(UserError, match="unknown randomisation component 'wind'"):
        rz.row_config(EnvConfig(), "wind")
    with pytest.raises(UserError, match="--components takes"):
        rz.parse_rows("mass,wind")
    assert rz.parse_rows(None) == rz.ROWS


def test_the_standing_policy_stands_on_the_nominal_robot_and_the_files_say_so(tmp_path):
    from pathlib import Path

    policy = Path(__file__).parents[1] / "policies" / "stand"
    with pytest.raises(UserError, match="--episodes must be >= 1"):
        rz.run(policy, tmp_path / "bad", ("nominal",), episodes=0)
    assert not (tmp_path / "bad").exists()
    said: list[str] = []
    rows = rz.run(policy, tmp_path / "out", ("nominal",), episodes=2, seconds=0.5, kick_scale=0.0, say=said.append)
    assert [r["row"] for r in rows] == ["nominal"] and rows[0]["survival"] == 1.0, rows
    saved = json.loads((tmp_path / "out" / "randomization.json").read_text())
    assert saved["rows"][0]["survival"] == 1.0 and saved["rows"][0]["ci95"][1] == 1.0
    assert (tmp_path / "out" / "randomization.csv").read_text().splitlines()[1].startswith("nominal,1.0")
    assert "| nominal | 100% |" in (tmp_path / "out" / "randomization.md").read_text()
    assert (tmp_path / "out" / "randomization.png").stat().st_size > 0
    assert any("survival 100%" in m for m in said)
