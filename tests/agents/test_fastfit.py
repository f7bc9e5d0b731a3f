"""The exact-gradient noise fit (agents.kalman.fastfit): same objectives as the numpy filter,
gradients equal to finite differences, fits reused by data hash."""

from __future__ import annotations

import numpy as np
import pytest

from agents.kalman.fastfit import fit_noise_fast, fit_or_reuse
from agents.kalman.fit import mean_paper_loss, negative_loglik, noise_to_theta
from agents.kalman.models import KFNoise
from agents.kalman.params import FitSettings, data_sha256, default_settings, read_params
from agents.kalman.torch_filter import AxisLayout, Windows, evaluate_objective, objective_and_grad
from kalpose_env.windows import build_windows


@pytest.fixture(scope="module")
def mono():  # type: ignore[no-untyped-def]
    """A small synthetic-mono subset: missed frames, flips, depth-dependent R."""
    return build_windows("synthetic", "mono", split="subtrain", seed=0).spread(150)


NOISE = KFNoise(
    q_std=(3.0, 0.8, 6.0, 0.1),
    r_std=(0.1, 0.03, 0.2, 0.06),
    r_depth=(0.01, 0.002, 0.04, 0.001),
    init_vel_std=(3.0, 0.5, 6.0, 0.5),
)


@pytest.mark.parametrize("model", ["cv", "ca"])
@pytest.mark.parametrize("objective", ["ml", "paper-kf", "paper-rts"])
def test_torch_objective_equals_the_numpy_filter(mono, model, objective):  # type: ignore[no-untyped-def]
    s = default_settings("synthetic-mono", model)
    if objective == "ml":
        ref = negative_loglik(NOISE, s, mono.meas, mono.detected)
    else:
        ref = mean_paper_loss(NOISE, s, mono.meas, mono.detected, mono.gt, smoother=objective == "paper-rts")
    got = evaluate_objective(NOISE, s, mono.meas, mono.detected, mono.gt, objective)
    assert got == pytest.approx(ref, rel=1e-10, abs=1e-12)


def test_torch_objective_fixed_r_without_angles(mono):  # type: ignore[no-untyped-def]
    s = FitSettings()  # linear-gaussian settings: no wrap, no flips, fixed R
    ref = mean_paper_loss(NOISE, s, mono.meas, mono.detected, mono.gt, smoother=True)
    assert evaluate_objective(NOISE, s, mono.meas, mono.detected, mono.gt, "paper-rts") == pytest.approx(
        ref, rel=1e-10
    )


@pytest.mark.parametrize("objective", ["ml", "paper-rts"])
def test_autograd_gradient_matches_finite_differences(mono, objective):  # type: ignore[no-untyped-def]
    s = default_settings("synthetic-mono", "cv")
    w = Windows.of(mono.meas, mono.detected, mono.gt)
    lay = AxisLayout.of(s)
    th = noise_to_theta(NOISE, s, fit_r=objective == "ml")
    _, g = objective_and_grad(th, w, s, NOISE, objective, lay)
    h = 1e-6
    fd = np.empty_like(th)
    for i in range(len(th)):
        e = np.zeros_like(th)
        e[i] = h
        fp, _ = objective_and_grad(th + e, w, s, NOISE, objective, lay)
        fm, _ = objective_and_grad(th - e, w, s, NOISE, objective, lay)
        fd[i] = (fp - fm) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-7)


def test_fast_fit_lowers_the_objective_and_is_reused(mono, tmp_path):  # type: ignore[no-untyped-def]
    s = default_settings("synthetic-mono", "cv")
    start = evaluate_objective(KFNoise(), s, mono.meas, mono.detected, None, "ml")
    fit = fit_noise_fast(mono.meas, mono.detected, None, s, objective="ml", maxiter=30)
    assert fit.value < start and fit.n_eval > 1
    assert fit.value == pytest.approx(negative_loglik(fit.noise, s, mono.meas, mono.detected), rel=1e-10)
    cache = tmp_path / "cache.json"
    a = fit_or_reuse(mono.meas, mono.detected, mono.gt, s, objective="paper-rts", maxiter=10, cache=cache)
    entries = read_params(cache)["entries"]
    sha = data_sha256(mono.meas, mono.detected, mono.gt, s, "paper-rts", 10)
    assert entries[f"data-{sha}"]["cv"]["paper-rts"]["data_sha256"] == sha
    assert len(entries) == 2  # the paper fit and the ML fit it started from
    b = fit_or_reuse(mono.meas, mono.detected, mono.gt, s, objective="paper-rts", maxiter=10, cache=cache)
    assert b.noise == a.noise and b.value == a.value
    other = np.array(mono.meas, copy=True)
    other[0, 0, 0] += 0.01  # different data: a new hash
    assert data_sha256(other, mono.detected, mono.gt, s, "paper-rts", 10) != sha
