"""The mono detector's hidden per-frame states: the measurements stay bit for bit what they were,
the states explain the measurements (the error model normalises them to a unit AR(1)), and
they line up with any subset or reversal of the windows."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from kalpose_env.detectors import YAW_CORE, YAW_FLIP, YAW_OUTLIER, MonoDetector
from kalpose_env.geometry import YAW, wrap_angle
from kalpose_env.hidden_states import hidden_windows
from kalpose_env.windows import _PER_WINDOW, WindowsDataset, build_windows, make_tracks

#: sha256 over every window array (name, dtype, bytes) of these datasets, recorded with the
#: detector as it was before it could return its hidden states (commit 06571b7).
HASHES = {
    "kitti": (1556, "a7cec3c3cbe56d0cdc26496995a7a8b8637f05ec8f88b8731b7fcc4e180cf65c"),
    "synthetic": (895, "2bb9e04add30e2e9b8fc2023531db05fc5a7edea80cda350fd5fc21bc0be5657"),
}


#: The window arrays the hashes were recorded over (``score`` came later and has its own tests).
HASHED = tuple(name for name in _PER_WINDOW if name != "score")


def windows_hash(ds: WindowsDataset) -> str:
    h = hashlib.sha256()
    for name in HASHED:
        a = np.ascontiguousarray(getattr(ds, name))
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(a.tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def kitti_ds() -> WindowsDataset:
    return build_windows("kitti", "mono", split="all", seed=0, sequences=[1, 4])


@pytest.mark.parametrize("source", ["kitti", "synthetic"])
def test_windows_are_bit_identical_to_before(source: str, kitti_ds: WindowsDataset) -> None:
    ds = (
        kitti_ds
        if source == "kitti"
        else build_windows(source, "mono", split="all", seed=0, sequences=[1, 4])
    )
    n, digest = HASHES[source]
    assert ds.n_windows == n
    assert windows_hash(ds) == digest


def test_states_come_from_the_same_draws_as_the_measurements(kitti_ds: WindowsDataset) -> None:
    from kalpose_env.kitti import load_kitti_tracks
    from kalpose_env.paths import kitti_root

    det = MonoDetector()
    for tr in load_kitti_tracks(kitti_root(), [4])[:5]:
        meas, detected = det.detect_track(tr, 0)
        m2, d2, hid = det.detect_track_with_states(tr, 0)
        np.testing.assert_array_equal(meas, m2)
        np.testing.assert_array_equal(detected, d2)
        h2 = det.hidden_track(tr, 0)
        np.testing.assert_array_equal(hid.error_scale, h2.error_scale)
        np.testing.assert_array_equal(hid.yaw_offset, h2.yaw_offset)


def _once(ds: WindowsDataset, mask: np.ndarray, lag: int = 0) -> np.ndarray:
    """Index (window, frame) of each track frame where ``mask`` holds, once (windows overlap)."""
    w, k = np.nonzero(mask)
    key = np.stack([ds.sequence[w], ds.track[w], ds.first_frame[w] + k], axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    return np.stack([w[first], k[first]])


def test_error_model_and_states_normalise_the_errors_to_a_unit_ar1() -> None:
    """(meas − gt − mean) / std with the detector's error model at the true pose and the hidden
    error scale: unit variance on every axis (tail frames too: without the state they would
    have 2.8²) and lag-1 correlation ρ; the yaw after removing the hidden flip / outlier offset
    the same. Every track frame counted once, all 21 KITTI sequences."""
    ds = build_windows("kitti", "mono", split="all", seed=0)
    hid = hidden_windows(ds)
    mean, std = hid.detector.error_model(ds.gt, ds.dims[..., 0], hid.fx, hid.error_scale)
    e = ds.meas - ds.gt - mean
    e[..., YAW] = wrap_angle(ds.meas[..., YAW] - ds.gt[..., YAW] - hid.yaw_offset)
    v = e / std
    det = np.asarray(ds.detected)
    w, k = _once(ds, det)
    tail = hid.tail[w, k]
    assert 0.05 < tail.mean() < 0.09
    pair = np.zeros_like(det)
    pair[:, :-1] = det[:, :-1] & det[:, 1:]
    pw, pk = _once(ds, pair)
    rho = hid.detector.error_correlation
    for a in range(4):
        va = v[w, k, a]
        assert abs(np.var(va) - 1.0) < 0.05, (a, np.var(va))
        assert abs(np.var(va[tail]) - 1.0) < 0.15, (a, np.var(va[tail]))
        r = np.corrcoef(v[pw, pk, a], v[pw, pk + 1, a])[0, 1]
        assert abs(r - rho) < 0.03, (a, r)
    # a tail frame's error scale includes the tail multiplier
    assert np.all(hid.error_scale[hid.tail] >= hid.detector.tail_scale - 1e-12)
    # modes and offsets agree; flips are the measurements' θ + π
    flip, out, core = hid.yaw_mode == YAW_FLIP, hid.yaw_mode == YAW_OUTLIER, hid.yaw_mode == YAW_CORE
    assert np.all(hid.yaw_offset[flip] == np.pi) and np.all(hid.yaw_offset[core] == 0.0)
    lo, hi = np.deg2rad(hid.detector.outlier_range_deg)
    assert np.all((np.abs(hid.yaw_offset[out]) >= lo) & (np.abs(hid.yaw_offset[out]) <= hi))
    raw = np.abs(wrap_angle(ds.meas[..., YAW] - ds.gt[..., YAW]))
    assert np.all(raw[flip & det] > np.pi / 2)


def test_states_follow_subsets_and_reversal(kitti_ds: WindowsDataset) -> None:
    full = hidden_windows(kitti_ds)
    idx = np.array([5, 1, 900, 1555, 42])
    sub = hidden_windows(kitti_ds.subset(idx))
    rev = hidden_windows(kitti_ds.subset(idx).reversed())
    for name in ("tail", "error_scale", "yaw_mode", "yaw_offset", "fx"):
        np.testing.assert_array_equal(getattr(sub, name), getattr(full, name)[idx])
        np.testing.assert_array_equal(getattr(rev, name), getattr(full, name)[idx][:, ::-1])


def test_states_of_a_fresh_detector_draw_are_its_own() -> None:
    # detector_seed measures the same tracks afresh: the states must be those of that draw
    a = build_windows("kitti", "mono", split="all", seed=0, sequences=[1], detector_seed=10_001)
    b = build_windows("kitti", "mono", split="all", seed=0, sequences=[1])
    ha, hb = hidden_windows(a), hidden_windows(b)
    assert not np.array_equal(ha.error_scale, hb.error_scale)
    det = MonoDetector()
    tracks = [t for t in make_tracks("kitti", "all", 0, 20, sequences=[1])[0] if len(t) >= 20]
    want = det.hidden_track(tracks[0], 10_001).error_scale[:20]
    np.testing.assert_array_equal(ha.error_scale[0], want)


def test_edited_or_foreign_windows_are_refused(kitti_ds: WindowsDataset) -> None:
    from dataclasses import replace

    edited = replace(kitti_ds, meas=kitti_ds.meas + 1e-9)
    with pytest.raises(ValueError, match="rebuilt measurements differ"):
        hidden_windows(edited)
    lg = build_windows("linear-gaussian", split="subval", n_tracks=20)
    with pytest.raises(ValueError, match="simulated mono detector only"):
        hidden_windows(lg)
