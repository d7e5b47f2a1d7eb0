"""A flag that does not apply is refused with a message naming it (exit 2, nothing written), and
``play --stage`` changes the disturbances only: a trained policy keeps its own observation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bruce_rl.cli.main import main

WALK_REFERENCE = Path(__file__).resolve().parents[1] / "policies" / "walk_reference"   # observes the gait reference


@pytest.mark.parametrize("argv,needles", [
    (["play", "--controller", "mpc", "--policy", "policies/walk"], ["--policy"]),
    (["play", "--controller", "mpc", "--stage", "kicks", "--seed", "3"], ["--stage", "--seed"]),
    (["play", "--controller", "mpc", "--engine", "mjx"], ["--engine"]),
    (["play", "--vx", "0.2"], ["--vx"]),
    (["eval", "--controller", "mpc", "--policy", "policies/walk"], ["--policy"]),
    (["eval", "--controller", "mpc", "--engine-gap", "mjx"], ["--engine-gap"]),
    (["eval", "--controller", "mpc", "--engine", "mjx"], ["--engine"]),
    (["eval", "--state", "estimated"], ["--state"]),
    (["eval", "--controller", "sampling", "--state", "true", "--policy", "policies/walk"], ["--state", "--policy"]),
    (["eval", "--population", "8"], ["--population"]),
    (["eval", "--controller", "mpc", "--population", "8"], ["--population"]),
    (["eval", "--controller", "mpc", "--push-stepping"], ["--push-stepping"]),
    (["eval", "--controller", "sampling", "--push-stepping"], ["--push-stepping"]),
])
def test_flags_that_do_not_apply_are_refused_by_name(tmp_path, monkeypatch, capsys, argv, needles):
    monkeypatch.chdir(tmp_path)
    assert main([*argv, "--seconds", "0.1"] if argv[0] == "play" else [*argv, "--out", "e"]) == 2
    err = capsys.readouterr().err
    assert all(n in err for n in needles) and "not apply" in err, err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv,needles", [
    (["mpc", "--hz", "2.0"], ["--hz"]),
    (["mpc", "--record-reference", "g.json", "--json", "r.json", "--stand", "--max-vx", "0.2", "--ramp", "0.1"],
     ["--json", "--stand", "--max-vx", "--ramp"]),
    (["mpc", "--stand", "--vx", "0.1", "--yaw-rate", "0.2"], ["--vx", "--yaw-rate"]),
    (["bench", "sim", "--engine", "mjx", "--threads", "2"], ["--threads"]),
])
def test_flags_of_another_mode_are_refused_by_name(tmp_path, monkeypatch, capsys, argv, needles):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert all(n in err for n in needles) and "not apply" in err, err
    assert list(tmp_path.iterdir()) == []


def test_only_user_errors_exit_2_a_crash_keeps_its_traceback(monkeypatch):
    """A bug (any exception but UserError) is not dressed up as an input error."""
    import bruce_rl.model as model

    def broken(*_a, **_k):
        raise ValueError("a bug deep in the builder")

    monkeypatch.setattr(model, "build", broken)
    with pytest.raises(ValueError, match="a bug deep"):
        main(["model", "info"])


def test_play_stage_keeps_the_policys_observation_and_commands():
    from bruce_rl.config_io import from_dict
    from bruce_rl.env.config import EnvConfig, stage
    from bruce_rl.policy.play import with_stage_disturbances

    own = from_dict(EnvConfig, json.loads((WALK_REFERENCE / "policy.json").read_text())["env"])
    assert own.gyro == "xyz" and own.gait_clock and own.gait_reference     # what the reference-based walking policy observes
    for name in ("stand", "kicks", "terrain"):
        played = with_stage_disturbances(own, name)
        other = stage(name)
        assert (played.disturbances.kicks, played.disturbances.small_kicks) == (
            other.disturbances.kicks, other.disturbances.small_kicks)
        assert played.terrain == other.terrain
        assert (played.gyro, played.gait_clock, played.gait_reference, played.history) == (
            own.gyro, own.gait_clock, own.gait_reference, own.history)
        assert played.commands == own.commands and played.reward_scales == own.reward_scales


def test_the_sampling_oracle_refuses_commanded_scenarios(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["eval", "--controller", "sampling", "--only", "push,walking", "--out", "e"]) == 2
    err = capsys.readouterr().err
    assert "walking" in err and "--only push,envelope,one_leg" in err, err
    assert not Path("e/results.json").exists()
