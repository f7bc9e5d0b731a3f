"""``kalpose compare``: JSON schema, same windows for every agent, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kalpose_env.metrics import DEPTH_BINS, METRIC_KEYS, OCCLUSION_LEVELS
from train.cli import main


def test_compare_writes_schema(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r.json"
    rc = main(
        ["compare", "--scenario", "linear-gaussian", "--agents", "raw", "--windows", "50", "--json", str(out)]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| raw |" in printed and "ARED %" in printed
    res = json.loads(out.read_text())
    assert set(res) == {"scenario", "protocol", "split", "n_windows", "agents"}
    assert res["scenario"] == "linear-gaussian" and res["n_windows"] == 50
    raw = res["agents"]["raw"]
    for key in METRIC_KEYS:
        assert key in raw
    assert raw["n_frames"] == 50 * 20
    assert set(raw["by_depth"]) == set(DEPTH_BINS)
    assert set(raw["by_occlusion"]) == set(OCCLUSION_LEVELS)
    for key in METRIC_KEYS:
        assert key in raw["by_depth"]["0-40m"]


def test_compare_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", "--scenario", "nope"]) == 2
    assert "valid: synthetic-mono" in capsys.readouterr().err.replace("\n", " ")
    assert main(["compare", "--scenario", "linear-gaussian", "--agents", "raw,zzz"]) == 2
    assert "valid agents" in capsys.readouterr().err
    assert main(["compare", "--scenario", "kitti-file", "--agents", "raw"]) == 2
    assert "--detections" in capsys.readouterr().err
    assert main(["compare", "--scenario", "linear-gaussian", "--protocol", "x"]) == 2
