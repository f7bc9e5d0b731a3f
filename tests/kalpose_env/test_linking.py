"""Linking detections into tracks without ground truth: file ids, association, gaps."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from kalpose_env.kitti import KittiFormatError, KittiObjects, parse_kitti_file
from kalpose_env.linking import LINK_PRESETS, LinkSettings, associate, link_ids, link_tracks
from kalpose_env.paths import data_root

#: Label sequences whose every Car track piece the association recovers exactly. Over all 21
#: sequences 577 of the 581 pieces are recovered; 4 pieces of sequences 0004, 0014 and 0018 are
#: cut or swapped where cars at the image border sweep across the view while the ego car turns.
RECOVERED = (0, 1, 2, 3, 5, 6, 7, 8, 9, 10, 11, 12, 13, 15, 16, 19, 20)


def _objects(frame: list[int], pose: np.ndarray, track_id: list[int] | None = None) -> KittiObjects:
    n = len(frame)
    return KittiObjects(
        frame=np.asarray(frame, dtype=np.int64),
        track_id=np.asarray(track_id if track_id is not None else [-1] * n, dtype=np.int64),
        truncated=np.zeros(n),
        occluded=np.zeros(n, dtype=np.int64),
        dims=np.ones((n, 3)),
        pose=np.asarray(pose, dtype=np.float64),
        score=np.ones(n),
    )


def _partition(tracks: list) -> set[tuple[int, ...]]:
    return {tuple(int(r) for r in t.rows[t.rows >= 0]) for t in tracks}


def test_shuffled_label_ids_are_recovered(kitti_root: Path) -> None:
    total = 0
    for seq in RECOVERED:
        lab = parse_kitti_file(kitti_root / "label_02" / f"{seq:04d}.txt", with_score=False)
        by_ids = link_tracks(lab, seq)  # the labels' own ids
        rng = np.random.default_rng(seq)
        shuffled = replace(lab, track_id=np.full(len(lab), -1, dtype=np.int64))
        order = rng.permutation(len(lab))  # row order inside a frame must not matter either
        shuffled = replace(
            shuffled, **{k: getattr(shuffled, k)[order] for k in ("frame", "track_id", "pose", "dims")}
        )
        got = {tuple(sorted(int(order[r]) for r in p)) for p in _partition(link_tracks(shuffled, seq))}
        assert got == {tuple(sorted(p)) for p in _partition(by_ids)}, f"sequence {seq}"
        total += len(by_ids)
    assert total > 400


def test_crossing_tracks_and_velocity_prediction() -> None:
    # two cars crossing in x at 2 m/frame (faster than the 2 m gate: the prediction must carry them)
    t = np.arange(12)
    a = np.stack([-12 + 2.0 * t, np.full(12, 1.6), np.full(12, 30.0), np.zeros(12)], 1)
    b = np.stack([12 - 2.0 * t, np.full(12, 1.6), np.full(12, 31.0), np.zeros(12)], 1)
    frame = [*t, *t]
    ids = associate(frame, np.concatenate([a, b]))
    assert len(set(ids[:12])) == 1 and len(set(ids[12:])) == 1 and ids[0] != ids[12]


def test_gaps_are_bridged_up_to_max_gap_and_masked() -> None:
    frames = [0, 1, 2, 5, 6, 13, 14]
    pose = np.stack([np.zeros(7), np.ones(7), 20 + 0.1 * np.asarray(frames), np.zeros(7)], 1)
    tracks = link_tracks(_objects(frames, pose, [3] * 7), sequence=2, settings=LinkSettings(max_gap=5))
    assert [list(tr.frames) for tr in tracks] == [list(range(7)), [13, 14]]  # 2 missed bridged, 6 split
    tr = tracks[0]
    np.testing.assert_array_equal(tr.detected, [1, 1, 1, 0, 0, 1, 1])
    np.testing.assert_array_equal(tr.rows, [0, 1, 2, -1, -1, 3, 4])
    assert np.all(tr.meas[~tr.detected] == 0) and np.array_equal(tr.meas[tr.detected], pose[:5])
    assert tr.sequence == 2 and tr.track_id == 3
    # the association ends a track after max_gap missed frames too
    ids = associate(frames, pose, LinkSettings(max_gap=5))
    assert len(set(ids[:5])) == 1 and len(set(ids[5:])) == 1 and ids[0] != ids[5]


def test_file_ids_win_and_new_ids_do_not_collide() -> None:
    pose = np.array([[0, 1, 10, 0], [5, 1, 20, 0], [0, 1, 10.1, 0], [5, 1, 20.1, 0]], dtype=float)
    obj = _objects([0, 0, 1, 1], pose, [7, -1, 7, -1])
    ids = link_ids(obj)
    assert ids[0] == ids[2] == 7 and ids[1] == ids[3] == 8
    with pytest.raises(KittiFormatError, match="track id 7 has two detections in frame 0"):
        link_tracks(_objects([0, 0], pose[:2], [7, 7]), 0, source="x.txt")
    with pytest.raises(ValueError, match="max_gap"):
        LinkSettings(max_gap=-1)


def test_lidar_gates_are_tighter() -> None:
    data = data_root()
    det = parse_kitti_file(data / "detections" / "pointrcnn" / "0005.txt", with_score=True)
    mono = link_tracks(det, 5, LINK_PRESETS["mono"])
    lidar = link_tracks(det, 5, LINK_PRESETS["lidar"])
    assert LINK_PRESETS["lidar"].gate_m < LINK_PRESETS["mono"].gate_m
    assert len(lidar) > len(mono)  # fewer false positives chained onto cars
    assert sum(int(t.detected.sum()) for t in lidar) == sum(int(t.detected.sum()) for t in mono) == len(det)
