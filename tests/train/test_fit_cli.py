"""``kalpose fit`` and the self-calibrating ``kalpose smooth`` (issue #24 items 1-2): no labels read.

* ``kalpose fit --detections DIR --out RUN`` writes a self-fit that ``read_fit`` reads back, and
  refuses to replace one without ``--overwrite``;
* ``kalpose smooth`` with no ``--agent`` / ``--scenario`` fits itself on the input files first (one
  progress line) and, on the held-out PointRCNN files, does not lose AP_3D against the raw files
  (it used to lose 13.6 points with the README's command, the kitti-mono fit);
* ``--fit RUN`` reuses a stored fit and warns, naming the mismatch, on another detector's files;
* options without effect in the self-fit mode are refused.
"""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from agents.selffit import read_fit
from kalpose_env.kitti_ap import evaluate_kitti_ap
from kalpose_env.paths import data_path, kitti_root
from train.cli import main

POINTRCNN = data_path("detections", "pointrcnn")
LIFTED = data_path("detections", "lifted2d_rrc")
HELDOUT = ["5", "7", "10", "19"]


def _ap3d_moderate(d: Path, seqs: list[int]) -> float:
    return float(evaluate_kitti_ap(kitti_root(), d, seqs).to_dict()["R40"]["3d@0.7"][1])


@pytest.fixture(scope="module")
def fit_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run = tmp_path_factory.mktemp("fit") / "run"
    assert main(["fit", "--detections", str(POINTRCNN), "--sequences", *HELDOUT, "--out", str(run)]) == 0
    return run


def test_fit_writes_a_readable_fit_and_refuses_to_replace_it(
    fit_run: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fit = read_fit(fit_run)
    assert fit.fingerprint["n_tracks"] > 100
    assert fit.info["link"] == "lidar"  # chosen from the files' depth jitter
    assert fit.raw_axes[1], "the height axis fits rho at its cap: not identified, kept raw"
    assert not all(fit.raw_axes)
    assert (fit_run / "kf_tuned.json").is_file()
    rc = main(["fit", "--detections", str(POINTRCNN), "--sequences", "5", "--out", str(fit_run)])
    assert rc == 2 and "--overwrite" in capsys.readouterr().err


def test_smooth_without_options_fits_itself_and_does_not_lose_ap(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = tmp_path / "smoothed"
    with caplog.at_level(logging.INFO):
        assert (
            main(["smooth", "--detections", str(POINTRCNN), "--sequences", *HELDOUT, "--out", str(out)]) == 0
        )
    text = caplog.text
    assert "fitting the noise of these files first" in text and "self-fit on" in text
    seqs = [int(s) for s in HELDOUT]
    raw, smoothed = _ap3d_moderate(POINTRCNN, seqs), _ap3d_moderate(out, seqs)
    assert smoothed >= raw, (raw, smoothed)


def test_smooth_with_a_stored_fit_warns_on_another_detector(
    fit_run: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING):
        rc = main(
            ["smooth", "--detections", str(LIFTED), "--sequences", "5", "7", "--fit", str(fit_run),
             "--out", str(tmp_path / "o")]
        )  # fmt: skip
    assert rc == 0
    warned = [
        r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING and "--fit" in r.getMessage()
    ]
    assert warned, "the camera detector's files must not pass as the LiDAR fit's"


def test_smooth_own_files_with_the_stored_fit_are_silent(
    fit_run: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING):
        rc = main(
            ["smooth", "--detections", str(POINTRCNN), "--sequences", "5", "10", "--fit", str(fit_run),
             "--out", str(tmp_path / "o")]
        )  # fmt: skip
    assert rc == 0
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING and "--fit" in r.getMessage()]


@pytest.mark.parametrize(
    ("extra", "named"),
    [
        (["--jobs", "2"], "--jobs"),
        (["--ego-poses", "data"], "--ego-poses"),
        (["--agent", "rts-cv-tuned", "--fit", "RUN"], "--fit"),
    ],
)
def test_options_without_effect_are_refused(
    extra: list[str], named: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["smooth", "--detections", str(POINTRCNN), "--out", str(tmp_path / "o"), *extra])
    assert rc == 2
    assert named in capsys.readouterr().err
