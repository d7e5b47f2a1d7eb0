"""The ``bruce-rl model`` commands, run in-process."""

from __future__ import annotations

import json

import mujoco
import pytest

from bruce_rl.cli.main import main


def test_export_writes_a_loadable_mjcf(tmp_path, capsys):
    out = tmp_path / "bruce.xml"
    assert main(["model", "export", "--mechanisms", "all", "--four-bar", "poly", "--backlash-deg", "0.5",
                 "--terrain", "rough", "-o", str(out)]) == 0
    m = mujoco.MjModel.from_xml_path(str(out))
    assert m.nu == 16 and m.nhfield == 1
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("argv,needle", [
    (["--mechanisms", "hip"], "unknown mechanism"),
    (["--backlash-deg", "lots"], "--backlash-deg"),
    (["--backlash-deg", "-2"], "backlash"),
])
def test_bad_input_is_refused_and_writes_nothing(tmp_path, capsys, argv, needle):
    out = tmp_path / "bruce.xml"
    assert main(["model", "export", *argv, "-o", str(out)]) == 2
    assert needle in capsys.readouterr().err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_export_into_a_missing_folder_is_refused(tmp_path, capsys):
    assert main(["model", "export", "-o", str(tmp_path / "nope" / "b.xml")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_info_json_lists_every_mechanism_instance(capsys):
    assert main(["model", "info", "--json", "--backlash-deg", "0.5"]) == 0
    info = json.loads(capsys.readouterr().out)
    kinds = sorted((mi["kind"], mi["side"]) for mi in info["mechanisms"])
    assert kinds == sorted((k, s) for k in ("differential", "five_bar", "four_bar") for s in "rl")
    five = next(mi for mi in info["mechanisms"] if mi["kind"] == "five_bar")
    assert five["equalities"] == ["five_bar_r"] or five["equalities"] == ["five_bar_l"]
    assert five["deadband_unit"] == "m" and five["deadband"] > 0
    assert five["parameters"]["l3_coupler_m"] == pytest.approx(0.1695)
    assert len(info["actuators"]) == 16


def test_info_of_the_serial_model(capsys):
    assert main(["model", "info", "--json", "--mechanisms", "none"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["variant"] == "serial"
    assert all(not mi["closed"] and not mi["equalities"] for mi in info["mechanisms"])
