"""Inputs that do not belong together are caught (issue #29 item 2): detection files of the wrong
sequences, ego poses of another sequence.

Before: detection files for the wrong sequences (0001 and 0004 swapped) gave ARED 10.97 % instead
of 3.77 % at an association recall of 0.075 that only ``-v`` showed, and training read the same
association; ego poses with more lines than the sequence has frames were taken as they came."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from kalpose_env.kitti import (
    RECALL_MIN_FRAMES,
    FileDetector,
    KittiFormatError,
    load_kitti_tracks,
    seqmap_frame_counts,
)
from kalpose_env.paths import data_path
from kalpose_env.windows import build_windows

POINTRCNN = data_path("detections", "pointrcnn")
LIFTED = data_path("detections", "lifted2d_rrc")


def _windows(det: Path, sequences: list[int], **kw: object):  # type: ignore[no-untyped-def]
    return build_windows("kitti", "file", 20, 1, "all", 0, sequences=sequences, detections=str(det), **kw)


def test_swapped_detection_files_are_refused_with_the_recall(tmp_path: Path) -> None:
    """0005's labels read 0000's detections (154 frames fit in 0005's 297): recall 0.04, refused
    with the recall, the count and the likely cause; 0003 is right and named nowhere."""
    shutil.copy(POINTRCNN / "0000.txt", tmp_path / "0005.txt")
    shutil.copy(POINTRCNN / "0003.txt", tmp_path / "0003.txt")
    with pytest.raises(ValueError, match=r"0005\.txt: recall 0\.0\d\d \(\d+ of 1275 car frames\)") as err:
        _windows(tmp_path, [3, 5])
    assert "swapped or renamed" in str(err.value) and "0003.txt" not in str(err.value)
    # a detector that weak on purpose: lower the threshold, and it is read
    ds = _windows(tmp_path, [3, 5], detector_kwargs={"min_recall": 0.0})
    assert "recall" in ds.notes["association"]
    with pytest.raises(ValueError, match="min_recall"):
        FileDetector(tmp_path, min_recall=1.5)


def test_a_longer_sequence_file_is_refused_by_its_frames(tmp_path: Path) -> None:
    """0000 (154 frames) given 0005's file: detections in frames 154-296 cannot be 0000's."""
    shutil.copy(POINTRCNN / "0005.txt", tmp_path / "0000.txt")
    with pytest.raises(
        ValueError, match=r"0000\.txt: a detection in frame 296, but sequence 0000 has 154 frames"
    ):
        _windows(tmp_path, [0])


@pytest.mark.parametrize("detections", [POINTRCNN, LIFTED])
def test_every_real_detector_sequence_passes(detections: Path) -> None:
    """No false alarm: every shipped sequence of both real detectors (per-sequence recall 0.48-0.97)
    is read."""
    seqs = sorted(int(p.stem) for p in detections.glob("[0-9][0-9][0-9][0-9].txt"))
    ds = _windows(detections, seqs)
    assert ds.n_windows > 1000
    assert RECALL_MIN_FRAMES == 100


def _root(tmp_path: Path, seq: int, poses_of: int, seqmap: bool) -> Path:
    kitti = data_path("kitti_tracking")
    root = tmp_path / "root"
    (root / "label_02").mkdir(parents=True)
    (root / "ego_poses").mkdir()
    shutil.copy(kitti / "label_02" / f"{seq:04d}.txt", root / "label_02" / f"{seq:04d}.txt")
    shutil.copy(kitti / "ego_poses" / f"{poses_of:04d}.txt", root / "ego_poses" / f"{seq:04d}.txt")
    if seqmap:
        (root / "splits").mkdir()
        shutil.copy(kitti / "splits" / "training.seqmap", root / "splits" / "training.seqmap")
    return root


def test_ego_poses_of_another_sequence_are_refused(tmp_path: Path) -> None:
    """0000 (154 frames) with 0001's 447 ego poses: every world-frame estimate would move."""
    root = _root(tmp_path, 0, 1, seqmap=True)
    assert seqmap_frame_counts(root)[0] == 154
    with pytest.raises(KittiFormatError, match=r"447 poses, but sequence 0000 has 154 frames"):
        load_kitti_tracks(root, [0])
    # shorter than the labels: refused with or without a seqmap
    short = _root(tmp_path / "b", 1, 0, seqmap=False)
    with pytest.raises(KittiFormatError, match=r"154 poses, but .*labels frame \d+"):
        load_kitti_tracks(short, [1])
    # the right poses load
    assert load_kitti_tracks(_root(tmp_path / "c", 0, 0, seqmap=True), [0])
