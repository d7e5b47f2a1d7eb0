"""write_plots renders the three mechanism figures (four-bar, five-bar, differential) as PNGs."""

from __future__ import annotations

import pytest

from bruce_rl.model.builder import build
from bruce_rl.model.mechanism_plots import write_plots

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
NAMES = ("four_bar.png", "five_bar.png", "differential.png")


@pytest.fixture(scope="module")
def kinematics():
    return build().kinematics


def test_write_plots_writes_three_pngs(kinematics, tmp_path):
    out = tmp_path / "plots" / "nested"  # missing parents are created
    paths = write_plots(kinematics, out)
    assert [p.name for p in paths] == list(NAMES)
    for path in paths:
        assert path.parent == out
        assert path.is_file(), path
        assert path.stat().st_size > 10_000, (path, path.stat().st_size)
        with open(path, "rb") as f:
            assert f.read(8) == PNG_SIGNATURE, path


def test_write_plots_rejects_a_regular_file(kinematics, tmp_path):
    target = tmp_path / "not_a_dir.png"
    target.write_bytes(b"x")
    with pytest.raises(ValueError, match="not a directory"):
        write_plots(kinematics, target)
    assert target.read_bytes() == b"x"
