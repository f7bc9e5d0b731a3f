"""How ``kalpose smooth`` batches whole tracks (train/track_estimates.py, train/smooth.py): length
buckets padded with missed frames, and batches of files, change no estimate beyond rounding.

The oracle is the unpadded run: ``bucket_overhead=0`` gives one call per distinct track length
(no padding), as ``kalpose smooth`` ran before buckets; every model-based whole-track agent (the
Kalman filters and RTS smoothers, the robust smoother and filter, raw) is checked on the linked
tracks of real PointRCNN files, in both frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents import make_agent
from kalpose_env.detection_files import read_result_file
from kalpose_env.kitti import parse_ego_poses
from kalpose_env.linking import link_tracks
from kalpose_env.paths import data_path
from train.smooth import file_groups, smooth_file, smooth_files
from train.track_estimates import SmoothSettings, estimate_tracks, length_buckets

POINTRCNN = data_path("detections", "pointrcnn")
EGO = data_path("kitti_tracking", "ego_poses")


def test_length_buckets_pad_each_track_to_its_buckets_longest() -> None:
    lengths = [3, 7, 3, 50, 8, 49, 2, 200]
    assert length_buckets(lengths, overhead=0) == lengths  # no overhead: never pad
    assert length_buckets(lengths, overhead=10**9) == [200] * len(lengths)  # all in one call
    b = length_buckets(lengths, overhead=20)
    assert all(p >= n for p, n in zip(b, lengths, strict=True))
    order = np.argsort(lengths, kind="stable")
    assert np.all(np.diff(np.asarray(b)[order]) >= 0), "buckets are consecutive ranges of lengths"
    assert set(b) <= set(lengths), "a bucket's length is its longest track's"
    assert length_buckets([]) == []
    # the cost it minimises: one long call for the few tracks, not one per length
    few = list(range(2, 30))
    assert len(set(length_buckets(few, overhead=150))) == 1
    many = [5] * 1000 + [100] * 1000
    assert length_buckets(many, overhead=150) == many


@pytest.mark.parametrize(
    ("name", "frame"),
    [
        ("rts-cv-tuned", "world"),
        ("kf-cv-tuned", "world"),
        ("rts-cv-tuned", "camera"),
        ("kf-cv", "camera"),
        ("kf-ca", "camera"),
        ("raw", "world"),
        ("rts-robust-tuned", "world"),
        ("kf-robust-tuned", "camera"),
    ],
)
def test_padded_buckets_equal_the_unpadded_run(name: str, frame: str) -> None:
    seq = 6
    objects = read_result_file(POINTRCNN / f"{seq:04d}.txt").objects
    tracks = [t for t in link_tracks(objects, seq) if t.detected.sum() >= 2]
    T_wc = parse_ego_poses(EGO / f"{seq:04d}.txt")
    end = len(T_wc) - 1
    poses = [T_wc[np.minimum(t.frames[0] + np.arange(max(len(t), 20)), end)] for t in tracks]
    agent = make_agent(name, scenario="kitti-pointrcnn", frame=frame)
    exact = estimate_tracks(agent, tracks, poses=poses, bucket_overhead=0)
    bucketed = estimate_tracks(agent, tracks, poses=poses)
    assert len({len(t) for t in tracks}) > 10, "tracks of many lengths"
    for t, a, b in zip(tracks, exact, bucketed, strict=True):
        assert a is not None and b is not None and a.shape == b.shape == (len(t), 4)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-10)


def test_file_groups_are_consecutive_batches_of_about_group_bytes() -> None:
    assert file_groups([5, 5, 5, 5, 5], 10) == [[0, 1], [2, 3], [4]]
    assert file_groups([30, 1, 1], 10) == [[0], [1, 2]]
    assert file_groups([1, 1, 1], 10**6) == [[0, 1, 2]]
    assert file_groups([], 10) == []
    with pytest.raises(ValueError, match="group_bytes must be >= 1"):
        SmoothSettings(group_bytes=0)


def _poses(text: str) -> np.ndarray:
    rows = [ln.split() for ln in text.splitlines() if ln.strip()]
    return np.asarray([[float(v) for v in r[13:17]] for r in rows])


def test_a_batch_of_files_smooths_each_as_alone(tmp_path: Path) -> None:
    """Three files smoothed as one batch (their tracks share calls) give each file's statistics and,
    to the files' written precision, its text, as when smoothed alone."""
    agent = make_agent("rts-cv-tuned", scenario="kitti-pointrcnn")
    batch = [(POINTRCNN / f"{q:04d}.txt", q, parse_ego_poses(EGO / f"{q:04d}.txt")) for q in (3, 6, 17)]
    together = smooth_files(agent, batch)
    for (path, seq, T), (text, stats) in zip(batch, together, strict=True):
        alone_text, alone_stats = smooth_file(agent, path, seq, T_world_cam=T)
        assert stats.to_dict() == alone_stats.to_dict()
        np.testing.assert_allclose(_poses(text), _poses(alone_text), rtol=0, atol=1e-6)
        assert text != path.read_text()
    with pytest.raises(ValueError, match="for every file of a batch or for none"):
        smooth_files(agent, [batch[0], (batch[1][0], 6, None)])
