"""``kalpose detect``, ``kalpose smooth`` and ``kalpose ap`` from the command line: files written,
numbers printed, and clear errors with a non-zero exit for detections-directory mistakes."""

from __future__ import annotations

from pathlib import Path

import pytest

from kalpose_env.simulated_detections import write_mono_detections
from train.cli import main


def test_detect_writes_the_simulated_files(
    kitti_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "det"
    assert main(["detect", "--out", str(out), "--sequences", "4", "12", "--seed", "2"]) == 0
    assert "wrote 2 result files" in capsys.readouterr().out
    ref = write_mono_detections(tmp_path / "ref", kitti_root, [4, 12], seed=2)
    assert [p.read_bytes() for p in ref] == [(out / p.name).read_bytes() for p in ref]
