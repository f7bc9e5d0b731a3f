"""``kalpose smooth --jobs N`` and ``--engine ray`` (train/smooth_engine.py): the same files as one job.

Every test runs the real command (:func:`train.cli.main`) on a few of the repository's PointRCNN
files with the world-frame ``rts-cv-tuned`` (ego poses from the repository's KITTI data) and
compares the written files byte for byte with the default single-process run. The option checks
(``--ray-address`` without ``--engine ray``, Ray not installed) are refused before any work.
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import pytest

from kalpose_env.paths import data_path
from train.cli import main
from train.smooth_engine import RAY_MISSING, engine_choice, plan_tasks

#: Three small PointRCNN sequences (296, 715 and 918 lines): a pool of two has work for both.
SEQUENCES = ("17", "3", "6")


def _smooth(out: Path, *extra: str, agent: str = "rts-cv-tuned") -> int:
    return main(
        [
            "smooth",
            "--detections",
            str(data_path("detections", "pointrcnn")),
            "--agent",
            agent,
            "--scenario",
            "kitti-pointrcnn",
            "--ego-poses",
            str(data_path("kitti_tracking", "ego_poses")),
            "--sequences",
            *SEQUENCES,
            "--out",
            str(out),
            "-q",
            *extra,
        ]
    )


def _files(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.glob("*.txt"))}


@pytest.fixture(scope="module")
def one_job(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """The files of the default run (one process, smooth_directory)."""
    out = tmp_path_factory.mktemp("one-job")
    assert _smooth(out) == 0
    files = _files(out)
    assert sorted(files) == ["0003.txt", "0006.txt", "0017.txt"]
    src = data_path("detections", "pointrcnn")
    assert all(files[n] != (src / n).read_bytes() for n in files), "the agent changed every file"
    return files


def test_two_jobs_write_the_same_bytes_as_one(
    one_job: dict[str, bytes], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Three batches of one file each (``--group-mb 0.02``: every file is larger) spread over two
    workers: the same bytes as the default run, which smooths the three files as one batch (a
    track's estimate depends on its batch only by rounding far below the files' precision:
    tests/train/test_track_estimates.py)."""
    capsys.readouterr()
    assert _smooth(tmp_path, "--jobs", "2", "--group-mb", "0.02") == 0
    assert _files(tmp_path) == one_job
    summary = capsys.readouterr().out
    assert "in 3 files" in summary and "wrote 3 files" in summary


@pytest.mark.slow
def test_ray_engine_writes_the_same_bytes_as_one_job(one_job: dict[str, bytes], tmp_path: Path) -> None:
    """A local Ray cluster started in this process (two CPUs), two actors over the files after the
    driver's warm-up (slow: starting Ray and its actors takes 20-60 s on a shared 2-core machine)."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        assert _smooth(tmp_path, "--engine", "ray", "--jobs", "2", "--group-mb", "0.02") == 0
    finally:
        ray.shutdown()
    assert _files(tmp_path) == one_job


def test_ray_address_needs_the_ray_engine(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _smooth(tmp_path, "--ray-address", "auto") == 2
    err = capsys.readouterr().err
    assert "--ray-address auto needs --engine ray" in err
    assert not list(tmp_path.glob("*.txt")), "refused before any file is written"


def test_engine_choices_and_a_missing_ray(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--engine`` takes local or ray; without Ray installed, ray is refused at parse time with the
    extra to install (the find_spec check imports nothing)."""
    assert engine_choice("local") == "local"
    with pytest.raises(argparse.ArgumentTypeError, match="invalid choice: 'spark'"):
        engine_choice("spark")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if n == "ray" else real(n, *a))
    with pytest.raises(argparse.ArgumentTypeError) as info:
        engine_choice("ray")
    assert "pip install 'kalpose[ray]'" in str(info.value) and str(info.value) == RAY_MISSING
    capsys.readouterr()
    assert _smooth(tmp_path, "--engine", "ray") == 2  # argparse refuses the option
    err = capsys.readouterr().err
    assert err.count("error:") == 1 and f"--engine: {RAY_MISSING}" in err


def test_plan_checks_the_directories_before_any_work(tmp_path: Path) -> None:
    det = data_path("detections", "pointrcnn")
    with pytest.raises(ValueError, match="--out must differ from --detections"):
        plan_tasks(det, det)
    with pytest.raises(FileNotFoundError, match="no result file for sequence"):
        plan_tasks(det, tmp_path, [1])
    with pytest.raises(ValueError, match="needs the ego poses"):
        plan_tasks(det, tmp_path, [3], world=True)
    with pytest.raises(FileNotFoundError, match="ego-pose file not found for sequence 0003"):
        plan_tasks(det, tmp_path, [3], world=True, ego_poses=tmp_path)
    tasks = plan_tasks(det, tmp_path, [6, 3], world=True, ego_poses=data_path("kitti_tracking", "ego_poses"))
    assert [t.sequence for t in tasks] == [3, 6] and all(t.size > 0 for t in tasks)
    assert tasks[0].out == str(tmp_path / "0003.txt")
