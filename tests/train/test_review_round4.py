"""Bad inputs of a fourth review (issue #29): each was accepted silently, hung, or was refused with a
message that blamed something else; now refused before any work, naming the file and line, the
option or the keyword."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from agents import make_agent
from kalpose_env.detection_files import read_result_file
from kalpose_env.paths import data_path
from kalpose_env.windows import build_windows
from train.cli import main

POINTRCNN = data_path("detections", "pointrcnn")


def _mutated(tmp_path: Path, edit: str) -> Path:
    """A folder with PointRCNN 0006 changed by ``edit``."""
    d = tmp_path / "dets"
    d.mkdir()
    lines = (POINTRCNN / "0006.txt").read_text().splitlines(keepends=True)
    if edit == "duplicate":
        lines.insert(10, lines[9])
    elif edit == "track-id":
        f = lines[3].split(" ")
        f[1] = "2.5"
        lines[3] = " ".join(f)
    text = "".join(lines)
    if edit == "utf16":
        (d / "0006.txt").write_bytes(text.encode("utf-16"))
    else:
        (d / "0006.txt").write_text(text)
    return d


@pytest.mark.parametrize(
    ("edit", "words"),
    [
        ("duplicate", "0006.txt:11: repeats line 10 exactly"),
        ("utf16", "holds NUL bytes (UTF-16"),
        ("track-id", "0006.txt:4: track id must be an integer"),
    ],
)
def test_a_broken_result_file_is_refused_naming_the_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], edit: str, words: str
) -> None:
    """A duplicated line changed other cars' estimates; a UTF-16 file was smoothed as empty (or blamed
    a phantom line); a fractional track id was truncated."""
    d = _mutated(tmp_path, edit)
    argv = ["smooth", "--detections", str(d), "--agent", "rts-cv-tuned", "--scenario", "kitti-pointrcnn"]
    assert main([*argv, "--frame", "camera", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1, err
    assert main(["ap", "--detections", str(d), "--sequences", "6"]) == 2
    assert words in capsys.readouterr().err


def test_smooth_refuses_the_toy_models_fits_and_checks_out_first(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    d = tmp_path / "dets"
    d.mkdir()
    shutil.copy(POINTRCNN / "0006.txt", d / "0006.txt")
    base = ["smooth", "--detections", str(d), "--agent", "rts-cv-tuned"]
    assert main([*base, "--scenario", "linear-gaussian", "--out", str(tmp_path / "o")]) == 2
    assert "--scenario linear-gaussian has fits and weights of the linear-gaussian" in capsys.readouterr().err
    caplog.clear()
    with caplog.at_level("INFO"):  # --out equal to --detections: refused before the files are read
        assert main([*base, "--scenario", "kitti-mono", "--out", str(d)]) == 2
    assert "--out must differ from --detections" in capsys.readouterr().err
    assert "look like" not in caplog.text and "--link auto" not in caplog.text


def test_linear_gaussian_windows_refuse_an_idle_stride_and_a_runaway_size(
    capsys: pytest.CaptureFixture[str],
) -> None:
    """--stride did nothing on one-window tracks; --window 100000 drew 2e8 frames for minutes."""
    with pytest.raises(ValueError, match="stride has no effect on the linear-gaussian source"):
        build_windows("linear-gaussian", split="subval", stride=7)
    assert build_windows("linear-gaussian", split="subval", stride=7, track_length=40).n_windows > 0
    with pytest.raises(ValueError, match="would draw n_tracks × track_length"):
        build_windows("linear-gaussian", split="subval", window=100_000)
    assert main(["windows", "--source", "linear-gaussian", "--window", "100000"]) == 2
    assert "would draw" in capsys.readouterr().err


def test_predict_names_a_bad_direction_and_a_missing_window_mask() -> None:
    agent = make_agent("deepkalpose", scenario="linear-gaussian")
    obs = {
        "measurement": np.zeros(4, np.float32),
        "detected": np.ones(1, np.float32),
        "window": np.zeros((20, 4), np.float32),
        "window_mask": np.zeros(20, np.float32),
        "step": np.zeros(1, np.float32),
        "direction": np.array([0.5], np.float32),
    }
    with pytest.raises(ValueError, match=r"direction must be 0 \(forward\) or 1 \(backward\), got 0.5"):
        agent.predict(obs)
    del obs["window_mask"]
    obs["direction"] = np.zeros(1, np.float32)
    with pytest.raises(ValueError, match="no 'window_mask' entry"):
        agent.predict(obs)


def test_ap_warns_about_a_file_without_cars_and_names_a_ground_truth_without_labels(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A file of only Pedestrian rows was scored as AP 0 without a word; a --gt folder without
    label_02 was said to hold object-format files."""
    d = tmp_path / "dets"
    d.mkdir()
    text = (POINTRCNN / "0006.txt").read_text().replace(" Car ", " Pedestrian ")
    (d / "0006.txt").write_text(text)
    assert main(["ap", "--detections", str(d), "--sequences", "6"]) == 0
    assert "0006.txt holds no Car detections" in capsys.readouterr().err
    empty = tmp_path / "gt"
    (empty / "splits").mkdir(parents=True)
    shutil.copy(POINTRCNN / "0006.txt", d / "0006.txt")
    assert main(["ap", "--detections", str(d), "--gt", str(empty), "--sequences", "6"]) == 2
    assert "holds no labels: neither a KITTI tracking root" in capsys.readouterr().err


def test_no_grade_warning_without_tracks_and_a_warning_for_yaw_out_of_range(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A whitespace-only file drew a detector-grade warning (nothing to measure); rotation_y of +100
    passed without a word (unchanged rows keep it)."""
    d = tmp_path / "dets"
    d.mkdir()
    (d / "0006.txt").write_text("  \n\n")
    argv = ["smooth", "--detections", str(d), "--agent", "rts-cv-tuned", "--scenario", "kitti-mono"]
    with caplog.at_level("WARNING"):
        assert main([*argv, "--frame", "camera", "--out", str(tmp_path / "o1")]) == 0
    assert "look like" not in caplog.text and "no Car detections" in caplog.text
    rows = []
    for line in (POINTRCNN / "0006.txt").read_text().splitlines(keepends=True):
        f = line.split(" ")
        f[16] = f"{float(f[16]) + 100:.6f}"
        rows.append(" ".join(f))
    (d / "0006.txt").write_text("".join(rows))
    caplog.clear()
    with caplog.at_level("WARNING"):
        assert main([*argv, "--frame", "camera", "--out", str(tmp_path / "o2")]) == 0
    assert "with |rotation_y| > 2 pi (first: line 1" in caplog.text
    caplog.clear()  # the repository's own PointRCNN files overshoot pi a little: no warning
    with caplog.at_level("WARNING"):
        for f in sorted(POINTRCNN.glob("0*.txt")):
            read_result_file(f)
    assert "rotation_y" not in caplog.text


def test_a_stored_fit_of_another_grade_of_detector_is_warned_about(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """``smooth --fit RUN`` with a fit made on LiDAR files, on simulated monocular files: no word
    (the fingerprint's depth bins had too few frames to compare)."""
    lidar = tmp_path / "lidar"
    lidar.mkdir()
    shutil.copy(POINTRCNN / "0008.txt", lidar / "0008.txt")
    assert main(["fit", "--detections", str(lidar), "--out", str(tmp_path / "fit"), "-q"]) == 0
    mono = tmp_path / "mono"
    assert main(["detect", "--out", str(mono), "--sequences", "6", "--track-ids", "-q"]) == 0
    caplog.clear()
    with caplog.at_level("WARNING"):
        argv = ["smooth", "--detections", str(mono), "--fit", str(tmp_path / "fit")]
        assert main([*argv, "--out", str(tmp_path / "o")]) == 0
    assert "it was fitted on files of a LiDAR-grade detector" in caplog.text


def test_shipped_networks_refuse_a_window_they_were_not_trained_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``smooth --agent deepkalpose --window 5`` ran the shipped networks on 5-frame windows without a
    word: their checkpoints predate the recorded T, and every shipped one was trained on T = 20."""
    assert make_agent("deepkalpose", scenario="kitti-mono", frame="camera").trained_window == 20
    d = tmp_path / "dets"
    d.mkdir()
    shutil.copy(POINTRCNN / "0006.txt", d / "0006.txt")
    argv = ["smooth", "--detections", str(d), "--agent", "deepkalpose", "--scenario", "kitti-pointrcnn"]
    assert main([*argv, "--window", "5", "--out", str(tmp_path / "o")]) == 2
    assert "was trained on windows of T = 20 frames, but --window is 5" in capsys.readouterr().err
