"""The windows dataset: shapes, determinism, gaps, mean substitution, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from kalpose_env.detectors import GaussianDetector
from kalpose_env.tracks import Track, split_at_gaps
from kalpose_env.windows import WindowsConfig, build_windows, cut_windows, mean_substitute


def _track(n: int, start: int = 0, tid: int = 0) -> Track:
    frames = np.arange(start, start + n)
    gt = np.stack([np.zeros(n), np.ones(n), 10.0 + frames, np.zeros(n)], axis=1)
    return Track(0, tid, frames, gt, np.zeros(n, np.int64), np.zeros(n), np.ones((n, 3)))


def test_linear_gaussian_shapes_and_model() -> None:
    ds = build_windows("linear-gaussian", split="subval", n_tracks=50)
    assert ds.gt.shape == (50, 20, 4) and ds.meas.shape == (50, 20, 4)
    assert ds.detected.shape == (50, 20) and ds.detected.all()
    assert ds.depth.shape == (50, 20) and ds.occlusion.dtype == np.int8
    assert ds.dims.shape == (50, 20, 3)
    assert ds.model is not None and ds.model.F.shape == (7, 7) and ds.model.H.shape == (4, 7)
    np.testing.assert_allclose(ds.depth, ds.gt[..., 2])
    # measurement noise matches the model's R
    resid = (ds.meas - ds.gt).reshape(-1, 4)
    np.testing.assert_allclose(resid.std(axis=0), ds.model.meas_std, rtol=0.1)


def test_deterministic_for_seed_and_arrays_read_only() -> None:
    a = build_windows("linear-gaussian", split="subtrain", seed=3, n_tracks=30)
    from kalpose_env.windows import _CACHE

    _CACHE.clear()
    b = build_windows("linear-gaussian", split="subtrain", seed=3, n_tracks=30)
    c = build_windows("linear-gaussian", split="subtrain", seed=4, n_tracks=30)
    assert a is not b
    np.testing.assert_array_equal(a.meas, b.meas)
    assert not np.allclose(a.meas, c.meas)
    with pytest.raises(ValueError):
        a.meas[0, 0, 0] = 1.0


def test_cut_windows_stride_and_gaps() -> None:
    frames = np.array([0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12, 13])
    n = len(frames)
    pieces = split_at_gaps(0, 5, frames, np.ones((n, 4)), np.zeros(n, np.int64), np.zeros(n), np.ones((n, 3)))
    assert [len(p) for p in pieces] == [6, 7]
    dets = GaussianDetector().detect(pieces, seed=0)
    ds = cut_windows(pieces, dets, window=5, stride=1, config=WindowsConfig())
    assert ds.n_windows == (6 - 5 + 1) + (7 - 5 + 1)
    # no window spans the missing frame 6
    for i in range(ds.n_windows):
        assert not (ds.first_frame[i] <= 6 < ds.first_frame[i] + 5)
    ds2 = cut_windows(pieces, dets, window=3, stride=2, config=WindowsConfig())
    np.testing.assert_array_equal(ds2.first_frame, [0, 2, 7, 9, 11])


def test_reversed_and_subset() -> None:
    tr = [_track(25)]
    ds = cut_windows(tr, GaussianDetector().detect(tr, 0), 20, 1, WindowsConfig())
    rev = ds.reversed()
    np.testing.assert_array_equal(rev.gt[:, 0], ds.gt[:, -1])
    np.testing.assert_array_equal(rev.reversed().meas, ds.meas)
    sub = ds.subset([1, 3])
    assert sub.n_windows == 2 and sub.first_frame.tolist() == [1, 3]


def test_mean_substitution_paper_rule_and_angles() -> None:
    meas = np.array([[[1.0, 2.0, 10.0, np.pi - 0.1], [0.0, 0.0, 0.0, 0.0], [3.0, 4.0, 20.0, -np.pi + 0.1]]])
    det = np.array([[True, False, True]])
    out = mean_substitute(meas, det)
    np.testing.assert_allclose(out[0, 1, :3], [2.0, 3.0, 15.0])
    assert abs(abs(out[0, 1, 3]) - np.pi) < 1e-9  # circular mean of ±(π-0.1) is π, not 0
    np.testing.assert_array_equal(out[0, [0, 2]], meas[0, [0, 2]])
    none = mean_substitute(meas, np.zeros((1, 3), bool))
    assert np.all(none == 0.0)


def test_bad_names_list_valid_ones() -> None:
    with pytest.raises(ValueError, match="valid sources: synthetic, linear-gaussian, kitti"):
        build_windows("nope")
    with pytest.raises(ValueError, match="valid detectors: gaussian, mono, file"):
        build_windows("linear-gaussian", detector="lidar")
    with pytest.raises(ValueError, match="valid splits: subtrain, subval, all"):
        build_windows("linear-gaussian", split="test")
    with pytest.raises(ValueError, match="window must be >= 1"):
        cut_windows([_track(5)], GaussianDetector().detect([_track(5)], 0), 0, 1, WindowsConfig())
    with pytest.raises(ValueError, match="empty"):
        cut_windows([_track(5)], GaussianDetector().detect([_track(5)], 0), 20, 1, WindowsConfig())


def test_unknown_options_raise_type_error_naming_them() -> None:
    with pytest.raises(TypeError, match="unexpected keyword argument 'spilt'"):
        build_windows("linear-gaussian", spilt="subval", n_tracks=10)
    with pytest.raises(TypeError, match=r"unexpected keyword argument 'sequnces'.*valid windows options"):
        build_windows("synthetic", sequnces=[1])


def test_sequence_indices_are_validated() -> None:
    with pytest.raises(ValueError, match=r"no sequence 99 in the synthetic source \(valid indices: 0 … 20\)"):
        build_windows("synthetic", sequences=[99])
    with pytest.raises(ValueError, match="no sequence -1 in the kitti source"):
        build_windows("kitti", detector="gaussian", sequences=[-1])
    with pytest.raises(TypeError, match=r"sequences: indices must be integers, got 1\.5"):
        build_windows("synthetic", sequences=[1.5])
    with pytest.raises(ValueError, match="listed twice"):
        build_windows("synthetic", sequences=[1, 1])
    with pytest.raises(ValueError, match="empty"):
        build_windows("synthetic", sequences=[])
    with pytest.raises(ValueError, match="linear-gaussian source has no sequences"):
        build_windows("linear-gaussian", sequences=[1], n_tracks=10)
    ds = build_windows("synthetic", sequences=[20])
    assert set(ds.sequence.tolist()) == {20}
