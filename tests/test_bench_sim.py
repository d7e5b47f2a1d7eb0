"""The simulation benchmark's protocol on a tiny run (its speed is not tested: benchmarks print numbers)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bruce_rl.benchmarks import sim
from bruce_rl.cli.main import main


def test_every_variant_gets_the_same_actions():
    models = {v: sim.variant_model(v) for v in sim.PAPER_VARIANTS}
    # Targets = each model's own standing pose (the open chains' ideal maps shift the ankle motor's
    # by < 0.01 rad) plus one and the same perturbation sequence.
    perturbation = {v: sim.protocol_actions(m, 40, 10, 3, seed=0) - m.key_ctrl[m.key("home").id]
                    for v, m in models.items()}
    first = perturbation["serial"]
    assert first.shape == (4, 3, 16)
    for v, p in perturbation.items():
        np.testing.assert_allclose(p, first, atol=1e-12, err_msg=v)
    assert 0.05 < np.std(first) < 0.2
    homes = np.array([m.key_ctrl[m.key("home").id] for m in models.values()])
    assert np.ptp(homes, axis=0).max() < 0.01


def _check_rows(result, variants, compiled):
    assert [r["variant"] for r in result["rows"]] == list(variants)
    for r in result["rows"]:
        us, sps = r["us_per_step"], r["steps_per_s"]
        assert us["median"] > 0
        # one wall time per round gives both: the fastest round is the lowest time per step
        assert us["min"] * sps["max"] == pytest.approx(1e6) and us["max"] * sps["min"] == pytest.approx(1e6)
        assert r["unstable"] == 0
        assert (r["compile_s"] is not None and r["compile_s"] > 0) == compiled
        assert "time_change_pct" in r
    first = result["rows"][0]["us_per_step"]["median"]       # changes are relative to the first (serial) row
    for r in result["rows"][1:]:
        assert r["time_change_pct"] == pytest.approx(100.0 * (r["us_per_step"]["median"] / first - 1.0))
    assert result["machine"]["mujoco"]


def test_tiny_mujoco_c_run(tmp_path):
    xml = tmp_path / "other.xml"
    assert main(["model", "export", "--mechanisms", "five_bar", "-o", str(xml)]) == 0
    cfg = sim.SimBenchConfig(engine="mujoco", envs=4, steps=20, hold=10, variants=("serial", "all"), repeats=2,
                             model_xml=(str(xml),))
    result = sim.run(cfg, progress=lambda _: None)
    _check_rows(result, ("serial", "all", "other.xml"), compiled=False)
    table = sim.markdown(result)
    assert "Time/step" in table and "other.xml" in table


def test_tiny_mjx_run_reports_jit_time():
    # the differential (a tendon, no loop joints) compiles in MJX in a fraction of the all-closed model's time
    cfg = sim.SimBenchConfig(engine="mjx", envs=2, steps=4, hold=2, variants=("serial", "differential"), repeats=1)
    result = sim.run(cfg, progress=lambda _: None)
    _check_rows(result, ("serial", "differential"), compiled=True)
    assert "compile_change_pct" in result["rows"][1]
    assert "JIT time" in sim.markdown(result)


def test_cli_writes_json_and_markdown(tmp_path):
    out_json, out_md = tmp_path / "b.json", tmp_path / "b.md"
    assert main(["bench", "sim", "--envs", "2", "--steps", "10", "--variants", "serial,differential", "--repeats", "1",
                 "--json", str(out_json), "--markdown", str(out_md)]) == 0
    data = json.loads(out_json.read_text())
    assert data["engine"] == "mujoco" and len(data["rows"]) == 2
    assert "differential" in out_md.read_text()


@pytest.mark.parametrize("kwargs,needle", [
    (dict(engine="bullet"), "--engine"),
    (dict(steps=15, hold=10), "multiple"),
    (dict(variants=("serial", "hip")), "unknown variant"),
    (dict(model_xml=("/nonexistent.xml",)), "no such file"),
])
def test_bad_configs_are_refused(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        sim.SimBenchConfig(**kwargs)
