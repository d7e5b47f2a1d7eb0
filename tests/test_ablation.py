"""``bruce-rl ablation`` at a tiny size: each policy is trained on the model its variant names and
evaluated on the closed-chain test robot with the backlash fixed."""

from __future__ import annotations

import json

import pytest

from bruce_rl.evaluation import ablation
from bruce_rl.smoke import TRAIN_SETTINGS


def test_wilson_interval_by_hand():
    # 8 of 10: centre (0.8 + 1.96^2 / 20) / (1 + 1.96^2 / 10) = 0.7225, half-width 0.2324
    lo, hi = ablation.wilson(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert ablation.wilson(0, 5)[0] == 0.0 and ablation.wilson(5, 5)[1] == 1.0


def test_two_variants_train_on_their_models_and_meet_the_test_robot(tmp_path, monkeypatch):
    from bruce_rl.engines.base import usable_cores
    from bruce_rl.policy import load

    if len(usable_cores()) < 2:
        pytest.skip("the two runs train in parallel, one core each: this machine gives this process one core")
    monkeypatch.setattr(ablation, "TEST_BACKLASH_DEG", (1.0,))   # one test robot: each costs a compile
    said: list[str] = []
    result = ablation.run(tmp_path, variants=("serial", "backlash"), seeds=(0,), stages=("stand",),
                          settings=TRAIN_SETTINGS, minutes=None, episodes=2, seconds=0.1, say=said.append, jobs=2)
    # --jobs 2: each run in its own process, its output in its own log
    assert sum(m.endswith(": trained") for m in said) == 2, said
    for v in ("serial", "backlash"):
        assert "[stand]" in (tmp_path / v / "seed0" / "train.log").read_text()
    serial = load(tmp_path / "serial" / "seed0" / "stand" / "policy")
    closed = load(tmp_path / "backlash" / "seed0" / "stand" / "policy")
    assert serial.meta["env"]["model"]["mechanisms"] == "none" and serial.env_config.randomization.backlash_deg == (0, 0)
    assert closed.meta["env"]["model"]["mechanisms"] == "all" and closed.env_config.randomization.backlash_deg == (0, 1)
    rows = result["runs"]
    assert len(rows) == 2 * 2
    for r in rows:
        if r["where"] == "test":       # every policy meets the same robot: closed loops, fixed backlash
            assert (r["model"], r["four_bar"], r["five_bar"]) == ("all", "loop", "loop"), r
            assert r["backlash_range_deg"] == [r["test_backlash_deg"]] * 2
        else:                          # and its own training model
            assert r["model"] == ("serial" if r["variant"] == "serial" else "all"), r
    assert json.loads((tmp_path / "ablation.json").read_text())["summary"]
    for name in ("ablation.md", "ablation.csv", "ablation.png"):
        assert (tmp_path / name).stat().st_size > 0
    # a second call finds the finished runs and does not train them again
    before = (tmp_path / "serial" / "seed0" / "progress.json").read_text()
    said.clear()
    ablation.train_runs(tmp_path, ("serial",), (0,), ("stand",), TRAIN_SETTINGS, say=said.append)
    assert (tmp_path / "serial" / "seed0" / "progress.json").read_text() == before and "trained" in said[0]
    # and a second ablation over them reuses their evaluation (ablation.json) instead of repeating it
    said.clear()
    again = ablation.run(tmp_path, variants=("serial", "backlash"), seeds=(0,), stages=("stand",),
                         settings=TRAIN_SETTINGS, minutes=None, episodes=2, seconds=0.1, say=said.append)
    assert sum("evaluated before" in m for m in said) == 2
    assert again["runs"] == json.loads(json.dumps(rows))
    # one variant's table does not forget the other's evaluation
    ablation.run(tmp_path, variants=("serial",), seeds=(0,), stages=("stand",), settings=TRAIN_SETTINGS,
                 minutes=None, episodes=2, seconds=0.1, say=lambda _m: None)
    kept = json.loads((tmp_path / "evaluations.json").read_text())
    assert {r["variant"] for r in kept} == {"serial", "backlash"} and len(kept) == len(rows)


def test_a_folder_of_other_stages_and_too_many_jobs_are_refused(tmp_path):
    from bruce_rl.engines.base import usable_cores
    from bruce_rl.files import UserError

    run_dir = tmp_path / "serial" / "seed0"
    run_dir.mkdir(parents=True)
    (run_dir / "progress.json").write_text(json.dumps({"stages": {"stand": {"status": "done"}}}))
    assert ablation.train_runs(tmp_path, ("serial",), (0,), ("stand",), say=lambda _m: None)
    # a stand-only run is not a finished stand,kicks run (nor one a resume would extend)
    with pytest.raises(UserError, match="stages stand, not stand,kicks"):
        ablation.train_runs(tmp_path, ("serial",), (0,), ("stand", "kicks"), say=lambda _m: None)
    n = len(usable_cores())
    assert [c for g in ablation.core_groups(n) for c in g] == usable_cores()
    with pytest.raises(UserError, match=f"may use {n} core"):
        ablation.run(tmp_path / "new", variants=("serial",), seeds=(0,), stages=("stand",), jobs=n + 1)
    assert not (tmp_path / "new").exists()
    if n >= 2:       # a run that fails in its worker is named, with its log
        for v in ("closed", "poly"):
            (tmp_path / v).write_text("a file where the variant's folder should be")
        with pytest.raises(UserError, match=r"training .*seed0 failed"):
            ablation.train_runs(tmp_path, ("closed", "poly"), (0,), ("stand",), say=lambda _m: None, jobs=2)


def test_the_evaluations_kicks_follow_kick_scale():
    """``survival(kick_scale=...)``: kicks of 2 m/s every 5 steps topple the standing robot within
    0.6 s at scale 1 and do nothing at scale 0 (the zero action stands 0.6 s without them)."""
    import dataclasses

    from bruce_rl.env.config import stage
    from bruce_rl.env.locomotion import LocomotionEnv
    from bruce_rl.training.survival import survival

    cfg = stage("kicks")
    hard = dataclasses.replace(cfg.disturbances, kick_interval_steps=5, kick_speed_mps=(2.0, 2.0), small_kicks=False)
    env = LocomotionEnv.from_config(dataclasses.replace(cfg, disturbances=hard, episode_steps=30))
    assert survival(env, None, episodes=2, kick_scale=1.0)["survival"] == 0.0
    assert survival(env, None, episodes=2, kick_scale=0.0)["survival"] == 1.0
