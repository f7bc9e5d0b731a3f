"""Detector models: determinism, shapes, the mono calibration against real errors, its error model."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from kalpose_env import calibration
from kalpose_env.calibration import (
    REAL_TABLE,
    calibration_table,
    compare_to_target,
    format_calibration,
)
from kalpose_env.detectors import (
    GaussianDetector,
    MonoDetector,
    ar1_unit,
    renewal_index,
)
from kalpose_env.geometry import YAW, Z, angle_diff
from kalpose_env.kitti import load_kitti_tracks
from kalpose_env.tracks import Track
from kalpose_env.windows import make_detector


@pytest.fixture(scope="module")
def kitti_tracks(kitti_root: Path) -> list[Track]:
    return load_kitti_tracks(kitti_root, range(21))


def straight_tracks(
    n: int,
    length: int,
    depth: float,
    occlusion: int = 0,
    truncation: float = 0.0,
    x: float = 2.0,
    sequence: int = 0,
) -> list[Track]:
    """``n`` cars at a constant depth, driving slowly across, with fixed occlusion/truncation."""
    tracks = []
    for i in range(n):
        gt = np.zeros((length, 4))
        gt[:, 0] = x + 0.05 * np.arange(length)
        gt[:, 1] = 1.6
        gt[:, 2] = depth
        gt[:, 3] = -1.5 + 0.001 * i
        tracks.append(
            Track(
                sequence=sequence,
                track_id=i,
                frames=np.arange(length, dtype=np.int64),
                gt=gt,
                occlusion=np.full(length, occlusion, dtype=np.int64),
                truncation=np.full(length, truncation),
                dims=np.tile([1.5, 1.6, 3.9], (length, 1)),
            )
        )
    return tracks


def errors(tracks: list[Track], dets: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    out = []
    for t, (m, _) in zip(tracks, dets, strict=True):
        e = m - t.gt
        e[:, YAW] = angle_diff(m[:, YAW], t.gt[:, YAW])
        out.append(e)
    return np.concatenate(out)


def lag1_autocorr(series: list[np.ndarray], valid: list[np.ndarray]) -> float:
    """Pooled lag-1 autocorrelation within tracks over consecutive pairs of valid frames."""
    a, b = [], []
    for s, v in zip(series, valid, strict=True):
        ok = v[1:] & v[:-1]
        a.append(s[:-1][ok])
        b.append(s[1:][ok])
    return float(np.corrcoef(np.concatenate(a), np.concatenate(b))[0, 1])


# ---------------------------------------------------------------------------------------------
# determinism, shapes, independence


@pytest.mark.parametrize("det", [MonoDetector(), GaussianDetector()], ids=["mono", "gaussian"])
def test_deterministic_shapes_and_per_track_independence(
    det: MonoDetector | GaussianDetector, kitti_tracks: list[Track]
) -> None:
    tracks = kitti_tracks[:40]
    a = det.detect(tracks, 7)
    b = det.detect(tracks, 7)
    c = det.detect(tracks, 8)
    assert len(a) == len(tracks)
    for t, (m, d), (m2, d2) in zip(tracks, a, b, strict=True):
        assert m.shape == (len(t), 4) and m.dtype == np.float64
        assert d.shape == (len(t),) and d.dtype == np.bool_
        assert np.all(np.isfinite(m))
        assert np.all(m[:, YAW] >= -np.pi) and np.all(m[:, YAW] < np.pi)
        np.testing.assert_array_equal(m, m2)
        np.testing.assert_array_equal(d, d2)
        assert np.all(m[~d] == 0.0)
    assert not np.array_equal(np.concatenate([m for m, _ in a]), np.concatenate([m for m, _ in c]))
    # a track's measurements do not depend on which other tracks are measured with it
    for i in (0, 17, 39):
        ((alone_m, alone_d),) = det.detect([tracks[i]], 7)
        np.testing.assert_array_equal(alone_m, a[i][0])
        np.testing.assert_array_equal(alone_d, a[i][1])
    shuffled = det.detect(tracks[::-1], 7)[::-1]
    for (m, d), (m2, d2) in zip(a, shuffled, strict=True):
        np.testing.assert_array_equal(m, m2)
        np.testing.assert_array_equal(d, d2)


def test_mono_is_fast_on_all_kitti_tracks(kitti_tracks: list[Track]) -> None:
    det = MonoDetector()
    det.detect(kitti_tracks[:5], 0)  # warm-up
    t0 = time.perf_counter()
    out = det.detect(kitti_tracks, 0)
    assert time.perf_counter() - t0 < 1.0  # 581 tracks, 27,300 frames (≈0.15 s here)
    assert sum(len(d) for _, d in out) == 27300


def test_mono_handles_degenerate_tracks() -> None:
    one = straight_tracks(1, 1, 12.0)
    ((m, d),) = MonoDetector().detect(one, 0)
    assert m.shape == (1, 4) and d.shape == (1,)
    behind = straight_tracks(1, 30, -0.2, truncation=1.0)  # a KITTI label has z = -0.18
    ((m, d),) = MonoDetector().detect(behind, 0)
    assert np.all(np.isfinite(m))


def test_mono_constructor_validates_and_accepts_lists() -> None:
    det = make_detector("mono", "kitti", None, detector_kwargs={"recall_occlusion": [1.0, 0.9, 0.5, 0.2]})
    assert isinstance(det, MonoDetector)
    assert det.recall_occlusion == (1.0, 0.9, 0.5, 0.2)
    hash(det)  # still hashable
    assert det.name == "mono"
    with pytest.raises(ValueError, match="depth knot"):
        MonoDetector(depth_rel_std=(0.1, 0.2))
    with pytest.raises(ValueError, match="error_correlation"):
        MonoDetector(error_correlation=1.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        MonoDetector(flip_prob=-0.1)
    with pytest.raises(ValueError, match="persistence"):
        MonoDetector(state_persistence=1.0)


# ---------------------------------------------------------------------------------------------
# calibration against data/mono_detector_stats.md (the real assertion of the model)


@pytest.mark.parametrize("seed", [0, 1])
def test_mono_calibration_targets_pass_on_kitti(kitti_tracks: list[Track], seed: int) -> None:
    sim = calibration_table(kitti_tracks, MonoDetector(), seed)
    assert [r["bin"] for r in sim] == [r["bin"] for r in REAL_TABLE]
    assert sim[-1]["gt_cars"] == 27300
    checks = compare_to_target(sim, REAL_TABLE)
    assert len(checks) == 4 * 6
    failed = [c for c in checks if not c["passed"]]
    assert not failed, format_calibration(sim, REAL_TABLE)
    # the error shape beyond the targets: far-range bias, heavy tails, recall falling with depth
    far, near = sim[4], sim[0]
    assert far["mean_dz"] < -0.5
    assert far["recall_vis"] < sim[3]["recall_vis"] < sim[1]["recall_vis"]
    assert near["recall_all"] < 0.6 < near["recall_vis"]  # truncated cars at the image border
    for row in sim[:5]:
        assert row["std_dz"] > 1.4 * row["med_abs_dz"]  # heavy tails (Gaussian: 1.48)


def test_compare_to_target_and_report() -> None:
    real = [dict(r) for r in REAL_TABLE]
    assert all(c["passed"] for c in compare_to_target(real, REAL_TABLE))
    off = [dict(r) for r in REAL_TABLE]
    off[4]["med_abs_dz"] = REAL_TABLE[4]["med_abs_dz"] * 1.3
    off[1]["recall_vis"] = REAL_TABLE[1]["recall_vis"] - 0.11
    off[2]["frac_abs_dyaw_gt_90"] = REAL_TABLE[2]["frac_abs_dyaw_gt_90"] + 0.03
    off[3]["med_abs_dx"] = REAL_TABLE[3]["med_abs_dx"] * 0.8  # within 25 %
    failed = {(c["bin"], c["metric"]) for c in compare_to_target(off) if not c["passed"]}
    assert failed == {
        ("40+ m", "med_abs_dz"),
        ("10–20 m", "recall_vis"),
        ("20–30 m", "frac_abs_dyaw_gt_90"),
    }
    text = format_calibration(off, REAL_TABLE)
    assert "FAIL" in text and "21/24 targets pass" in text
    assert "| 40+ m |" in text


def test_calibrate_main_prints_table(kitti_root: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert calibration.main(["--source", "kitti", "--seed", "0", "--kitti-root", str(kitti_root)]) == 0
    out = capsys.readouterr().out
    assert "24/24 targets pass" in out
    assert "med abs dz" in out and "recall vis" in out


# ---------------------------------------------------------------------------------------------
# the error model


@pytest.mark.parametrize("rho", [0.7, 0.4, 0.0])
def test_depth_errors_are_temporally_correlated_as_parameterised(rho: float) -> None:
    tracks = straight_tracks(60, 100, 20.0)
    det = MonoDetector(error_correlation=rho, tail_prob=0.0)
    dets = det.detect(tracks, 3)
    res = [m[:, Z] / t.gt[:, Z] - 1.0 for t, (m, _) in zip(tracks, dets, strict=True)]
    r = lag1_autocorr(res, [d for _, d in dets])
    assert r == pytest.approx(rho, abs=0.05)
    # with the heavy-tail state on (defaults) the residual autocorrelation is still ≈ rho
    dets = replace(det, tail_prob=MonoDetector().tail_prob).detect(tracks, 3)
    res = [m[:, Z] / t.gt[:, Z] - 1.0 for t, (m, _) in zip(tracks, dets, strict=True)]
    assert lag1_autocorr(res, [d for _, d in dets]) == pytest.approx(rho, abs=0.1)


def test_default_mono_is_temporally_correlated_on_kitti(kitti_tracks: list[Track]) -> None:
    det = MonoDetector()
    assert 0.5 <= det.error_correlation <= 0.8
    dets = det.detect(kitti_tracks, 0)
    vis = [(t.occlusion == 0) & (t.truncation == 0) for t in kitti_tracks]
    res = [m[:, Z] / t.gt[:, Z] - 1.0 for t, (m, _) in zip(kitti_tracks, dets, strict=True)]
    valid = [d & v for (_, d), v in zip(dets, vis, strict=True)]
    assert lag1_autocorr(res, valid) == pytest.approx(det.error_correlation, abs=0.1)


def test_discrete_states_are_persistent_markov_chains_with_right_fractions() -> None:
    det = MonoDetector()
    tracks = straight_tracks(200, 100, 55.0)  # recall ≈ 0.5 here
    dets = det.detect(tracks, 5)
    detected = np.stack([d for _, d in dets])
    p = float(det.recall(np.array([55.0]), [0], np.array([0.0]))[0])
    assert detected.mean() == pytest.approx(p, abs=0.02)
    lam = det.state_persistence
    miss, nxt = ~detected[:, :-1], ~detected[:, 1:]
    # P(miss_t | miss_{t-1}) = λ + (1 - λ)(1 - p)
    assert nxt[miss].mean() == pytest.approx(lam + (1 - lam) * (1 - p), abs=0.02)
    # the yaw mode, on near cars that are always detected (recall 0.99 at 15 m)
    near = straight_tracks(200, 100, 15.0, sequence=2)
    near_dets = det.detect(near, 5)
    flips = np.stack(
        [
            np.abs(angle_diff(m[:, YAW], t.gt[:, YAW])) > np.deg2rad(160)
            for t, (m, _) in zip(near, near_dets, strict=True)
        ]
    )
    both = np.stack([d[1:] & d[:-1] for _, d in near_dets])
    assert flips[np.stack([d for _, d in near_dets])].mean() == pytest.approx(det.flip_prob, abs=0.006)
    f0, f1 = flips[:, :-1], flips[:, 1:]
    lam_y = det.yaw_mode_persistence
    assert f1[f0 & both].mean() == pytest.approx(lam_y + (1 - lam_y) * det.flip_prob, abs=0.06)
    # with no persistence, states are independent from frame to frame
    dets0 = replace(det, state_persistence=0.0).detect(tracks, 5)
    miss0 = ~np.stack([d for _, d in dets0])
    assert miss0[:, 1:][miss0[:, :-1]].mean() == pytest.approx(1 - p, abs=0.02)


def test_recall_follows_marginal_when_car_becomes_truncated() -> None:
    # the sticky latent uniform keeps runs but never lags the marginal: truncated frames are
    # missed at their own rate from the first truncated frame on
    tracks = straight_tracks(400, 20, 8.0)
    for t in tracks:
        t.truncation[10:] = 1.0
    det = MonoDetector()
    detected = np.stack([d for _, d in det.detect(tracks, 2)])
    p_trunc = float(det.recall(np.array([8.0]), [0], np.array([1.0]))[0])
    assert detected[:, 10].mean() == pytest.approx(p_trunc, abs=0.04)
    assert detected[:, :10].mean() > 0.85


def test_occluded_cars_have_larger_errors_and_lower_recall() -> None:
    det = MonoDetector()
    vis = straight_tracks(100, 60, 25.0, occlusion=0)
    occ = straight_tracks(100, 60, 25.0, occlusion=2, sequence=1)
    dv, do = det.detect(vis, 0), det.detect(occ, 0)
    ev, eo = errors(vis, dv), errors(occ, do)
    mv = np.concatenate([d for _, d in dv])
    mo = np.concatenate([d for _, d in do])
    assert mo.mean() < mv.mean() - 0.2
    for k in range(3):  # dx, dy, dz
        assert np.median(np.abs(eo[mo, k])) > 1.4 * np.median(np.abs(ev[mv, k]))
    core_v = np.abs(ev[mv, YAW])[np.abs(ev[mv, YAW]) < np.deg2rad(20)]
    core_o = np.abs(eo[mo, YAW])[np.abs(eo[mo, YAW]) < np.deg2rad(20)]
    assert np.median(core_o) > 1.4 * np.median(core_v)


def test_depth_bias_negative_beyond_40m_and_errors_grow_with_depth() -> None:
    det = MonoDetector()
    med_abs = []
    for depth in (8.0, 25.0, 50.0):
        tracks = straight_tracks(100, 50, depth)
        dets = det.detect(tracks, 1)
        e = errors(tracks, dets)[np.concatenate([d for _, d in dets])]
        rel = e[:, Z] / depth
        med_abs.append(np.median(np.abs(e[:, Z])))
        if depth > 40:
            assert np.median(rel) == pytest.approx(-0.03, abs=0.008)
            assert np.mean(rel) < -0.02
        else:
            assert abs(np.median(rel)) < 0.02
    assert med_abs[0] < med_abs[1] < med_abs[2]


def test_flips_are_heading_flips_and_outliers_lie_between() -> None:
    det = MonoDetector()
    tracks = straight_tracks(200, 50, 20.0)
    dets = det.detect(tracks, 4)
    e = errors(tracks, dets)[np.concatenate([d for _, d in dets])]
    ad = np.abs(e[:, YAW])
    flipped = ad > np.pi / 2
    # a flipped measurement is the true heading + π up to the small core noise
    resid = np.abs(angle_diff(e[flipped, YAW], np.full(flipped.sum(), np.pi)))
    assert np.median(np.degrees(resid)) < 3.0
    assert (ad > np.deg2rad(160)).mean() == pytest.approx(det.flip_prob, abs=0.008)
    mid = (ad > np.deg2rad(20)) & (ad < np.deg2rad(160))
    assert mid.mean() == pytest.approx(det.outlier_prob, abs=0.006)
    assert np.degrees(np.median(ad)) == pytest.approx(1.5, abs=0.5)


def test_gaussian_detector_noise_matches_std() -> None:
    std = (0.3, 0.1, 1.0, 0.05)
    det = GaussianDetector(std=std)
    tracks = straight_tracks(100, 100, 20.0)
    dets = det.detect(tracks, 0)
    assert all(d.all() for _, d in dets)
    e = errors(tracks, dets)
    np.testing.assert_allclose(e.std(axis=0), std, rtol=0.03)
    np.testing.assert_allclose(e.mean(axis=0), 0.0, atol=0.02)
    unwrapped = GaussianDetector(std=(0.0, 0.0, 0.0, 1.0), wrap_yaw=False)
    t = straight_tracks(1, 2000, 20.0)
    t[0].gt[:, YAW] = 3.1
    ((m, _),) = unwrapped.detect(t, 0)
    assert m[:, YAW].max() > np.pi  # left unwrapped for the linear-gaussian source
    with pytest.raises(ValueError):
        GaussianDetector(std=(0.1, 0.1, -1.0, 0.1)).detect(t, 0)


# ---------------------------------------------------------------------------------------------
# helpers cross-checked against their textbook loops


@pytest.mark.parametrize("rho", [0.0, 0.3, 0.8, -0.5])
def test_ar1_scan_matches_the_recursion(rho: float) -> None:
    w = np.random.default_rng(0).standard_normal((300, 3))
    ref = np.empty_like(w)
    ref[0] = w[0]
    for t in range(1, len(w)):
        ref[t] = rho * ref[t - 1] + np.sqrt(1 - rho**2) * w[t]
    np.testing.assert_allclose(ar1_unit(w, rho), ref, atol=1e-12)
    long = ar1_unit(np.random.default_rng(1).standard_normal((20000, 1)), rho)[:, 0]
    assert long.std() == pytest.approx(1.0, abs=0.05)


def test_renewal_index_matches_the_sticky_loop() -> None:
    u = np.random.default_rng(0).random(500)
    idx = renewal_index(u, 0.6)
    last = 0
    for t in range(len(u)):
        if t == 0 or u[t] >= 0.6:
            last = t
        assert idx[t] == last
