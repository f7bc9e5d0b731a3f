"""The exact per-axis filter and smoother (agents.kalman.peraxis) against the dense (d, d) path and
against filterpy / pykalman.

The per-axis engine replaced the dense one in every model-based KF / RTS agent; these tests hold
it to the dense path to 1e-10 on every spec family the agents build (CV / CA, every yaw order,
fixed and depth-dependent R, both heading-flip modes, with and without yaw wrapping, the exact
prior of kf-true), on the outputs the agents return *and* on the covariances, innovation
variances and log-likelihoods, and check the cases that must stay on the dense path.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents import make_agent
from agents.kalman import KFNoise, KFSpec, MotionModel, kf_filter, make_spec, rts_smooth
from agents.kalman.estimate import estimate_poses, spec_blocks
from agents.kalman.models import FIXED_NOISE, MONO_NOISE, spec_from_linear_gaussian
from agents.kalman.peraxis import axis_blocks, axis_estimate, axis_filter, axis_smooth
from kalpose_env.linear_gaussian import LinearGaussianModel

TOL = 1e-10


def _windows(n: int = 200, t: int = 15, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mono-like windows: drifting positions at 5–60 m depth, random yaws (flips happen), misses,
    a few NaN frames and a few windows without any detection."""
    rng = np.random.default_rng(seed)
    z = np.cumsum(rng.normal(scale=0.4, size=(n, t, 4)), axis=1)
    z[..., 2] += rng.uniform(5.0, 60.0, size=(n, 1))
    z[..., 3] = rng.uniform(-np.pi, np.pi, size=(n, 1)) + np.cumsum(rng.normal(scale=0.1, size=(n, t)), 1)
    flip = rng.random((n, t)) < 0.15
    z[..., 3] += np.where(flip, np.pi, 0.0)
    det = rng.random((n, t)) > 0.3
    z[rng.random((n, t)) < 0.03, 1] = np.nan
    det[:5] = False
    return z, det


def _yaw_aware_diff(a: np.ndarray, b: np.ndarray) -> float:
    d = np.abs(a - b)
    d[..., 3] = np.abs(np.mod(a[..., 3] - b[..., 3] + np.pi, 2 * np.pi) - np.pi)
    return float(np.max(d))


SPECS: dict[str, KFSpec] = {
    f"{model}-yaw{yo}-{'mono' if noise is MONO_NOISE else 'fixed'}-{mode}": make_spec(
        MotionModel.named(model, yo), noise, flip_mode=mode
    )
    for model in ("cv", "ca")
    for yo in (0, 1, 2)
    for noise in (MONO_NOISE, FIXED_NOISE)
    for mode in ("prediction", "measurement")
}
SPECS["cv-no-angles"] = make_spec(MotionModel(1), MONO_NOISE, wrap_yaw=False, heading_flip=False)
SPECS["true-prior"] = spec_from_linear_gaussian(LinearGaussianModel())
SPECS["prior-depth-R"] = KFSpec(
    F=SPECS["true-prior"].F,
    H=SPECS["true-prior"].H,
    Q=SPECS["true-prior"].Q,
    R=np.diag([0.04, 0.01, 0.09, 0.01]),
    r_depth=np.array([0.01, 0.002, 0.05, 0.0]),
    m0=np.r_[0.0, 0.0, 20.0, 0.0, 0.0, 0.0, 0.0],
    P0=np.diag([4.0, 1.0, 25.0, 1.0, 4.0, 1.0, 4.0]),
    wrap_yaw=True,
    heading_flip=True,
)


@pytest.mark.parametrize("name", sorted(SPECS))
@pytest.mark.parametrize("smoother", [False, True])
def test_estimates_equal_the_dense_path(name: str, smoother: bool) -> None:
    spec = SPECS[name]
    assert spec_blocks(spec) is not None, "every agent spec family splits per axis"
    z, det = _windows()
    fast = estimate_poses(spec, z, det, smoother=smoother)
    dense = estimate_poses(spec, z, det, smoother=smoother, engine="dense")
    assert np.array_equal(np.isnan(fast), np.isnan(dense))
    assert _yaw_aware_diff(fast, dense) < TOL


@pytest.mark.parametrize("name", ["cv-yaw0-mono-prediction", "ca-yaw2-mono-measurement", "prior-depth-R"])
def test_filter_internals_equal_the_dense_filter(name: str) -> None:
    """Means, covariances (zero between blocks), S, log-likelihoods, flips and smoothed means."""
    spec = SPECS[name]
    z, det = _windows(seed=4)
    dense = kf_filter(z, det, spec, share_cov=False)
    clean = np.where(det[..., None] & np.all(np.isfinite(z), -1, keepdims=True), z, 0.0)
    valid = det & np.all(np.isfinite(z), -1)
    blocks = axis_blocks(spec)
    assert blocks is not None
    r = axis_filter(clean, valid, blocks, spec)
    st = r.started.T
    np.testing.assert_array_equal(st, dense.started)
    np.testing.assert_array_equal(r.updated.T, dense.updated)
    np.testing.assert_array_equal(r.initialised.T, dense.initialised)
    np.testing.assert_array_equal(r.flipped.T, dense.flipped)
    x, P = blocks.to_full(r.x, r.P)
    xp, Pp = blocks.to_full(r.x_prior, r.P_prior)
    assert P is not None and Pp is not None
    assert _yaw_aware_diff(x[st][:, :4], dense.x[st][:, :4]) < TOL
    assert np.max(np.abs(x[st] - dense.x[st])[:, 4:]) < TOL
    assert np.max(np.abs(P[st] - dense.P[st])) < TOL
    later = st & ~dense.initialised  # the prior exists from a track's second frame on
    assert np.max(np.abs(Pp[later] - dense.P_prior[later])) < TOL
    assert _yaw_aware_diff(xp[later][:, :4], dense.x_prior[later][:, :4]) < TOL  # after flip turns
    upd = dense.updated
    S = np.transpose(r.S, (2, 0, 1))  # (N, T, A)
    dS = np.abs(S[upd] - np.diagonal(dense.S, axis1=-2, axis2=-1)[upd])
    assert np.max(dS) < TOL
    np.testing.assert_allclose(r.loglik.T, dense.loglik, rtol=0, atol=TOL)
    xs = blocks.to_full(axis_smooth(r, blocks, spec))[0]
    ref = rts_smooth(dense, spec).x
    have = dense.started.any(1)
    assert _yaw_aware_diff(xs[have][..., :4], ref[have][..., :4]) < TOL
    assert np.max(np.abs(xs[have][..., 4:] - ref[have][..., 4:])) < TOL


MODEL_BASED_AGENTS = [
    ("kf-cv", {"scenario": "kitti-mono"}),
    ("kf-ca", {"scenario": "kitti-mono"}),
    ("rts-cv", {"scenario": "kitti-mono"}),
    ("kf-cv", {"scenario": "linear-gaussian"}),
    ("kf-cv-tuned", {"scenario": "kitti-mono"}),
    ("rts-cv-tuned", {"scenario": "kitti-mono"}),
    ("rts-cv-tuned", {"scenario": "kitti-pointrcnn"}),
    ("kf-cv-tuned", {"scenario": "linear-gaussian"}),
    ("kf-true", {"scenario": "linear-gaussian"}),
    ("rts-true", {"scenario": "linear-gaussian"}),
]


@pytest.mark.parametrize(("name", "kw"), MODEL_BASED_AGENTS, ids=lambda v: str(v))
def test_every_model_based_agent_equals_its_dense_path(name: str, kw: dict[str, str]) -> None:
    agent = make_agent(name, **kw)
    agent = getattr(agent, "inner", agent)  # a world-frame wrapper: its camera-frame agent
    z, det = _windows(n=120, t=10, seed=7)
    assert spec_blocks(agent.spec) is not None
    got = agent.estimate_arrays(z, det)
    ref = estimate_poses(agent.spec, z, det, smoother=agent.smoother, engine="dense")
    assert _yaw_aware_diff(got, ref) < TOL


def test_per_axis_rts_matches_filterpy_with_depth_dependent_r() -> None:
    """Filter + RTS with a per-window (depth-dependent) R, an exact prior, missed frames."""
    from filterpy.kalman import KalmanFilter

    spec = SPECS["prior-depth-R"]
    spec = KFSpec(**{**_spec_fields(spec), "wrap_yaw": False, "heading_flip": False})
    z, det = _windows(n=25, t=12, seed=3)
    z[..., 3] = np.unwrap(z[..., 3], axis=1)
    z = np.where(np.isfinite(z), z, 0.0)
    blocks = axis_blocks(spec)
    assert blocks is not None
    r = axis_filter(z, det, blocks, spec)
    xf = blocks.to_full(r.x, r.P)
    xs = blocks.to_full(axis_smooth(r, blocks, spec))[0]
    for i in range(len(z)):
        kf = KalmanFilter(dim_x=7, dim_z=4)
        kf.F, kf.H, kf.Q = spec.F, spec.H, spec.Q
        kf.x, kf.P = spec.m0.copy(), spec.P0.copy()  # type: ignore[union-attr]
        mus, covs = [], []
        for k in range(z.shape[1]):
            if k:
                kf.predict()
            kf.R = spec.R_at(np.array([kf.x[2]]))[0]
            kf.update(z[i, k] if det[i, k] else None)
            mus.append(kf.x.copy())
            covs.append(kf.P.copy())
        mu, cov = np.array(mus), np.array(covs)
        np.testing.assert_allclose(xf[0][i], mu, rtol=1e-9, atol=1e-9)
        assert xf[1] is not None
        np.testing.assert_allclose(xf[1][i], cov, rtol=1e-9, atol=1e-9)
        sm, _, _, _ = kf.rts_smoother(mu, cov)
        np.testing.assert_allclose(xs[i], sm, rtol=1e-9, atol=1e-9)


def _spec_fields(spec: KFSpec) -> dict[str, object]:
    names = ("F", "H", "Q", "R", "r_depth", "m0", "P0", "init_std", "wrap_yaw", "heading_flip", "flip_mode")
    return {k: getattr(spec, k) for k in names}


@pytest.mark.parametrize("smoother", [False, True])
def test_right_padding_with_missed_frames_is_exact(smoother: bool) -> None:
    """Tracks of different lengths batch by padding with missed frames: the real frames' output
    does not change (the filter is causal; the smoother's correction from a miss is zero)."""
    spec = SPECS["cv-yaw0-mono-prediction"]
    z, det = _windows(n=60, t=12, seed=9)
    z = np.where(np.isfinite(z), z, 0.0)
    blocks = spec_blocks(spec)
    assert blocks is not None
    short, st = axis_estimate(spec, blocks, z[:, :8], det[:, :8], smoother=smoother)
    pad_det = det.copy()
    pad_det[:, 8:] = False
    long, _ = axis_estimate(spec, blocks, z, pad_det, smoother=smoother)
    ok = st.any(1)
    assert _yaw_aware_diff(long[ok, :8], short[ok]) < 1e-12


def test_specs_that_do_not_split_stay_on_the_dense_path() -> None:
    """A non-diagonal R or a Q coupling two axes has no per-axis form: axis_blocks says so and
    estimate_poses runs the dense filter (same output as engine='dense')."""
    base = make_spec(MotionModel(1), KFNoise(), depth_dependent=False)
    R = base.R.copy()
    R[0, 2] = R[2, 0] = 0.5 * np.sqrt(R[0, 0] * R[2, 2])
    e = np.zeros(base.state_dim)
    e[[4, 5]] = 0.1  # a shared acceleration of vx and vy (PSD, couples the x and y blocks)
    Q = base.Q + np.outer(e, e)
    z, det = _windows(n=30, t=8)
    for bad in (KFSpec(**{**_spec_fields(base), "R": R}), KFSpec(**{**_spec_fields(base), "Q": Q})):
        assert axis_blocks(bad) is None
        np.testing.assert_array_equal(
            estimate_poses(bad, z, det, smoother=True),
            estimate_poses(bad, z, det, smoother=True, engine="dense"),
        )
    with pytest.raises(ValueError, match="unknown engine 'numba'"):
        estimate_poses(base, z, det, engine="numba")  # type: ignore[arg-type]


def test_blocks_of_the_cv_model() -> None:
    """CV: x, y, z are [p, v] blocks (state indices a and 4 + a), yaw a 1-state block padded."""
    blocks = axis_blocks(make_spec(MotionModel(1), MONO_NOISE))
    assert blocks is not None
    np.testing.assert_array_equal(blocks.index, [[0, 4], [1, 5], [2, 6], [3, -1]])
    assert blocks.size == 2 and blocks.axes == 4
    np.testing.assert_allclose(blocks.F[0], [[1.0, 0.1], [0.0, 1.0]])
    np.testing.assert_allclose(blocks.F[3], np.eye(2))  # the inert pad
    assert blocks.r_depth is not None and blocks.r_depth[2] == pytest.approx(0.053)


@pytest.mark.parametrize("smoother", [False, True])
def test_translated_world_frame_runs_per_axis_and_equals_the_dense_path(smoother: bool) -> None:
    """A camera that moves without turning: the per-axis filter with the depth offset of each
    frame equals the dense world-frame filter (R at the camera depth); a turning camera stays dense."""
    from agents.kalman.estimate import estimate_poses_world, translation_only_offset

    spec = SPECS["cv-yaw0-mono-prediction"]
    z, det = _windows(n=80, t=10, seed=11)
    rng = np.random.default_rng(2)
    T = np.tile(np.eye(4), (80, 10, 1, 1))
    T[..., :3, 3] = np.cumsum(rng.normal(scale=0.5, size=(80, 10, 3)), axis=1)
    assert translation_only_offset(T, (80, 10)) is not None
    fast = estimate_poses_world(spec, z, det, T, smoother=smoother)
    from agents.kalman import estimate as est

    dense = est.poses_to_camera(
        estimate_poses(
            spec,
            np.where(det[..., None], est.poses_to_world(np.nan_to_num(z), est.relative_to_first(T)), 0.0),
            det & np.all(np.isfinite(z), -1),
            smoother=smoother,
            T_filter_cam=est.relative_to_first(T),
            engine="dense",
        ),
        est.relative_to_first(T),
    )
    ok = (det & np.all(np.isfinite(z), -1)).any(1)
    assert _yaw_aware_diff(fast[ok], dense[ok]) < TOL
    turned = T.copy()
    c, s = np.cos(0.1), np.sin(0.1)
    turned[:, 5, :3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    assert translation_only_offset(est.relative_to_first(turned), (80, 10)) is None
