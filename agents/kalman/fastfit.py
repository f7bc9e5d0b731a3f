"""Noise fits in seconds: the KF / RTS objectives in torch (float64) with exact gradients.

:mod:`agents.kalman.fit` searches the noise scales with finite-difference gradients (L-BFGS-B,
one filter run per coordinate per step) and Nelder–Mead: minutes per fit, silent. This module
computes the *same* objectives — the mean negative innovation log-likelihood and the mean paper
loss of the filter / smoother — in torch, so one backward pass gives the exact gradient, and
hands value and gradient to L-BFGS-B. A log line per iteration reports progress.

The differentiable filter and objectives live in :mod:`agents.kalman.torch_filter`.

:func:`fit_noise_fast` is the drop-in replacement of :func:`~agents.kalman.fit.fit_noise`; the
paper objectives also use L-BFGS-B here (the gradient exists almost everywhere: the paper loss
has kinks at zero error and the flip decisions are piecewise constant), started from the ML fit.
"""

from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import optimize

from agents.kalman.fit import _LOG_HI, _LOG_LO, OBJECTIVES, noise_to_theta, theta_to_noise
from agents.kalman.models import FIXED_NOISE, MONO_NOISE, KFNoise
from agents.kalman.params import FitResult, FitSettings, data_sha256, default_fit_cache, find_fit, store_fit
from agents.kalman.torch_filter import AxisLayout, Windows, objective_and_grad

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
LOG = logging.getLogger(__name__)


def fit_noise_fast(
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    gt: npt.ArrayLike | None,
    settings: FitSettings,
    *,
    objective: str = "ml",
    init: KFNoise | None = None,
    maxiter: int = 200,
    log_every: int = 10,
) -> FitResult:
    """Fit the noise scales with exact gradients (same objectives, parameters and start as
    :func:`agents.kalman.fit.fit_noise`; L-BFGS-B for every objective). Logs one progress line
    every ``log_every`` iterations at INFO (objective value, evaluations, seconds)."""
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; valid: {', '.join(OBJECTIVES)}")
    t0 = time.perf_counter()
    base = init or (MONO_NOISE if settings.depth_dependent else FIXED_NOISE)
    if objective != "ml":
        if gt is None:
            raise ValueError(f"objective {objective!r} needs the ground truth gt")
        if init is None:
            ml = fit_noise_fast(meas, detected, None, settings, objective="ml", maxiter=maxiter)
            base = ml.noise
    w = Windows.of(meas, detected, gt if objective != "ml" else None)
    lay = AxisLayout.of(settings)
    fit_r = objective == "ml"
    th0 = noise_to_theta(base, settings, fit_r=fit_r)
    state: dict[str, Any] = {"nfev": 0, "it": 0, "f": float("nan")}

    def f(theta: FloatArray) -> tuple[float, FloatArray]:
        state["nfev"] += 1
        v, g = objective_and_grad(theta, w, settings, base, objective, lay)
        state["f"] = v
        return v, g

    def progress(_: FloatArray) -> None:
        state["it"] += 1
        if state["it"] % log_every == 0:
            LOG.info(
                "fit %s/%s: iteration %d, objective %.6f, %d evaluations, %.1f s",
                settings.model,
                objective,
                state["it"],
                state["f"],
                state["nfev"],
                time.perf_counter() - t0,
            )

    res = optimize.minimize(
        f,
        th0,
        jac=True,
        method="L-BFGS-B",
        bounds=[(_LOG_LO, _LOG_HI)] * len(th0),
        callback=progress,
        options={"maxiter": maxiter, "ftol": 1e-10, "gtol": 1e-8},
    )
    noise = theta_to_noise(np.asarray(res.x), settings, base, fit_r=fit_r)
    wall = time.perf_counter() - t0
    LOG.info(
        "fit %s/%s done: objective %.6f, %d evaluations, %.1f s (%s)",
        settings.model,
        objective,
        float(res.fun),
        int(res.nfev),
        wall,
        res.message,
    )
    n, t = np.asarray(detected).shape
    return FitResult(noise, settings, objective, float(res.fun), int(res.nfev), n, t, wall, maxiter)


def fit_or_reuse(
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    gt: npt.ArrayLike | None,
    settings: FitSettings,
    *,
    objective: str = "ml",
    maxiter: int = 200,
    cache: str | os.PathLike[str] | None = None,
) -> FitResult:
    """:func:`fit_noise_fast`, reusing a fit stored in ``cache`` for exactly the same data.

    The key is :func:`~agents.kalman.params.data_sha256` (windows, GT if read, settings,
    objective, maxiter). A miss fits (a paper objective first fits — or reuses — its ML start)
    and stores the result atomically under the pseudo-scenario ``data-<sha256>``. ``cache``
    None: :func:`~agents.kalman.params.default_fit_cache`.
    """
    path = Path(cache) if cache is not None else default_fit_cache()
    sha = data_sha256(meas, detected, gt, settings, objective, maxiter)
    hit = find_fit(sha, settings.model, objective, path) if path.exists() else None
    if hit is not None:
        noise, s, e = hit
        LOG.info(
            "fit %s/%s: reusing the stored fit of the same data (%s, %s…)", s.model, objective, path, sha[:12]
        )
        return FitResult(
            noise,
            s,
            objective,
            float(e["value"]),
            int(e["n_eval"]),
            int(e["n_windows"]),
            int(e.get("window", 20)),
            e.get("wall_s"),
            e.get("maxiter"),
        )
    init = None
    if objective != "ml":
        init = fit_or_reuse(meas, detected, None, settings, objective="ml", maxiter=maxiter, cache=path).noise
    fit = fit_noise_fast(meas, detected, gt, settings, objective=objective, init=init, maxiter=maxiter)
    store_fit(f"data-{sha}", fit, split="given", seed=0, path=path, data_sha256=sha)
    return fit
