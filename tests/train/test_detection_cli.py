"""``kalpose detect``, ``kalpose smooth`` and ``kalpose ap`` from the command line: files written,
numbers printed, and clear errors with a non-zero exit for detections-directory mistakes."""

from __future__ import annotations

from pathlib import Path

import pytest

from kalpose_env.paths import data_path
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


def test_detect_smooth_ap_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from kalpose_env.kitti_ap import evaluate_kitti_ap
    from kalpose_env.paths import kitti_root

    det, sm = tmp_path / "det", tmp_path / "sm"
    assert main(["detect", "--out", str(det), "--sequences", "4", "18"]) == 0
    rc = main(["smooth", "--detections", str(det), "--agent", "rts-cv-tuned", "--out", str(sm)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "smoothed" in out and f"wrote 2 files to {sm}" in out
    assert sorted(p.name for p in sm.iterdir()) == ["0004.txt", "0018.txt"]
    js = tmp_path / "ap.json"
    assert main(["ap", "--detections", str(sm), "--sequences", "4", "18", "--json", str(js)]) == 0
    printed = capsys.readouterr().out
    assert "AP_3D @0.7" in printed and "R40 M" in printed
    got = json.loads(js.read_text())
    ref = evaluate_kitti_ap(kitti_root(), sm, [4, 18]).to_dict()
    assert got == ref
    raw = evaluate_kitti_ap(kitti_root(), det, [4, 18]).to_dict()
    assert got["R40"]["3d@0.7"][1] > raw["R40"]["3d@0.7"][1]  # smoothing helps mono AP_3D


def test_detection_directory_mistakes(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    out = str(tmp_path / "o")
    assert main(["smooth", "--detections", str(empty), "--agent", "raw", "--out", out]) == 2
    assert "no KITTI tracking result files" in capsys.readouterr().err
    assert main(["smooth", "--detections", str(tmp_path / "nope"), "--agent", "raw", "--out", out]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["ap", "--detections", str(empty)]) == 2
    assert "no sequence has both" in capsys.readouterr().err
    pointrcnn = data_path("detections", "pointrcnn")
    args = ["--detections", str(pointrcnn), "--sequences", "1"]
    assert main(["smooth", *args, "--agent", "raw", "--out", out]) == 2
    assert "sequence(s) 0001" in capsys.readouterr().err.replace("\n", "")
    assert main(["ap", *args]) == 2
    assert "detection file not found for sequence 1" in capsys.readouterr().err.replace("\n", "")
    assert main(["smooth", "--detections", str(pointrcnn), "--agent", "raw", "--out", str(pointrcnn)]) == 2
    assert "must differ" in capsys.readouterr().err
    assert (
        main(
            ["smooth", "--detections", str(pointrcnn), "--agent", "rts-cv", "--frame", "world", "--out", out]
        )
        == 2
    )
    assert "--ego-poses" in capsys.readouterr().err.replace("\n", "")
    (empty / "0004.txt").write_text("\n")
    assert main(["smooth", "--detections", str(empty), "--agent", "raw", "--out", out]) == 0
    assert "0004.txt" in capsys.readouterr().out
    assert main(["ap", "--detections", str(empty), "--sequences", "4"]) == 0
    assert "warning:" in (err := capsys.readouterr().err) and "0004.txt holds no Car detections" in err
