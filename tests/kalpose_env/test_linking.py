"""Linking detections into tracks without ground truth: file ids, association, gaps."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from kalpose_env.kitti import KittiFormatError, KittiObjects, parse_kitti_file
from kalpose_env.linking import (
    LINK_PRESETS,
    LinkSettings,
    associate,
    link_ids,
    link_tracks,
    link_tracks_stats,
)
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


# issue #29 item 3: a tracker id switch is gated, not smoothed across


def test_id_switch_gate_splits_a_jump_and_follows_an_id_that_switches_back() -> None:
    """Car A (id 7, 20 m ahead) and car B 53 m to its side. The tracker gives B's detections id 7
    at frames 10-13, then A's again from 14 on: the gate keeps A as one track (the back-switch,
    within ``max_gap``, continues A's piece, its frames 10-13 missed) and starts one new track, B,
    with a fresh id above every other."""
    t = np.arange(30)
    a = np.stack([0.5 * t, np.full(30, 1.6), 20 + 0.3 * t, np.zeros(30)], 1)
    b = a + np.array([53.0, 0.0, 0.0, 0.0])
    pose = np.where(((t >= 10) & (t < 14))[:, None], b, a)
    obj = _objects(list(t), pose, [7] * 30)
    res = link_tracks_stats(obj, 0)
    assert res.gate_splits == 1
    by_id = {tr.track_id: tr for tr in res.tracks}
    assert sorted(by_id) == [7, 8]
    np.testing.assert_array_equal(by_id[7].rows[by_id[7].detected], [*range(10), *range(14, 30)])
    np.testing.assert_array_equal(by_id[7].frames, t)
    np.testing.assert_array_equal(by_id[8].rows, np.arange(10, 14))
    # without the gate (switch_gate = inf) id 7 stays one track over both cars: what smooth used to do
    off = link_tracks_stats(obj, 0, LinkSettings(switch_gate=float("inf")))
    assert off.gate_splits == 0 and len(off.tracks) == 1
    # the association's own ids pass the gate by construction
    free = _objects(list(t) + list(t), np.concatenate([a, b]))
    assert link_tracks_stats(free, 0).gate_splits == 0
    with pytest.raises(ValueError, match="switch_gate"):
        LinkSettings(switch_gate=0.5)


def test_id_switch_gate_keeps_every_label_track_whole(kitti_root: Path) -> None:
    """The gate is no false alarm: the 21 KITTI label sequences' own ids (exact positions, cars at
    the border of a turning ego car included) split nowhere, under either preset."""
    for seq in range(21):
        lab = parse_kitti_file(kitti_root / "label_02" / f"{seq:04d}.txt", with_score=False)
        for preset in LINK_PRESETS.values():
            assert link_tracks_stats(lab, seq, preset).gate_splits == 0, seq


def test_id_switch_gate_keeps_noisy_mono_tracks_whole(tmp_path: Path, kitti_root: Path) -> None:
    """Nor on noisy detections: the simulated mono detector's files with the labels' ids (depth
    errors of metres at the first detections, which make the alpha-beta velocity metres per frame
    off: the constant-position gate catches these) split nowhere."""
    from kalpose_env.detection_files import read_result_file
    from kalpose_env.simulated_detections import MonoFileModel, write_mono_detections

    seqs = [4, 7, 18]  # a turning ego car, and the sequences whose first detections are worst
    write_mono_detections(tmp_path, kitti_root, seqs, 0, model=MonoFileModel(write_track_ids=True))
    for seq in seqs:
        obj = read_result_file(tmp_path / f"{seq:04d}.txt").objects
        assert link_tracks_stats(obj, seq).gate_splits == 0, seq


def test_smoothing_an_id_switch_equals_smoothing_the_true_ids(tmp_path: Path, kitti_root: Path) -> None:
    """The issue's case end to end: a label track's id reused by another car far away. Smoothing
    the switched file (rts-cv, camera frame) must give every row the pose that smoothing the file
    with the true ids gives; without the gate rows move by metres."""
    from agents import make_agent
    from kalpose_env.detection_files import format_result_lines, read_result_file
    from train.smooth import smooth_file
    from train.track_estimates import SmoothSettings

    # two cars seen together for >= 20 frames, >= 20 m apart across the view at the switch frame
    pick = None
    for seq in (6, 5, 7, 8, 9, 10, 11, 13, 15, 16, 19, 20):
        lab = parse_kitti_file(kitti_root / "label_02" / f"{seq:04d}.txt", with_score=False)
        ids = lab.track_id
        for ia, ib in ((i, j) for i in np.unique(ids) for j in np.unique(ids) if i != j):
            both = np.intersect1d(lab.frame[ids == ia], lab.frame[ids == ib])
            if len(both) < 20:
                continue
            f = int(both[len(both) // 2])
            pa = lab.pose[(ids == ia) & (lab.frame == f)][0]
            pb = lab.pose[(ids == ib) & (lab.frame == f + 1)][0]
            if abs(pa[0] - pb[0]) > 20:
                pick = (int(ia), int(ib), f)
                break
        if pick:
            break
    assert pick is not None
    ia, ib, f = pick
    # truth: A up to frame f, B from f + 1 on (each its own id); switched: B's rows carry A's id
    keep = ((ids == ia) & (lab.frame <= f)) | ((ids == ib) & (lab.frame > f))
    n = len(lab)
    truth = replace(
        lab, **{k: v[keep] for k, v in vars(lab).items() if isinstance(v, np.ndarray) and len(v) == n}
    )
    switched = replace(truth, track_id=np.where(truth.track_id == ib, ia, truth.track_id))
    (tmp_path / "truth.txt").write_text(format_result_lines(truth))
    (tmp_path / "switched.txt").write_text(format_result_lines(switched))
    agent = make_agent("rts-cv", frame="camera")

    def poses(name: str, settings: SmoothSettings) -> tuple[np.ndarray, int]:
        text, stats = smooth_file(agent, tmp_path / name, seq, settings)
        (tmp_path / f"out_{name}").write_text(text)
        return read_result_file(tmp_path / f"out_{name}").objects.pose, stats.gate_splits

    want, n0 = poses("truth.txt", SmoothSettings())
    got, n1 = poses("switched.txt", SmoothSettings())
    assert (n0, n1) == (0, 1)
    np.testing.assert_allclose(got, want, atol=1e-6)
    ungated, _ = poses("switched.txt", SmoothSettings(link=LinkSettings(switch_gate=float("inf"))))
    assert np.abs(ungated[:, :3] - want[:, :3]).max() > 1.0


def test_float_gate_equals_the_array_gate_bit_for_bit() -> None:
    """The id-switch gate's Python-float distance (:func:`_gate_d`, one track and one detection)
    is the array gate's (:func:`_gate_distance`) number exactly, birth widening included, so the
    fast per-detection loop cuts the same pieces."""
    from kalpose_env.linking import _gate_d, _gate_distance

    rng = np.random.default_rng(3)
    s = LinkSettings()
    for _ in range(300):
        pred = rng.normal(0.0, 20.0, (1, 3))
        z = pred + rng.normal(0.0, 2.0, (1, 3))
        hits = int(rng.integers(1, 4))
        dt = float(rng.integers(1, 6))
        want = _gate_distance(s, pred, [hits], np.asarray([dt]), z)[0, 0]
        widen = s.birth_gate_scale * dt if hits == 1 else 1.0
        got = _gate_d(s.gate_m, s.gate_rel, widen, tuple(pred[0].tolist()), tuple(z[0].tolist()))
        assert got == want
