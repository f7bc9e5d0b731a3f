"""The simulated mono detector's result files: 3D poses are the windows' measurements bit for bit,
2D boxes are the camera model's projection, scores and false positives follow their stated model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.special import logit
from scipy.stats import spearmanr

from kalpose_env.detectors import MonoDetector
from kalpose_env.geometry import KITTI_CX, KITTI_FX, KITTI_IMAGE_H, KITTI_IMAGE_W
from kalpose_env.kitti import SEQUENCE_FX, load_kitti_tracks, parse_kitti_file
from kalpose_env.scenes.camera import project_boxes
from kalpose_env.simulated_detections import (
    MonoFileModel,
    sequence_frames,
    simulate_mono_detections,
    write_mono_detections,
)
from kalpose_env.windows import build_windows

SEQS = [4, 15, 18]


def test_poses_are_the_windows_measurements(kitti_root: Path) -> None:
    rows = simulate_mono_detections(kitti_root, SEQS, seed=3, model=MonoFileModel(write_track_ids=True))
    ds = build_windows("kitti", "mono", 20, 1, "all", 3, sequences=SEQS)
    lookup = {}
    for seq, obj in rows.items():
        for i in np.flatnonzero(obj.track_id >= 0):
            key = (seq, int(obj.track_id[i]), int(obj.frame[i]))
            assert key not in lookup
            lookup[key] = obj.pose[i]
    n = 0
    for w in range(ds.n_windows):
        for t in range(ds.window):
            key = (int(ds.sequence[w]), int(ds.track[w]), int(ds.first_frame[w]) + t)
            if ds.detected[w, t]:
                assert np.array_equal(lookup[key], ds.meas[w, t])  # bit for bit: the same draw
                n += 1
            else:
                assert key not in lookup  # a missed frame has no line
    assert n > 1000
    # every detected frame of every track (also those shorter than a window) has its line
    tracks = load_kitti_tracks(kitti_root, SEQS)
    dets = MonoDetector().detect(tracks, 3)
    assert sum(int(d.sum()) for _, d in dets) == sum(int((o.track_id >= 0).sum()) for o in rows.values())


@pytest.mark.parametrize("detector_seed", [None, 7])
def test_windows_carry_the_files_scores(kitti_root: Path, detector_seed: int | None) -> None:
    """The windows' ``score`` of a detected frame is its result line's score (the same draw, also
    for a fresh detector draw), 0 where missed; a detector without a score gives 1 per detection."""
    draw = 3 if detector_seed is None else detector_seed
    rows = simulate_mono_detections(kitti_root, SEQS, seed=draw, model=MonoFileModel(write_track_ids=True))
    ds = build_windows("kitti", "mono", 20, 1, "all", 3, sequences=SEQS, detector_seed=detector_seed)
    lookup = {}
    for seq, obj in rows.items():
        for i in np.flatnonzero(obj.track_id >= 0):
            lookup[(seq, int(obj.track_id[i]), int(obj.frame[i]))] = obj.score[i]
    w, t = np.nonzero(ds.detected)
    got = ds.score[w, t]
    want = [
        lookup[(int(ds.sequence[i]), int(ds.track[i]), int(ds.first_frame[i]) + k)]
        for i, k in zip(w, t, strict=True)
    ]
    np.testing.assert_allclose(got, want, rtol=1e-6)  # float32 in the windows
    assert np.all(ds.score[~ds.detected] == 0.0) and 0.2 < float(got.mean()) < 0.9
    # the score falls with occlusion, as its model says
    occ = ds.occlusion[w, t]
    assert got[occ == 0].mean() > got[occ == 1].mean() > got[occ == 2].mean()
    g = build_windows("linear-gaussian", split="subval")
    np.testing.assert_array_equal(g.score, g.detected.astype(np.float32))
    # subsets and reversals carry it along
    assert np.array_equal(ds.reversed().score, ds.score[:, ::-1])
    assert np.array_equal(ds.subset([2, 0]).score, ds.score[[2, 0]])


def test_score_model_option_changes_the_score_only(kitti_root: Path) -> None:
    ds = build_windows("kitti", "mono", 20, 1, "all", 3, sequences=[4])
    flat = build_windows("kitti", "mono", 20, 1, "all", 3, sequences=[4], score_model={"score_error": 0.0})
    np.testing.assert_array_equal(flat.meas, ds.meas)  # the same detector draw
    det = ds.detected
    # without the error term the logit is higher by exactly score_error * relative error
    rel = np.linalg.norm(ds.meas[..., :3] - ds.gt[..., :3], axis=-1) / np.linalg.norm(ds.gt[..., :3], axis=-1)
    np.testing.assert_allclose(
        logit(flat.score[det].astype(np.float64)) - logit(ds.score[det].astype(np.float64)),
        MonoFileModel().score_error * rel[det],
        atol=2e-3,  # float32 scores
    )
    with pytest.raises(ValueError, match="score_model"):
        build_windows("kitti", "mono", 20, 1, "all", 3, sequences=[4], score_model={"score_eror": 0.0})
    with pytest.raises(ValueError, match="mono detector only"):
        build_windows("linear-gaussian", split="subval", score_model={"score_error": 0.0})


def test_files_are_deterministic_and_round_trip(kitti_root: Path, tmp_path: Path) -> None:
    a = write_mono_detections(tmp_path / "a", kitti_root, SEQS, seed=1)
    b = write_mono_detections(tmp_path / "b", kitti_root, SEQS, seed=1)
    c = write_mono_detections(tmp_path / "c", kitti_root, SEQS, seed=2)
    assert [p.name for p in a] == ["0004.txt", "0015.txt", "0018.txt"]
    assert all(x.read_bytes() == y.read_bytes() for x, y in zip(a, b, strict=True))
    assert any(x.read_bytes() != y.read_bytes() for x, y in zip(a, c, strict=True))
    mem = simulate_mono_detections(kitti_root, SEQS, seed=1)
    for path in a:
        back = parse_kitti_file(path, with_score=True)
        obj = mem[int(path.stem)]
        np.testing.assert_allclose(back.pose, obj.pose, atol=5e-7)
        np.testing.assert_array_equal(back.track_id, -1)  # a per-frame detector has no ids
        assert np.all(np.diff(back.frame) >= 0)


def test_boxes_are_projections_of_the_detected_box(kitti_root: Path) -> None:
    rows = simulate_mono_detections(kitti_root, [4, 15], seed=0, model=MonoFileModel(fp_per_frame=0))
    obj = rows[4]
    box, _, _ = project_boxes(obj.pose, obj.dims)
    lim = np.array([KITTI_IMAGE_W, KITTI_IMAGE_H, KITTI_IMAGE_W, KITTI_IMAGE_H], dtype=float)
    np.testing.assert_allclose(obj.bbox, np.clip(box, 0, lim))
    # sequence 0015 has fx 707.0493: the boxes shrink about the principal point by fx / KITTI_FX
    o15 = rows[15]
    box15, _, _ = project_boxes(o15.pose, o15.dims)
    inside = np.all((box15 > 0) & (box15 < lim), axis=1)
    s = SEQUENCE_FX[15] / KITTI_FX
    np.testing.assert_allclose(o15.bbox[inside, 0], KITTI_CX + (box15[inside, 0] - KITTI_CX) * s)
    assert inside.sum() > 100


def test_sizes_scores_and_false_positives_follow_the_model(kitti_root: Path) -> None:
    seqs = [1, 11, 18]
    model = MonoFileModel(write_track_ids=True)
    rows = simulate_mono_detections(kitti_root, seqs, seed=0, model=model)
    tracks = {
        (t.sequence, t.track_id, int(f)): (t.dims[k], t.gt[k], t.occlusion[k])
        for t in load_kitti_tracks(kitti_root, seqs)
        for k, f in enumerate(t.frames)
    }
    rel_l, z, occ, score = [], [], [], []
    for seq, obj in rows.items():
        for i in np.flatnonzero(obj.track_id >= 0):
            dims, gt, o = tracks[(seq, int(obj.track_id[i]), int(obj.frame[i]))]
            rel_l.append(np.log(obj.dims[i, 2] / dims[2]))
            z.append(gt[2])
            occ.append(o)
            score.append(obj.score[i])
    rel = np.abs(np.array(rel_l))
    # |N(0, 0.05 k)| with k ≥ 1: median at least 0.05 · 0.674, and bounded by the worst k = 2 × 2
    assert 0.05 * 0.674 <= np.median(rel) < 0.05 * 0.674 * 2
    sc = np.array(score)
    assert spearmanr(np.array(z), sc).statistic < -0.3  # confidence falls with depth
    occ_a = np.array(occ)
    assert sc[occ_a == 0].mean() > sc[occ_a == 2].mean() + 0.1  # and with occlusion
    # false positives: Poisson(0.3) per frame, lower scores
    n_frames = sum(sequence_frames(kitti_root, s) for s in seqs)
    fp = np.concatenate([o.score[o.track_id < 0] for o in rows.values()])
    mean = model.fp_per_frame * n_frames
    assert abs(len(fp) - mean) < 4 * np.sqrt(mean)
    assert np.median(fp) < 0.3 < np.median(sc)
    none = simulate_mono_detections(kitti_root, seqs, seed=0, model=MonoFileModel(fp_per_frame=0))
    assert sum(len(o) for o in none.values()) == len(sc)


def test_model_checks_its_arguments() -> None:
    with pytest.raises(ValueError, match="dims_rel_std"):
        MonoFileModel(dims_rel_std=(0.1, 0.1))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fp_per_frame"):
        MonoFileModel(fp_per_frame=-1)
    with pytest.raises(ValueError, match="fp_depth_m"):
        MonoFileModel(fp_depth_m=(10.0, 5.0))
