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


def test_debug_prints_both_branches_and_cob(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "w.png"
    rc = main(
        ["debug", "--scenario", "linear-gaussian", "--window", "3", "--agent", "kf-cv", "--plot", str(png)]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "forward branch" in out and "backward branch" in out and "COB kept the" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["debug", "--scenario", "linear-gaussian", "--window", "999999", "--agent", "raw"]) == 2


def test_debug_choice_follows_empirical_rule() -> None:
    import io

    from rich.console import Console

    from kalpose_env.cob import end_depths
    from kalpose_env.windows import build_windows
    from train.debug import debug_window

    ds = build_windows("kitti", "mono", split="subval")
    for i in (0, 500, 2000):
        res = debug_window(ds, i, "kf-cv", console=Console(file=io.StringIO()), scenario="kitti-mono")
        z0, z1 = end_depths(ds.meas[i : i + 1], ds.detected[i : i + 1])
        assert res["choice"] == float(z1[0] < z0[0])
