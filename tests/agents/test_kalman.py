"""Tests of the batched Kalman filters / RTS smoothers (agents.kalman).

filterpy and pykalman are oracles here only (never runtime dependencies).
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from scipy import stats

from agents import make_agent
from agents.base import OBS_DETECTED, OBS_MEASUREMENT, OBS_STEP, OBS_WINDOW, OBS_WINDOW_MASK
from agents.kalman import (
    KalmanAgent,
    KFNoise,
    KFSpec,
    MotionModel,
    kf_filter,
    kf_step,
    kf_update,
    make_spec,
    rts_smooth,
    spec_from_linear_gaussian,
)
from agents.kalman.fit import fit_noise, noise_to_theta, theta_to_noise
from agents.kalman.params import FitResult, FitSettings, load_tuned, read_params, store_fit
from kalpose_env.geometry import YAW, wrap_angle
from kalpose_env.metrics import pose_errors, summarize
from kalpose_env.windows import build_windows

N_ORACLE = 30


@pytest.fixture(scope="module")
def lg_val():
    return build_windows("linear-gaussian", split="subval")


@pytest.fixture(scope="module")
def lg_spec(lg_val):
    return spec_from_linear_gaussian(lg_val.model)


def _rel(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))) / max(np.max(np.abs(b)), 1e-300))


def _filterpy_kf(model):
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=7, dim_z=4)
    kf.x = model.m0.copy()
    kf.P = model.P0.copy()
    kf.F, kf.H, kf.Q, kf.R = model.F, model.H, model.Q, model.R
    return kf


def _mono_like(n=400, t=20, seed=0, p_flip=0.1, p_miss=0.15):
    """Hand-built mono-like windows: CV cars, depth-growing noise, misses and π flips."""
    rng = np.random.default_rng(seed)
    k = np.arange(t) * 0.1
    x0 = rng.uniform(-10, 10, n)
    z0 = rng.uniform(8, 50, n)
    vx = rng.normal(0, 1.0, n)
    vz = rng.normal(0, 4.0, n)
    yaw0 = rng.uniform(-np.pi, np.pi, n)
    w = rng.normal(0, 0.15, n)
    gt = np.empty((n, t, 4))
    gt[..., 0] = x0[:, None] + vx[:, None] * k
    gt[..., 1] = 1.6
    gt[..., 2] = z0[:, None] + vz[:, None] * k
    gt[..., 3] = wrap_angle(yaw0[:, None] + w[:, None] * k)
    zz = gt[..., 2]
    sig = np.stack([0.2 + 0.011 * zz, 0.05 + 0.002 * zz, 0.2 + 0.05 * zz, np.full_like(zz, 0.06)], -1)
    meas = gt + rng.standard_normal(gt.shape) * sig
    flips = rng.random((n, t)) < p_flip
    meas[..., 3] = wrap_angle(meas[..., 3] + np.pi * flips)
    det = rng.random((n, t)) > p_miss
    meas[~det] = 0.0
    return gt, meas, det


# ------------------------------------------------------------------------------------------
# oracles
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("share", [True, False])
def test_kf_and_rts_match_filterpy(lg_val, lg_spec, share):
    m = lg_val.model
    t = lg_val.window
    meas = lg_val.meas[:N_ORACLE]
    r = kf_filter(meas, lg_val.detected[:N_ORACLE], lg_spec, share_cov=share)
    sm = rts_smooth(r, lg_spec)
    # the first frame is update-only (the prior is the prior of frame 0)
    Fs = [np.eye(7)] + [m.F] * (t - 1)
    Qs = [np.zeros((7, 7))] + [m.Q] * (t - 1)
    for i in range(N_ORACLE):
        kf = _filterpy_kf(m)
        mu, cov, mu_p, cov_p = kf.batch_filter(meas[i], Fs=Fs, Qs=Qs)
        assert _rel(r.x[i], mu) < 1e-8
        assert _rel(r.P[i], cov) < 1e-8
        assert _rel(r.x_prior[i], mu_p) < 1e-8
        assert _rel(r.P_prior[i], cov_p) < 1e-8
        xs, Ps, _, _ = kf.rts_smoother(mu, cov, Fs=[m.F] * t, Qs=[m.Q] * t)
        assert _rel(sm.x[i], xs) < 1e-8
        assert _rel(sm.P[i], Ps) < 1e-8


def test_kf_and_rts_match_pykalman_with_missing(lg_val, lg_spec):
    from pykalman import KalmanFilter

    m = lg_val.model
    rng = np.random.default_rng(3)
    meas = lg_val.meas[:N_ORACLE].copy()
    det = rng.random(meas.shape[:2]) > 0.25
    det[:, 0] = True
    r = kf_filter(meas, det, lg_spec)
    sm = rts_smooth(r, lg_spec)
    pk = KalmanFilter(
        transition_matrices=m.F,
        observation_matrices=m.H,
        transition_covariance=m.Q,
        observation_covariance=m.R,
        initial_state_mean=m.m0,
        initial_state_covariance=m.P0,
    )
    for i in range(N_ORACLE):
        z = np.ma.masked_array(meas[i], mask=np.repeat(~det[i][:, None], 4, axis=1))
        fm, fc = pk.filter(z)
        smm, smc = pk.smooth(z)
        assert _rel(r.x[i], fm) < 1e-8
        assert _rel(r.P[i], fc) < 1e-8
        assert _rel(sm.x[i], smm) < 1e-8
        assert _rel(sm.P[i], smc) < 1e-8
        if det[i].all():
            assert r.loglik[i].sum() == pytest.approx(pk.loglikelihood(meas[i]), rel=1e-8)


def test_motion_model_matches_filterpy_q():
    from filterpy.common import Q_discrete_white_noise

    dt = 0.1
    cv = MotionModel(order=1, yaw_order=0, dt=dt)
    ca = MotionModel(order=2, yaw_order=1, dt=dt)
    q = (1.5, 0.2, 0.7, 0.05)
    Qcv, Qca = cv.Q(q), ca.Q(q)
    assert cv.state_names() == ["x", "y", "z", "yaw", "dx", "dy", "dz"]
    for axis in range(3):
        idx = [axis, 4 + axis]
        ref = Q_discrete_white_noise(2, dt=dt, var=q[axis] ** 2)
        np.testing.assert_allclose(Qcv[np.ix_(idx, idx)], ref, rtol=1e-12)
        names = ca.state_names()
        idx3 = [names.index(p + "xyz"[axis]) for p in ("", "d", "dd")]
        ref3 = Q_discrete_white_noise(3, dt=dt, var=q[axis] ** 2)
        np.testing.assert_allclose(Qca[np.ix_(idx3, idx3)], ref3, rtol=1e-12)
    assert Qcv[3, 3] == pytest.approx(0.05**2)
    # CV layout and matrices equal the linear-gaussian source's
    from kalpose_env.linear_gaussian import LinearGaussianModel

    lg = LinearGaussianModel()
    np.testing.assert_allclose(cv.F(), lg.F)
    np.testing.assert_allclose(cv.Q((*lg.accel_std, lg.yaw_rw_std)), lg.Q, atol=1e-15)


def test_measurement_initialised_filter_matches_filterpy():
    """kf-cv on fully detected windows = filterpy started at [z0, 0], blockdiag(R, init_std²)."""
    from filterpy.kalman import KalmanFilter

    _gt, meas, _ = _mono_like(n=10, p_flip=0.0, p_miss=0.0)
    noise = KFNoise(r_std=(0.4, 0.1, 1.2, 0.1))
    spec = make_spec(MotionModel(1), noise, wrap_yaw=False, heading_flip=False)
    r = kf_filter(meas, np.ones(meas.shape[:2], bool), spec)
    for i in range(10):
        kf = KalmanFilter(dim_x=7, dim_z=4)
        kf.F, kf.H, kf.Q, kf.R = spec.F, spec.H, spec.Q, spec.R
        kf.x = np.r_[meas[i, 0], 0, 0, 0]
        kf.P = np.diag(np.r_[np.diag(spec.R), np.asarray(noise.init_vel_std[:3]) ** 2])
        mu, cov, _, _ = kf.batch_filter(meas[i, 1:])
        assert _rel(r.x[i, 1:], mu) < 1e-8
        assert _rel(r.P[i, 1:], cov) < 1e-8


def test_kf_step_matches_filterpy_per_env_noise():
    """kf_step with per-env Q and R (the RL tuner's use) = filterpy predict/update per env."""
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(1)
    cv = MotionModel(1)
    n = 5
    qs = rng.uniform(0.1, 2.0, (n, 4))
    rs = rng.uniform(0.1, 1.0, (n, 4))
    Q = np.stack([cv.Q(q) for q in qs])
    R = np.stack([np.diag(r**2) for r in rs])
    x = rng.normal(size=(n, 7))
    A = rng.normal(size=(n, 7, 7))
    P = A @ np.swapaxes(A, 1, 2) + np.eye(7)
    z = rng.normal(size=(n, 4))
    out = kf_step(x, P, z, np.ones(n, bool), cv.F(), Q, cv.H(), R)
    for i in range(n):
        kf = KalmanFilter(dim_x=7, dim_z=4)
        kf.x, kf.P, kf.F, kf.Q, kf.H, kf.R = x[i].copy(), P[i].copy(), cv.F(), Q[i], cv.H(), R[i]
        kf.predict()
        kf.update(z[i])
        assert _rel(out.x[i], kf.x) < 1e-10
        assert _rel(out.P[i], kf.P) < 1e-10
        assert out.loglik[i] == pytest.approx(kf.log_likelihood, rel=1e-10)
        assert _rel(out.y[i], kf.y) < 1e-10


# ------------------------------------------------------------------------------------------
# optimality and consistency on linear-gaussian
# ------------------------------------------------------------------------------------------


def test_mse_ordering_and_tuned_not_better_than_truth(lg_val):
    mse = {}
    se = {}
    for name in ("raw", "kf-true", "rts-true", "kf-cv", "kf-cv-tuned", "rts-cv-tuned"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            a = make_agent(name, scenario="linear-gaussian", model=lg_val.model)
        est = a.estimate(lg_val)
        mse[name] = summarize(est, lg_val.gt)["mse_db"]
        se[name] = (pose_errors(est, lg_val.gt) ** 2).mean(axis=(1, 2))  # per window
    assert mse["rts-true"] < mse["kf-true"] < mse["raw"]
    assert mse["kf-true"] < mse["kf-cv"]
    # tuned filters may not beat the MMSE filter by more than 3 standard errors (per-window
    # paired differences: windows are independent tracks)
    for tuned, ref in (("kf-cv-tuned", "kf-true"), ("rts-cv-tuned", "rts-true")):
        diff = se[tuned] - se[ref]
        assert diff.mean() > -3 * diff.std(ddof=1) / np.sqrt(len(diff)), (tuned, mse)


def test_nis_and_nees_chi_square_consistency(lg_val, lg_spec):
    r = kf_filter(lg_val.meas, lg_val.detected, lg_spec)
    n, t = r.loglik.shape
    # NIS: under the true model the whitened innovations are independent over time and
    # windows, so the sum of all NIS is chi-square with 4 N T degrees of freedom.
    nis = np.einsum("ntm,ntmk,ntk->nt", r.y, np.linalg.inv(r.S), r.y)
    dof = 4 * n * t
    lo, hi = stats.chi2.ppf([0.005, 0.995], dof) / (n * t)
    assert lo < nis.mean() < hi, nis.mean()
    # NEES of the pose marginal (4-dim): frames of one window are correlated, so test one
    # frame per window (independent windows): sum over N windows is chi-square(4 N).
    sm = rts_smooth(r, lg_spec)
    lo, hi = stats.chi2.ppf([0.005, 0.995], 4 * n) / n
    for x, P in ((r.x, r.P), (sm.x, sm.P)):
        for k in (0, t // 2, t - 1):
            e = x[:, k, :4] - lg_val.gt[:, k]
            nees = np.einsum("nm,nmk,nk->n", e, np.linalg.inv(P[:, k, :4, :4]), e)
            assert lo < nees.mean() < hi, (k, nees.mean())


# ------------------------------------------------------------------------------------------
# angles, flips, missing data, errors
# ------------------------------------------------------------------------------------------


def _acc(est, gt, det):
    return summarize(est, gt, det)["acc_pi6_pct"]


def test_heading_flip_correction_improves_accuracy():
    gt, meas, det = _mono_like(p_flip=0.1)
    accs = {}
    for name, flip, mode in (
        ("off", False, "prediction"),
        ("pred", True, "prediction"),
        ("meas", True, "measurement"),
    ):
        a = make_agent("kf-cv", scenario="synthetic-mono", heading_flip=flip, flip_mode=mode)
        accs[name] = _acc(a.estimate_arrays(meas, det), gt, det)
    raw = _acc(make_agent("raw").estimate_arrays(meas, det), gt, det)
    assert accs["pred"] > accs["off"] + 2.0, accs
    assert accs["meas"] > accs["off"] + 2.0, accs
    # turning the prediction follows the detector (≈ raw's accuracy: flipped frames stay
    # wrong, but they no longer corrupt the following frames)
    assert accs["pred"] > raw - 1.0, (accs, raw)


def test_wrapping_keeps_yaw_in_range_and_handles_pi_crossing():
    t = 20
    gt = np.zeros((1, t, 4))
    gt[0, :, 2] = 20.0
    gt[0, :, 3] = wrap_angle(np.pi - 0.2 + 0.04 * np.arange(t))  # crosses +π → −π
    meas = gt.copy()
    det = np.ones((1, t), bool)
    for name in ("kf-cv", "rts-cv"):
        a = make_agent(name, scenario="synthetic-mono", heading_flip=False)
        est = a.estimate_arrays(meas, det)
        assert np.all(est[..., YAW] >= -np.pi) and np.all(est[..., YAW] < np.pi)
        assert np.max(np.abs(wrap_angle(est[..., YAW] - gt[..., YAW]))) < 0.1
    # without wrapping the same crossing is a 2π jump the filter smears
    a = make_agent("kf-cv", scenario="synthetic-mono", wrap_yaw=False, heading_flip=False)
    est = a.estimate_arrays(meas, det)
    assert np.max(np.abs(wrap_angle(est[..., YAW] - gt[..., YAW]))) > 0.5


def test_missed_leading_frames_and_empty_windows():
    gt, meas, det = _mono_like(n=6, p_flip=0.0, p_miss=0.0)
    det = det.copy()
    det[0, :5] = False
    det[1, :] = False
    meas = np.where(det[..., None], meas, 0.0)
    kf = make_agent("kf-cv", scenario="synthetic-mono")
    est = kf.estimate_arrays(meas, det)
    np.testing.assert_allclose(est[0, :5], np.tile(meas[0, 5], (5, 1)))  # first valid meas
    np.testing.assert_allclose(est[0, 5], meas[0, 5])  # initialised from it
    assert np.all(est[1] == 0.0)
    r = kf.filter(meas, det)  # type: ignore[attr-defined]
    assert not r.started[0, :5].any() and r.started[0, 5:].all()
    assert np.isnan(r.x[0, :5]).all() and np.isnan(r.x[1]).all()
    rts = make_agent("rts-cv", scenario="synthetic-mono")
    es = rts.estimate_arrays(meas, det)
    assert np.all(np.isfinite(es))
    assert np.all(es[1] == 0.0)
    # backward prediction of the smoother is close to the truth on the missed frames
    assert np.max(np.abs(es[0, :5, :3] - gt[0, :5, :3])) < 3.0
    # a missed frame inside a track is predict-only
    d2 = np.ones((1, 20), bool)
    d2[0, 10] = False
    r2 = kf.filter(meas[2:3], d2)  # type: ignore[attr-defined]
    np.testing.assert_allclose(r2.x[0, 10], r2.x_prior[0, 10])
    assert r2.loglik[0, 10] == 0.0 and not r2.updated[0, 10]


def test_true_kf_empty_window_outputs_prior_mean(lg_val):
    a = make_agent("kf-true", model=lg_val.model)
    est = a.estimate_arrays(np.zeros((1, 20, 4)), np.zeros((1, 20), bool))
    m = lg_val.model
    ref = [m.H @ np.linalg.matrix_power(m.F, k) @ m.m0 for k in range(20)]  # predicted prior
    np.testing.assert_allclose(est[0], np.stack(ref))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nonfinite_measurements_are_missed(lg_val, bad):
    meas = lg_val.meas[:8].copy()
    det = lg_val.detected[:8].copy()
    meas[0, 3, 2] = bad
    meas[2, 0] = bad
    meas[5, 7, 3] = bad
    det_ref = det.copy()
    det_ref[0, 3] = det_ref[2, 0] = det_ref[5, 7] = False
    meas_ref = np.where(det_ref[..., None], meas, 0.0)
    for name in ("kf-true", "rts-true", "kf-cv", "rts-cv"):
        a = make_agent(name, model=lg_val.model, scenario="linear-gaussian")
        out = a.estimate_arrays(meas, det)
        assert np.all(np.isfinite(out))
        np.testing.assert_array_equal(out, a.estimate_arrays(meas_ref, det_ref))


def test_errors_on_bad_shapes_and_noise(lg_spec):
    with pytest.raises(ValueError, match="meas must have shape"):
        kf_filter(np.zeros((2, 5, 3)), np.ones((2, 5), bool), lg_spec)
    with pytest.raises(ValueError, match="meas must have shape"):
        kf_filter(np.zeros((5, 4)), np.ones(5, bool), lg_spec)
    with pytest.raises(ValueError, match="detected must have shape"):
        kf_filter(np.zeros((2, 5, 4)), np.ones((2, 4), bool), lg_spec)
    F, H, Q = lg_spec.F, lg_spec.H, lg_spec.Q
    with pytest.raises(ValueError, match="positive definite"):
        KFSpec(F=F, H=H, Q=Q, R=np.diag([1.0, 1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="positive definite"):
        KFSpec(F=F, H=H, Q=Q, R=np.diag([1.0, -1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="symmetric"):
        R = np.eye(4)
        R[0, 1] = 0.5
        KFSpec(F=F, H=H, Q=Q, R=R)
    with pytest.raises(ValueError, match="semi-definite"):
        KFSpec(F=F, H=H, Q=Q - 0.1 * np.eye(7), R=np.eye(4))
    with pytest.raises(ValueError, match="shape"):
        KFSpec(F=F, H=H, Q=np.eye(6), R=np.eye(4))
    with pytest.raises(ValueError, match="P0"):
        KFSpec(F=F, H=H, Q=Q, R=np.eye(4), m0=np.zeros(7), P0=-np.eye(7))
    with pytest.raises(ValueError, match="r_std"):
        KFNoise(r_std=(0.1, 0.0, 1.0, 0.1))
    with pytest.raises(ValueError, match="q_std"):
        KFNoise(q_std=(0.1, -1.0, 1.0, 0.1))
    with pytest.raises(ValueError, match="positive definite"):
        kf_update(np.zeros((1, 7)), np.zeros((1, 7, 7)), np.zeros((1, 4)), [True], H, -np.eye(4))


# ------------------------------------------------------------------------------------------
# step-by-step predict == batched; directions
# ------------------------------------------------------------------------------------------


def _step_through(agent, meas, det, full_window=True):
    """Run predict over windows as n_envs vectorised envs; two episodes back to back."""
    n, t, _ = meas.shape
    meas32 = meas.astype(np.float32)
    state = None
    outs = []
    for _ep in range(2):
        est = np.empty((n, t, 4), np.float32)
        for k in range(t):
            obs = {
                OBS_MEASUREMENT: np.where(det[:, k, None], meas32[:, k], 0.0).astype(np.float32),
                OBS_DETECTED: det[:, k, None].astype(np.float32),
                OBS_WINDOW: np.where(det[..., None], meas32, 0.0).astype(np.float32),
                OBS_WINDOW_MASK: det.astype(np.float32),
                OBS_STEP: np.full((n, 1), k, np.float32),
            }
            start = np.full(n, k == 0)
            a, state = agent.predict(obs, state, episode_start=start, deterministic=True)
            est[:, k] = a
        outs.append(est)
    return outs


@pytest.mark.parametrize("name", ["kf-cv", "kf-ca", "kf-true", "rts-cv"])
def test_predict_steps_equal_batched(name, lg_val):
    if name == "kf-true":
        _gt, meas, det = lg_val.gt[:40], lg_val.meas[:40], lg_val.detected[:40].copy()
        det[::3, 4] = False
        kw = {"model": lg_val.model}
    else:
        _gt, meas, det = _mono_like(n=40)
        det[0, :7] = False  # a late start
        det[1] = False  # never detected
        kw = {"scenario": "synthetic-mono"}
    agent = make_agent(name, **kw)
    m32 = meas.astype(np.float32).astype(np.float64)
    ref = agent.estimate_arrays(np.where(det[..., None], m32, 0.0), det)
    for est in _step_through(agent, meas, det):
        np.testing.assert_allclose(est, ref, rtol=1e-6, atol=1e-5)


def test_single_env_predict(lg_val):
    agent = make_agent("kf-true", model=lg_val.model)
    meas = lg_val.meas[0].astype(np.float32)
    state = None
    outs = []
    for k in range(lg_val.window):
        obs = {
            OBS_MEASUREMENT: meas[k],
            OBS_DETECTED: np.ones(1, np.float32),
            OBS_WINDOW: meas,
            OBS_WINDOW_MASK: np.ones(lg_val.window, np.float32),
            OBS_STEP: np.array([k], np.float32),
        }
        a, state = agent.predict(obs, state, episode_start=np.array([k == 0]))
        assert a.shape == (4,) and a.dtype == np.float32
        outs.append(a)
    ref = agent.estimate_arrays(meas[None].astype(np.float64), np.ones((1, 20), bool))[0]
    np.testing.assert_allclose(np.stack(outs), ref, rtol=1e-6, atol=1e-5)


def test_backward_direction_is_reversed_filter(lg_val):
    a = make_agent("kf-cv", scenario="linear-gaussian")
    ds = lg_val.subset(np.arange(50))
    bwd = a.estimate(ds, direction="backward")
    ref = a.estimate_arrays(ds.meas[:, ::-1], ds.detected[:, ::-1])[:, ::-1]
    np.testing.assert_array_equal(bwd, ref)
    # a backward KF is best at the window start, a forward one at the end
    fwd = a.estimate(ds)
    e_f = (pose_errors(fwd, ds.gt) ** 2).mean(axis=(0, 2))
    e_b = (pose_errors(bwd, ds.gt) ** 2).mean(axis=(0, 2))
    assert e_b[0] < e_f[0] and e_f[-1] < e_b[-1]


def test_shared_and_per_window_covariances_agree():
    _gt, meas, det = _mono_like(n=60, p_miss=0.3)
    spec = make_spec(MotionModel(1), KFNoise(), wrap_yaw=True, heading_flip=True)
    a = kf_filter(meas, det, spec, share_cov=True)
    b = kf_filter(meas, det, spec, share_cov=False)
    np.testing.assert_allclose(a.x, b.x, rtol=1e-10, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-10, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(a.loglik, b.loglik, rtol=1e-10, atol=1e-12)
    sa, sb = rts_smooth(a, spec), rts_smooth(b, spec)
    np.testing.assert_allclose(sa.x, sb.x, rtol=1e-10, atol=1e-12, equal_nan=True)
    np.testing.assert_allclose(sa.P, sb.P, rtol=1e-10, atol=1e-12, equal_nan=True)


def test_depth_dependent_noise_grows_with_depth():
    spec = make_spec(MotionModel(1), KFNoise(r_std=(0.2, 0.05, 0.2, 0.08), r_depth=(0.01, 0.002, 0.05, 0.0)))
    R = spec.R_at(np.array([0.0, 10.0, 40.0]))
    np.testing.assert_allclose(np.sqrt(R[:, 2, 2]), [0.2, 0.7, 2.2])
    assert np.all(np.diff(R[:, 0, 0]) > 0) and np.all(R[:, 3, 3] == R[0, 3, 3])
    gt, meas, det = _mono_like(n=200, p_flip=0.0)
    fixed = make_agent(
        "kf-cv", scenario="synthetic-mono", depth_dependent=False, noise=KFNoise(r_std=(0.5, 0.1, 1.5, 0.08))
    )
    depth = make_agent("kf-cv", scenario="synthetic-mono")
    e_fixed = summarize(fixed.estimate_arrays(meas, det), gt, det)["mse_db"]
    e_depth = summarize(depth.estimate_arrays(meas, det), gt, det)["mse_db"]
    assert e_depth < e_fixed


# ------------------------------------------------------------------------------------------
# fitting and storage
# ------------------------------------------------------------------------------------------


def test_theta_roundtrip():
    s = FitSettings(depth_dependent=True)
    n = KFNoise(r_depth=(0.01, 0.002, 0.05, 0.001))
    back = theta_to_noise(noise_to_theta(n, s), s, n)
    np.testing.assert_allclose(back.r_depth, n.r_depth)
    np.testing.assert_allclose(back.q_std, n.q_std)


@pytest.mark.slow
def test_ml_fit_recovers_measurement_noise():
    ds = build_windows("linear-gaussian", split="subtrain")
    sub = ds.subset(np.arange(300))
    fit = fit_noise(sub.meas, sub.detected, None, FitSettings(), objective="ml", maxiter=60)
    np.testing.assert_allclose(fit.noise.r_std, ds.model.meas_std, rtol=0.1)
    assert fit.noise.q_std[3] == pytest.approx(ds.model.yaw_rw_std, rel=0.3)


def test_store_and_load_atomic(tmp_path):
    path = tmp_path / "p" / "kf.json"
    fit = FitResult(KFNoise(q_std=(1.0, 0.2, 1.0, 0.02)), FitSettings(), "ml", -1.5, 10, 100)
    store_fit("linear-gaussian", fit, split="subtrain", seed=0, path=path)
    store_fit("linear-gaussian", fit, split="subtrain", seed=0, path=path)  # merge, no dup
    data = read_params(path)
    assert list(data["entries"]["linear-gaussian"]["cv"]) == ["ml"]
    assert not [p for p in path.parent.iterdir() if p.suffix == ".tmp"]
    noise, settings = load_tuned("linear-gaussian", "cv", "ml", path)  # type: ignore[misc]
    assert noise == fit.noise and settings == fit.settings
    assert load_tuned("kitti-mono", "cv", "ml", path) is None
    json.loads(path.read_text())
    # a tuned agent loads stored values
    a = make_agent(
        "kf-cv-tuned", scenario="linear-gaussian", objective="ml", params_path=path, frame="camera"
    )
    assert isinstance(a, KalmanAgent)
    np.testing.assert_allclose(np.diag(a.spec.R), np.asarray(fit.noise.r_std) ** 2)


def test_fit_records_its_cost_and_the_tuned_agent_reports_it(tmp_path):
    """A fit stores its wall time, evaluations, windows and T; the tuned agent's training cost is
    its fit plus the ML fit it started from (frames = evaluations × windows × T)."""
    ds = build_windows("linear-gaussian", split="subtrain").subset(np.arange(40))
    path = tmp_path / "kf.json"
    s = FitSettings()
    ml = fit_noise(ds.meas, ds.detected, ds.gt, s, objective="ml", maxiter=5)
    pk = fit_noise(ds.meas, ds.detected, ds.gt, s, objective="paper-kf", init=ml.noise, maxiter=5)
    assert ml.wall_s is not None and ml.wall_s > 0 and ml.window == 20
    for fit in (ml, pk):
        store_fit("linear-gaussian", fit, split="subtrain", seed=0, path=path)
    a = make_agent("kf-cv-tuned", scenario="linear-gaussian", params_path=path)
    cost = a.training_cost()
    assert cost["frames"] == (ml.n_eval + pk.n_eval) * 40 * 20 and cost["env_steps"] == 0
    assert cost["wall_s"] == pytest.approx(ml.wall_s + pk.wall_s)
    assert make_agent("kf-cv").training_cost() is None


def test_tuned_fits_on_the_fly_without_stored_values(tmp_path):
    from agents.kalman.params import write_params

    empty = tmp_path / "empty.json"  # a fits file without the scenario's fit
    write_params({"entries": {}}, empty)
    ds = build_windows("linear-gaussian", split="subtrain").subset(np.arange(100))
    a = make_agent(
        "kf-cv-tuned",
        train=ds,
        objective="ml",
        params_path=empty,
        maxiter=15,
        frame="camera",
    )
    assert isinstance(a, KalmanAgent)
    assert not a.spec.wrap_yaw  # linear-gaussian settings from the train windows
    # issue #29: an explicit fits file without the fit, or a missing one, is an error naming it
    # (it used to run with the generic noise after a warning)
    with pytest.raises(ValueError, match=r"empty\.json holds no cv/paper-rts fit of scenario 'kitti-file'"):
        make_agent("rts-cv-tuned", scenario="kitti-file", params_path=empty)
    with pytest.raises(FileNotFoundError, match=r"params_path=.*none\.json' does not exist.*kalpose fit-kf"):
        make_agent("kf-cv-tuned", scenario="kitti-file", params_path=tmp_path / "none.json")


@pytest.mark.slow
def test_paper_loss_fit_not_worse_than_ml_on_train():
    ds = build_windows("linear-gaussian", split="subtrain").subset(np.arange(400))
    s = FitSettings()
    ml = fit_noise(ds.meas, ds.detected, ds.gt, s, objective="ml", maxiter=60)
    pl = fit_noise(ds.meas, ds.detected, ds.gt, s, objective="paper-kf", init=ml.noise, maxiter=60)
    from agents.kalman.fit import mean_paper_loss

    l_ml = mean_paper_loss(ml.noise, s, ds.meas, ds.detected, ds.gt, smoother=False)
    assert pl.value <= l_ml + 1e-12


def test_tuned_agent_honours_explicit_flip_option() -> None:
    """Stored tuned noise must not override an explicit heading_flip=False."""
    from agents import make_agent
    from agents.kalman.agent import KalmanAgent

    on = make_agent("kf-cv-tuned", scenario="kitti-mono", frame="camera")
    off = make_agent("kf-cv-tuned", scenario="kitti-mono", heading_flip=False, frame="camera")
    assert isinstance(on, KalmanAgent) and isinstance(off, KalmanAgent)
    assert on.spec.heading_flip and not off.spec.heading_flip


def test_true_model_agents_only_where_the_source_has_one(lg_val):
    for name in ("kf-true", "rts-true"):
        with pytest.raises(ValueError, match=r"only the linear-gaussian scenario has one.*'synthetic-mono'"):
            make_agent(name, scenario="synthetic-mono")
        with pytest.raises(ValueError, match="kitti windows"):
            make_agent(name, train=build_windows("kitti", "gaussian", split="subval"))
        assert isinstance(make_agent(name, scenario="linear-gaussian"), KalmanAgent)
        assert isinstance(make_agent(name, scenario="synthetic-mono", model=lg_val.model), KalmanAgent)
