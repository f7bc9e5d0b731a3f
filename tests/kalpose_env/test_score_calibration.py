"""The score-calibration statistics (kalpose_env.score_calibration) against closed forms and brute
force, the simulated default score against the real detectors' (issue #25 item 1), and the score
setting changing the score only: the detector's measurements stay bit for bit."""

from __future__ import annotations

from itertools import product
from pathlib import Path

import numpy as np
import pytest

from kalpose_env import score_calibration as sc
from kalpose_env.calibration import REAL_SCORED_DETECTORS, format_score_table, score_table
from kalpose_env.detectors import MonoDetector, ar1_unit
from kalpose_env.paths import data_path
from kalpose_env.scenarios import POINTRCNN_ALL
from kalpose_env.simulated_detections import (
    DEFAULT_SCORE_ERROR,
    OLD_DEFAULT_SCORE_ERROR,
    SCORE_PRESETS,
    MonoFileModel,
    simulate_mono_detections,
)
from kalpose_env.windows import build_windows, scenario_windows

#: The calibration target of the default score: |Spearman_sim − Spearman_real| within this.
TOLERANCE = 0.05


def _matches(
    n_tracks: int, length: int, err: np.ndarray, score: np.ndarray, depth: float = 20.0
) -> sc.Matches:
    n = n_tracks * length
    gt = np.zeros((n, 3))
    gt[:, 2] = depth
    det = gt.copy()
    det[:, 2] += err
    return sc.Matches(
        sequence=np.zeros(n, dtype=np.int64),
        track_id=np.repeat(np.arange(n_tracks), length).astype(np.int64),
        frame=np.tile(np.arange(length), n_tracks).astype(np.int64),
        gt=gt,
        det=det,
        score=score,
    )


def test_box_iou_closed_forms() -> None:
    a = np.array([[0.0, 0.0, 2.0, 2.0]])
    b = np.array([[0.0, 0.0, 2.0, 2.0], [1.0, 0.0, 3.0, 2.0], [5.0, 5.0, 6.0, 6.0], [1.0, 1.0, 1.0, 3.0]])
    # identical 1; half overlap: 2 / (4 + 4 - 2) = 1/3; disjoint 0; a zero-area box 0
    np.testing.assert_allclose(sc.box_iou(a, b), [[1.0, 1.0 / 3.0, 0.0, 0.0]])
    assert sc.box_iou(b, a).shape == (4, 1)


def test_auc_equals_the_pairwise_count() -> None:
    rng = np.random.default_rng(0)
    s = np.round(rng.normal(size=60), 1)  # ties on purpose
    pos = rng.random(60) < 0.3
    brute = np.mean([1.0 if p > q else 0.5 if p == q else 0.0 for p, q in product(s[pos], s[~pos])])
    assert sc.auc(s, pos) == pytest.approx(brute, abs=1e-12)
    assert sc.auc(np.arange(4.0), np.array([False, False, True, True])) == 1.0
    assert sc.auc(np.arange(4.0), np.array([True, True, False, False])) == 0.0
    assert sc.auc(np.ones(4), np.array([True, False, True, False])) == 0.5
    assert np.isnan(sc.auc(np.ones(3), np.zeros(3, dtype=bool)))


def test_score_informativeness_sees_an_informative_score_and_not_a_random_one() -> None:
    rng = np.random.default_rng(1)
    n = 4000
    err = np.abs(rng.normal(size=n))
    m_inf = _matches(40, 100, err, -err + 0.1 * rng.normal(size=n))
    m_rand = _matches(40, 100, err, rng.normal(size=n))
    inf, rand = sc.score_informativeness(m_inf), sc.score_informativeness(m_rand)
    assert inf["spearman"] < -0.9 and inf["auc_worst10"] > 0.95
    assert abs(rand["spearman"]) < 0.05 and abs(rand["auc_worst10"] - 0.5) < 0.05
    assert inf["n"] == n
    with pytest.raises(ValueError, match="no depth bin"):
        sc.score_informativeness(_matches(1, 50, err[:50], err[:50]))


def test_temporal_structure_recovers_an_ar1_coefficient_and_independence() -> None:
    rng = np.random.default_rng(2)
    n_tracks, length = 200, 100
    w = rng.standard_normal((length, n_tracks))
    corr = ar1_unit(w, 0.7).T.reshape(-1)
    white = rng.standard_normal(n_tracks * length)
    s = np.zeros(n_tracks * length)
    t_ar = sc.temporal_structure(_matches(n_tracks, length, corr, s))
    t_white = sc.temporal_structure(_matches(n_tracks, length, white, s))
    assert t_ar["pairs"] == n_tracks * (length - 1)
    assert t_ar["rho_z"] == pytest.approx(sc.ar1_spearman(0.7), abs=0.02)
    assert t_ar["rho_rel_depth"] == pytest.approx(t_ar["rho_z"], abs=1e-9)  # constant depth
    assert abs(t_white["rho_z"]) < 0.02
    # independent frames: the worst 10 % is followed by the worst 10 % one time in ten
    assert t_white["worst10_persistence"] == pytest.approx(0.10, abs=0.02)
    assert t_ar["worst10_persistence"] > 0.3
    # a Gaussian's |z| > 3 share
    assert t_white["tail_share"] == pytest.approx(0.0027, abs=0.0015)
    # pairs never cross a track or a gap
    gap = _matches(2, 6, np.arange(12.0), np.zeros(12))
    gap = sc.Matches(gap.sequence, gap.track_id, np.array([0, 1, 2, 4, 5, 6] * 2), gap.gt, gap.det, gap.score)
    i, j = sc.consecutive_pairs(gap)
    assert list(zip(i.tolist(), j.tolist(), strict=True)) == [
        (0, 1),
        (1, 2),
        (3, 4),
        (4, 5),
        (6, 7),
        (7, 8),
        (9, 10),
        (10, 11),
    ]
    with pytest.raises(ValueError, match="consecutive"):
        sc.temporal_structure(_matches(1, 5, np.zeros(5), np.zeros(5)))


def test_assumed_values_are_the_detectors_chain() -> None:
    d = MonoDetector(error_correlation=0.5, state_persistence=0.6, tail_prob=0.1)
    a = sc.assumed_values(d)
    assert a["rho"] == 0.5 and a["tail_prob"] == 0.1
    assert a["tail_persistence"] == pytest.approx(0.6 + 0.4 * 0.1)
    assert a["rho_spearman"] == pytest.approx(6 / np.pi * np.arcsin(0.25))


def _write(path: Path, lines: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def test_match_file_detections_by_2d_iou(tmp_path: Path) -> None:
    # two labelled cars in frame 0 and one in frame 1; detections: car 7 (depth 2 m short, too far
    # for a 3D gate of 1.5 m but the same 2D box), car 3 slightly shifted, a false positive, a
    # detection overlapping car 3 of frame 1 at IoU 1/3 (refused)
    lab = "{f} {tid} Car 0 0 0 {box} 1.5 1.6 3.9 {x} 1.6 {z} 0"
    det = "{f} -1 Car -1 -1 0 {box} 1.5 1.6 3.9 {x} 1.6 {z} 0 {s}"
    _write(
        tmp_path / "kitti" / "label_02" / "0004.txt",
        [
            lab.format(f=0, tid=7, box="100 100 200 200", x=-3.0, z=12.0),
            lab.format(f=0, tid=3, box="400 100 500 180", x=2.0, z=20.0),
            lab.format(f=1, tid=3, box="400 100 500 200", x=2.1, z=19.5),
            "1 -1 DontCare -1 -1 -10 0 0 50 50 -1 -1 -1 -1000 -1000 -1000 -10",
        ],
    )
    _write(
        tmp_path / "dets" / "0004.txt",
        [
            det.format(f=0, box="402 100 502 180", x=2.05, z=20.4, s=0.9),
            det.format(f=0, box="800 100 900 200", x=9.0, z=30.0, s=0.8),
            det.format(f=0, box="101 100 201 200", x=-3.0, z=10.0, s=0.7),
            det.format(f=1, box="450 100 550 200", x=2.6, z=19.5, s=0.6),
        ],
    )
    m = sc.match_file_detections(tmp_path / "dets", tmp_path / "kitti", [4])
    assert m.name == "dets"
    # sorted by sequence, track, frame: track 3 frame 0, then track 7 frame 0
    assert m.track_id.tolist() == [3, 7] and m.frame.tolist() == [0, 0]
    np.testing.assert_allclose(m.score, [0.9, 0.7])
    np.testing.assert_allclose(m.det[:, 2], [20.4, 10.0])
    np.testing.assert_allclose(m.rel_error[1], 2.0 / np.linalg.norm([-3.0, 1.6, 12.0]))
    # at IoU >= 1/3 the shifted box of frame 1 matches too
    assert len(sc.match_file_detections(tmp_path / "dets", tmp_path / "kitti", [4], min_iou=0.3)) == 3
    with pytest.raises(FileNotFoundError, match="0005"):
        sc.match_file_detections(tmp_path / "dets", tmp_path / "kitti", [5])
    with pytest.raises(ValueError, match="min_iou"):
        sc.match_file_detections(tmp_path / "dets", tmp_path / "kitti", [4], min_iou=0.0)
    with pytest.raises(ValueError, match="matched"):
        sc.match_file_detections(tmp_path / "dets", tmp_path / "kitti", [4], min_iou=1.0)


def test_default_score_is_as_informative_as_the_more_informative_real_detector(kitti_root: Path) -> None:
    """Issue #25 item 1: the real numbers are computed here from the repository's detection files
    (the 13 subtrain sequences, about 2 s each), the simulated ones from the same sequences."""
    seqs = list(POINTRCNN_ALL)
    real = {
        name: sc.score_informativeness(sc.match_file_detections(data_path(*d.split("/")), kitti_root, seqs))
        for name, d in REAL_SCORED_DETECTORS
    }
    target = min(real.values(), key=lambda r: r["spearman"])  # the more informative: most negative
    sim = sc.score_informativeness(sc.simulated_matches(kitti_root, seqs, seed=0))
    assert abs(sim["spearman"] - target["spearman"]) <= TOLERANCE, (sim, real)
    # the same default on the synthetic scenes (their subtrain windows, each frame once)
    syn = sc.score_informativeness(sc.windows_matches(scenario_windows("synthetic-mono", "subtrain")))
    assert abs(syn["spearman"] - target["spearman"]) <= TOLERANCE, (syn, real)
    # the old default is more informative than any real detector (the leak the calibration removes)
    old = sc.score_informativeness(
        sc.simulated_matches(kitti_root, seqs, 0, score_model=SCORE_PRESETS["old-default"])
    )
    assert old["spearman"] < target["spearman"] - TOLERANCE
    assert old["auc_worst10"] > sim["auc_worst10"] > 0.5


def test_score_presets_name_the_old_and_new_defaults() -> None:
    assert MonoFileModel().score_error == DEFAULT_SCORE_ERROR == SCORE_PRESETS["default"]["score_error"]
    assert SCORE_PRESETS["old-default"]["score_error"] == OLD_DEFAULT_SCORE_ERROR == 10.0
    assert SCORE_PRESETS["no-error-term"]["score_error"] == 0.0


def test_the_default_score_changes_only_the_score(kitti_root: Path) -> None:
    """kitti-mono subval windows and result files under the old and the new default: measurements,
    detections and the files' poses bit for bit the same, the scores not."""
    new = scenario_windows("kitti-mono", "subval")
    old = scenario_windows("kitti-mono", "subval", score_model=SCORE_PRESETS["old-default"])
    assert new.n_windows == old.n_windows > 1000
    assert np.array_equal(new.meas, old.meas)
    assert np.array_equal(new.detected, old.detected)
    assert np.array_equal(new.gt, old.gt)
    det = new.detected
    assert not np.array_equal(new.score[det], old.score[det])
    assert np.array_equal(new.score[~det], old.score[~det])  # 0 where missed
    # a lower error weight raises every detected score (the error term is non-negative)
    assert np.all(new.score[det] >= old.score[det])
    # the result files: same rows, same poses and boxes, only the score column differs
    a = simulate_mono_detections(kitti_root, [4], seed=0)[4]
    b = simulate_mono_detections(
        kitti_root, [4], seed=0, model=MonoFileModel(score_error=OLD_DEFAULT_SCORE_ERROR)
    )[4]
    # rows are ordered by frame then score, so compare as sets keyed by (frame, pose)
    ka = sorted(zip(a.frame.tolist(), map(tuple, a.pose.tolist()), map(tuple, a.bbox.tolist()), strict=True))
    kb = sorted(zip(b.frame.tolist(), map(tuple, b.pose.tolist()), map(tuple, b.bbox.tolist()), strict=True))
    assert ka == kb
    # and the windows equal those of a direct build of the same draw
    direct = build_windows(
        "kitti", "mono", 20, 1, "subval", 0, score_model={"score_error": DEFAULT_SCORE_ERROR}
    )
    assert np.array_equal(direct.score, new.score)


def test_calibrate_table_has_the_three_detectors_and_the_assumed_values(kitti_root: Path) -> None:
    rows = score_table(kitti_root, seed=0)
    names = [r["detector"] for r in rows]
    assert names[0].startswith("simulated mono, default") and "old-default" in names[1]
    assert any("PointRCNN" in n for n in names) and any("lifted2d_rrc" in n for n in names)
    assumed = rows[-1]
    assert assumed["rho_z"] == MonoDetector().error_correlation
    assert assumed["tail_persistence"] == pytest.approx(sc.assumed_values()["tail_persistence"])
    # the measured simulated rho is the Spearman of its AR(1): near (6/pi) asin(0.35)
    assert rows[0]["rho_z"] == pytest.approx(sc.ar1_spearman(0.7), abs=0.06)
    md = format_score_table(rows)
    assert md.count("\n| ") == len(rows) + 1 and "lifted2d_rrc" in md


def test_windows_matches_are_the_simulated_matches_of_the_windowed_tracks(kitti_root: Path) -> None:
    ds = build_windows("kitti", "mono", 20, 1, "all", 0, sequences=[4, 11])
    w = sc.windows_matches(ds)
    m = sc.simulated_matches(kitti_root, [4, 11], seed=0)
    rows = {
        (int(a), int(b), int(c)): k
        for k, (a, b, c) in enumerate(zip(m.sequence, m.track_id, m.frame, strict=True))
    }
    idx = np.array(
        [rows[(int(a), int(b), int(c))] for a, b, c in zip(w.sequence, w.track_id, w.frame, strict=True)]
    )
    assert len(set(idx.tolist())) == len(w) > 500  # each frame once
    np.testing.assert_array_equal(w.det, m.det[idx])
    np.testing.assert_array_equal(w.gt, m.gt[idx])
    np.testing.assert_allclose(w.score, m.score[idx], atol=1e-6)  # float32 in the windows
