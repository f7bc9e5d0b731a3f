"""The unsupervised self-fit (agents.selffit): likelihood and EM oracles, parameter recovery, store,
fingerprint.

* the per-axis marginal likelihood equals pykalman's filter log-likelihood (the same state-space
  model written as matrices) up to the diffuse first term, with missed frames;
* on a random walk observed in white noise the maximum-likelihood (q, s) equal pykalman's EM
  (Shumway–Stoffer) estimates within 2 %;
* on the simulator of :mod:`agents.selffit.simulate` (known truth) every parameter is recovered
  within the tolerance of :data:`~agents.selffit.simulate.TOLERANCES`;
* the tail E-step and the robust smoother run on ρ ≈ 0 axes (the AR state must stay invertible) and
  the self-fitted smoother beats raw on the simulator; noiseless files are kept raw (safety rule);
* ``write_fit`` / ``read_fit`` round-trip, refuse a foreign file;
* the fingerprint check is silent for the detector's own files and names the mismatch for
  files of another detector.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import agents.selffit.likelihood as lik
from agents.selffit import SelfFit, SelfFitAgent, check_fingerprint, fit_data, read_fit, self_fit, write_fit
from agents.selffit.data import FitData, depth_argument
from agents.selffit.fit import ml_fit
from agents.selffit.likelihood import AxisParams, as_tensors, axis_loglik, pack
from agents.selffit.simulate import default_truth, recovery, simulate_axis_model
from kalpose_env.geometry import DT, POSE_DIM, YAW, Z

pykalman = pytest.importorskip("pykalman")

#: A finite diffuse variance for the pykalman comparison (1e8 loses ~1e-6 to cancellation there).
TEST_DIFFUSE = 1e4


def _params(rho: float, white: float) -> AxisParams:
    return AxisParams(
        q=np.array([1.5, 0.4, 2.5, 0.04]),
        s=np.array([0.2, 0.05, 0.3, 0.03]),
        b=np.full(POSE_DIM, 1e-8),
        rho=np.full(POSE_DIM, rho),
        white=np.full(POSE_DIM, white),
        init_vel=np.array([3.0, 0.5, 4.0, 0.5]),
    )


def _pykalman_axis(p: AxisParams, a: int, z: np.ndarray, valid: np.ndarray, diffuse: float) -> float:
    """pykalman's log-likelihood of one axis's chunk, the model of agents.selffit.likelihood as
    matrices (depth 0: σ = s), minus the first valid frame's term (our diffuse likelihood leaves it
    out: at the first frame S = diffuse + σ², the prediction mean 0)."""
    q2, sig, rho, f = p.q[a] ** 2, p.s[a], p.rho[a], p.white[a]
    dt = DT if a != YAW else 0.0
    F = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, rho]])
    if a != YAW:
        Q = q2 * np.array([[DT**4 / 4, DT**3 / 2, 0.0], [DT**3 / 2, DT**2, 0.0], [0.0, 0.0, 0.0]])
        v0 = p.init_vel[a] ** 2
    else:
        Q = np.diag([q2, 0.0, 0.0])
        v0 = 1.0
    Q[2, 2] = 1.0 - rho**2
    H = np.array([[1.0, 0.0, sig * np.sqrt(1.0 - f)]])
    kf = pykalman.KalmanFilter(
        transition_matrices=F,
        observation_matrices=H,
        transition_covariance=Q,
        observation_covariance=np.array([[sig**2 * f]]),
        initial_state_mean=np.zeros(3),
        initial_state_covariance=np.diag([diffuse, v0, 1.0]),
    )
    obs = np.ma.masked_array(z[:, None], mask=~valid[:, None])
    ll = float(kf.loglikelihood(obs))
    s0 = diffuse + sig**2
    first = int(np.argmax(valid))
    return ll + 0.5 * (np.log(2 * np.pi * s0) + z[first] ** 2 / s0)


@pytest.mark.parametrize(("rho", "white"), [(0.0, 1.0), (0.6, 0.3)])
def test_loglik_equals_pykalman_filter(rho: float, white: float, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lik, "DIFFUSE", TEST_DIFFUSE)
    p = _params(rho, white)
    sim = simulate_axis_model(p, n=3, t=15, seed=3, miss_prob=0.2)
    valid = np.repeat(sim.detected[..., None], POSE_DIM, axis=2)
    valid[1, 4:7, YAW] = False  # an axis missing on its own (a yaw outlier)
    depth = np.zeros(sim.detected.shape)
    ours = axis_loglik(pack(p), *as_tensors(sim.meas, valid, depth)).numpy()
    for i in range(3):
        for a in range(POSE_DIM):
            ref = _pykalman_axis(p, a, sim.meas[i, :, a], valid[i, :, a], TEST_DIFFUSE)
            assert ours[i, a] == pytest.approx(ref, abs=1e-9, rel=1e-10), (i, a)


def _yaw_only(z: np.ndarray) -> FitData:
    """FitData of one chunk with only the yaw axis valid (a 1-D random walk problem)."""
    t = len(z)
    meas = np.zeros((1, t, POSE_DIM))
    meas[0, :, YAW] = z
    valid = np.zeros((1, t, POSE_DIM), dtype=bool)
    valid[0, :, YAW] = True
    det = np.ones((1, t), dtype=bool)
    return FitData(meas, valid, np.zeros((1, t)), meas, det, np.zeros(0), 1, t, 0, 0, True)


def test_white_noise_fit_equals_pykalman_em() -> None:
    """A random walk (the yaw axis) in white noise: our exact-gradient ML is EM's fixed point
    (pykalman's EM started there stays there) and no worse in pykalman's own log-likelihood than
    EM run from a generic start (both maximise the same likelihood; EM's diffuse start costs it
    nothing in q, r)."""
    rng = np.random.default_rng(0)
    t, q, r = 400, 0.05, 0.1
    z = np.cumsum(rng.normal(0, q, t)) + 1.0 + rng.normal(0, r, t)
    p, _ = ml_fit(_yaw_only(z), ar=False, maxiter=100)

    def kf(q0: float, r0: float) -> Any:
        return pykalman.KalmanFilter(
            transition_matrices=[[1.0]],
            observation_matrices=[[1.0]],
            transition_covariance=[[q0**2]],
            observation_covariance=[[r0**2]],
            initial_state_mean=[0.0],
            initial_state_covariance=[[lik.DIFFUSE]],
        )

    em_vars = ["transition_covariance", "observation_covariance"]
    ours = kf(float(p.q[YAW]), float(p.s[YAW]))
    stay = kf(float(p.q[YAW]), float(p.s[YAW])).em(z[:, None], n_iter=20, em_vars=em_vars)
    assert np.sqrt(stay.transition_covariance[0, 0]) == pytest.approx(p.q[YAW], rel=0.01)
    assert np.sqrt(stay.observation_covariance[0, 0]) == pytest.approx(p.s[YAW], rel=0.01)
    far = kf(0.1, 0.1).em(z[:, None], n_iter=100, em_vars=em_vars)
    assert ours.loglikelihood(z[:, None]) >= far.loglikelihood(z[:, None]) - 1e-6
    # and ours near the truth (400 frames)
    assert p.q[YAW] == pytest.approx(q, rel=0.3) and p.s[YAW] == pytest.approx(r, rel=0.2)


@pytest.mark.parametrize(("rho", "white"), [(0.0, 1.0), (0.7, 0.3)])
def test_parameters_recovered_on_known_truth(rho: float, white: float) -> None:
    truth = default_truth(rho, white)
    sim = simulate_axis_model(truth, n=200, t=32, seed=1)
    p, _ = ml_fit(fit_data(sim.meas, sim.detected), ar=True, maxiter=60)
    rows = recovery(truth, p)
    assert len(rows) == POSE_DIM * (4 + (2 if rho > 0 else 0))
    bad = [(r.param, r.axis, round(r.true, 4), round(r.fitted, 4)) for r in rows if not r.ok]
    assert not bad


def test_depth_argument_is_a_line_through_the_measured_depths() -> None:
    z = np.array([10.0, 0.0, 12.5, 13.5, 14.0])
    det = np.array([True, False, True, True, True])
    line = depth_argument(z, det)
    slope, icpt = np.polyfit([0, 2, 3, 4], [10.0, 12.5, 13.5, 14.0], 1)
    np.testing.assert_allclose(line, icpt + slope * np.arange(5))
    assert depth_argument(np.array([7.0, 0.0]), np.array([True, False])).tolist() == [7.0, 7.0]


@pytest.fixture(scope="module")
def white_fit() -> tuple[SelfFit, FitData]:
    """A full self-fit on a ρ = 0 (white) simulated detector: every AR coefficient fits near 0."""
    sim = simulate_axis_model(default_truth(0.0, 1.0), n=100, t=32, seed=4)
    data = fit_data(sim.meas, sim.detected, scores=np.random.default_rng(0).uniform(0.5, 1.0, 500))
    return self_fit(data, maxiter=40), data


def test_tail_e_step_and_smoother_at_rho_zero(white_fit: tuple[SelfFit, FitData]) -> None:
    fit, _ = white_fit
    assert 0.0 <= fit.tail.prob < 1.0 and fit.tail.scale >= 1.0
    assert not any(fit.raw_axes), fit.gain  # every axis has noise to remove
    sim = simulate_axis_model(default_truth(0.0, 1.0), n=60, t=32, seed=9)
    for kind in ("robust", "cv"):
        est = SelfFitAgent(fit, kind).estimate_arrays(sim.meas, sim.detected)
        assert np.all(np.isfinite(est))
        d = sim.detected
        for a in (0, Z):  # x and the depth: the smoother removes a large share of the error
            err_raw = np.sqrt(np.mean((sim.meas[..., a] - sim.truth[..., a])[d] ** 2))
            err_fit = np.sqrt(np.mean((est[..., a] - sim.truth[..., a])[d] ** 2))
            assert err_fit < 0.85 * err_raw, (kind, a, err_fit, err_raw)


def test_noiseless_files_are_kept_raw() -> None:
    """A detector that reports the truth: no fitted model predicts it better than the measurement, so
    the safety rule keeps every axis raw and the agent returns the measurements."""
    truth = replace(default_truth(0.0, 1.0), s=np.full(POSE_DIM, 1e-5), b=np.full(POSE_DIM, 1e-9))
    sim = simulate_axis_model(truth, n=40, t=32, seed=2)
    fit = self_fit(fit_data(sim.meas, sim.detected), maxiter=30, tail=False)
    assert all(fit.raw_axes), fit.gain
    est = SelfFitAgent(fit).estimate_arrays(sim.meas, sim.detected)
    np.testing.assert_array_equal(est[sim.detected], sim.meas[sim.detected])


def test_store_round_trip_and_refusals(white_fit: tuple[SelfFit, FitData], tmp_path: Path) -> None:
    fit, _ = white_fit
    run = write_fit(tmp_path / "run", fit, provenance={"detections": "somewhere"})
    assert sorted(p.name for p in run.iterdir()) == ["kf_tuned.json", "selffit.json"]
    back = read_fit(run)
    assert back.to_dict() == json.loads(json.dumps(fit.to_dict()))
    a, b = SelfFitAgent(fit), SelfFitAgent(back)
    sim = simulate_axis_model(default_truth(0.0, 1.0), n=5, t=20, seed=5)
    np.testing.assert_allclose(
        a.estimate_arrays(sim.meas, sim.detected), b.estimate_arrays(sim.meas, sim.detected)
    )
    write_fit(run, fit)  # rewriting replaces the folder, no partial folder left
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    with pytest.raises(ValueError, match="not a self-fit file"):
        read_fit(run / "kf_tuned.json")
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"format": "kalpose-selffit", "params": {}}))
    with pytest.raises(ValueError, match="not a self-fit"):
        read_fit(other)
    with pytest.raises(FileNotFoundError, match="kalpose fit --out RUN"):
        read_fit(tmp_path / "nothing")


def test_fingerprint_silent_on_own_files_names_another_detector(white_fit: tuple[SelfFit, FitData]) -> None:
    fit, _ = white_fit
    truth = default_truth(0.0, 1.0)
    own = simulate_axis_model(truth, n=100, t=32, seed=11)  # same detector, other cars
    sc = np.random.default_rng(1).uniform(0.5, 1.0, 500)
    assert check_fingerprint(fit, fit_data(own.meas, own.detected, scores=sc)) == []
    noisy = replace(truth, s=5 * truth.s, b=5 * truth.b)
    other = simulate_axis_model(noisy, n=100, t=32, seed=12, miss_prob=0.4)
    warn = check_fingerprint(fit, fit_data(other.meas, other.detected, scores=sc * 0.1))
    text = "\n".join(warn)
    assert "innovations" in text and "another detector" in text
    assert "miss rate" in text and "median score" in text
    assert any(w.startswith("z innovations") for w in warn)
