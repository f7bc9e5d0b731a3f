"""One frame of the per-axis filter (agents.kalman.axis_step) against the whole-window per-axis
filter (agents.kalman.peraxis.axis_filter) and the dense step, bit for bit.

The stepper is what env agents (``KalmanAgent.predict``) and the RL noise tuner run frame by
frame; its module docstring promises the bits of ``axis_filter``, in floats for one track and in
(N,) arrays for a batch. These tests hold it to that on every spec family the agents build.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agents.kalman import KFSpec, MotionModel, make_spec
from agents.kalman.axis_step import AxisStepper
from agents.kalman.filter import kf_filter
from agents.kalman.models import FIXED_NOISE, MONO_NOISE, spec_from_linear_gaussian
from agents.kalman.peraxis import axis_blocks, axis_filter
from kalpose_env.linear_gaussian import LinearGaussianModel

SPECS: dict[str, KFSpec] = {
    "cv-yaw0-mono-prediction": make_spec(MotionModel.named("cv", 0), MONO_NOISE, flip_mode="prediction"),
    "cv-yaw1-fixed-measurement": make_spec(MotionModel.named("cv", 1), FIXED_NOISE, flip_mode="measurement"),
    "ca-yaw2-mono-prediction": make_spec(MotionModel.named("ca", 2), MONO_NOISE, flip_mode="prediction"),
    "cv-no-angles": make_spec(MotionModel(1), MONO_NOISE, wrap_yaw=False, heading_flip=False),
    "true-prior": spec_from_linear_gaussian(LinearGaussianModel()),
}


def _windows(n: int = 40, t: int = 12, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mono-like windows: drifting positions at 5-60 m, random yaws with flips, misses, and a few
    windows without any detection (their tracks never start)."""
    rng = np.random.default_rng(seed)
    z = np.cumsum(rng.normal(scale=0.4, size=(n, t, 4)), axis=1)
    z[..., 2] += rng.uniform(5.0, 60.0, size=(n, 1))
    z[..., 3] = rng.uniform(-np.pi, np.pi, size=(n, 1)) + np.cumsum(rng.normal(scale=0.1, size=(n, t)), 1)
    z[..., 3] += np.where(rng.random((n, t)) < 0.15, np.pi, 0.0)
    det = rng.random((n, t)) > 0.3
    det[:3] = False
    return np.where(det[..., None], z, 0.0), det


def _reference(spec: KFSpec, z: np.ndarray, det: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Filtered poses (N, T, 4) and started (N, T) of the whole-window per-axis filter."""
    blocks = axis_blocks(spec)
    assert blocks is not None
    r = axis_filter(z, det, blocks, spec)
    x, _ = blocks.to_full(r.x, r.P)
    return spec.pose(x), r.started.T


@pytest.mark.parametrize("name", sorted(SPECS))
def test_batched_steps_equal_axis_filter_bit_for_bit(name: str) -> None:
    spec = SPECS[name]
    z, det = _windows()
    ref, started = _reference(spec, z, det)
    stepper = AxisStepper(spec)
    st = stepper.reset(len(z))
    for t in range(z.shape[1]):
        probe = stepper.probe(st, [z[:, t, a] for a in range(4)], det[:, t])
        pose = np.stack(stepper.step(st, probe), axis=1)
        s = started[:, t]
        np.testing.assert_array_equal(np.asarray(st.started, dtype=bool), s)
        np.testing.assert_array_equal(pose[s], ref[s, t])
        assert np.all(pose[~s] == 0.0)


@pytest.mark.parametrize("name", sorted(SPECS))
def test_one_track_in_floats_equals_the_batch(name: str) -> None:
    """The float path (one env: no array calls) gives the bits of the batched path."""
    spec = SPECS[name]
    z, det = _windows(n=12, seed=3)
    ref, started = _reference(spec, z, det)
    stepper = AxisStepper(spec)
    for w in range(len(z)):
        st = stepper.reset(None)
        for t in range(z.shape[1]):
            d = bool(det[w, t])
            probe = stepper.probe(st, z[w, t].tolist(), d)
            pose = stepper.step(st, probe)
            assert all(isinstance(v, float) for v in pose)
            assert bool(st.started) == bool(started[w, t])
            if started[w, t]:
                assert pose == ref[w, t].tolist(), (w, t)


def test_noise_multipliers_equal_a_scaled_spec() -> None:
    """Per-axis variance multipliers q, rho equal the filter of a spec with Q, R scaled so."""
    spec = SPECS["cv-yaw0-mono-prediction"]
    blocks = axis_blocks(spec)
    assert blocks is not None
    z, det = _windows(n=25, seed=5)
    q_axis = [1.5, 0.5, 2.0, 0.25]
    r_axis = [0.7, 1.3, 3.0, 0.4]
    stepper = AxisStepper(spec)
    st = stepper.reset(len(z))
    got = []
    for t in range(z.shape[1]):
        probe = stepper.probe(st, [z[:, t, a] for a in range(4)], det[:, t])
        qs = [np.full(len(z), v) for v in q_axis]
        rs = [np.full(len(z), v) for v in r_axis]
        got.append(np.stack(stepper.step(st, probe, qs, rs), axis=1))
    est = np.stack(got, axis=1)
    # the dense filter of the scaled spec: Q of each state by its axis's q, R (and its depth slope) by rho
    axes = np.zeros(spec.F.shape[0], dtype=int)
    for a, row in enumerate(blocks.index):
        axes[row[row >= 0]] = a
    qs_state = np.sqrt(np.asarray(q_axis))[axes]
    Q = spec.Q * np.outer(qs_state, qs_state)
    r_sd = np.sqrt(np.asarray(r_axis))
    R = spec.R * np.outer(r_sd, r_sd)
    r_depth = None if spec.r_depth is None else spec.r_depth * r_sd
    scaled = replace(spec, Q=Q, R=R, r_depth=r_depth)
    dense = kf_filter(z, det, scaled, share_cov=False)
    s = dense.started
    d = np.abs(est[s] - scaled.pose(dense.x)[s])
    d[:, 3] = np.abs(np.mod(d[:, 3] + np.pi, 2 * np.pi) - np.pi)
    assert float(d.max()) < 1e-9


def test_reset_where_restarts_only_the_masked_tracks() -> None:
    spec = SPECS["cv-yaw0-mono-prediction"]
    z, det = _windows(n=10, seed=7)
    stepper = AxisStepper(spec)
    st = stepper.reset(10)
    for t in range(5):
        stepper.step(st, stepper.probe(st, [z[:, t, a] for a in range(4)], det[:, t]))
    before = st.copy()
    mask = np.zeros(10, dtype=bool)
    mask[[1, 4]] = True
    stepper.reset_where(st, mask)
    fresh = stepper.reset(10)
    for a in range(len(st.x)):
        for i in range(len(st.x[a])):
            np.testing.assert_array_equal(st.x[a][i][mask], fresh.x[a][i][mask])
            np.testing.assert_array_equal(st.x[a][i][~mask], before.x[a][i][~mask])
    assert not np.asarray(st.started)[mask].any()


def test_a_spec_that_does_not_split_is_refused() -> None:
    spec = SPECS["cv-yaw0-mono-prediction"]
    F = spec.F.copy()
    F[0, 2] = 0.01  # x moves with z: no per-axis blocks
    coupled = replace(spec, F=F)
    with pytest.raises(ValueError, match="per-axis"):
        AxisStepper(coupled)
