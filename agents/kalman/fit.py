"""Noise fitting for the model-based KF / RTS on training windows (``python -m agents.kalman``).

Two objectives over the log noise scales θ = log([q_std, r_std, (r_depth), init_vel_std]):

* ``"ml"`` — maximum likelihood: maximise the summed innovation log-likelihood
  ``Σ_k ℓ_k`` of the filter (a direct search, L-BFGS-B with finite-difference gradients). The
  first valid measurement of a track initialises it, so this is the likelihood of the rest of
  the track given it (exact for a diffuse position prior).
* ``"paper-kf"`` / ``"paper-rts"`` — minimise the mean paper loss (``metrics.paper_loss``:
  ``|Δx|+|Δy|+|Δz|+1−cos Δyaw``) of the filter / smoother output against ground truth over the
  detected frames (Nelder–Mead, started from the ML solution, r_std held at the ML value:
  the estimates depend only on the noise ratios per axis).

Fits in the world frame (``T_world_cam=`` / ``--frame world``): the filter runs on the
measurements moved into each window's first camera frame with its R moved along
(:func:`~agents.kalman.estimate.estimate_poses_world`); the likelihood is the world-frame filter's,
the paper loss is scored on the estimates moved back into the camera frame. Stored under the key
``SCENARIO@world`` (:func:`agents.kalman.params.frame_key`).

The fitted values are stored in ``agents/params/kf_tuned.json`` (:mod:`agents.kalman.params`).
Regenerate them with ``python -m agents.kalman linear-gaussian --models cv ca`` (or
:func:`agents.kalman.fit_cli.fit_and_store`). ``kalpose fit-kf SCENARIO`` is the same command
line; it fits with exact gradients by default (``--method fast``, :mod:`agents.kalman.fastfit`, a
progress line every 10 iterations) and ``--method scipy`` runs the searches above. A user's detections:
``kalpose fit-kf kitti-file --detections DIR [--sequences …] --out RUN`` fits on those files and
writes ``RUN/kf_tuned.json``, which ``kalpose compare / debug / smooth --weights RUN`` read.
"""

from __future__ import annotations

import time
from typing import Final

import numpy as np
import numpy.typing as npt
from scipy import optimize

from agents.kalman.estimate import estimate_poses, pose_fallback
from agents.kalman.filter import kf_filter
from agents.kalman.models import FIXED_NOISE, MONO_NOISE, KFNoise
from agents.kalman.params import (
    FitResult,
    FitSettings,
    spec_for,
)
from kalpose_env.ego import poses_to_camera, poses_to_world, relative_to_first
from kalpose_env.geometry import POSE_DIM
from kalpose_env.metrics import paper_loss

FloatArray = npt.NDArray[np.float64]
OBJECTIVES: Final[tuple[str, ...]] = ("ml", "paper-kf", "paper-rts")
#: How :func:`agents.kalman.fit_cli.fit_and_store` searches: ``scipy`` (this module) or ``fast``
#: (exact gradients).
FIT_METHODS: Final[tuple[str, ...]] = ("scipy", "fast")
#: File name of the fits in a run directory (``--out RUN``; ``--weights RUN`` reads it).
RUN_PARAMS_NAME: Final[str] = "kf_tuned.json"
_LOG_LO, _LOG_HI = np.log(1e-5), np.log(1e3)


def _n_vel(settings: FitSettings) -> int:
    return 3 if settings.yaw_order == 0 else POSE_DIM


def noise_to_theta(noise: KFNoise, settings: FitSettings, *, fit_r: bool = True) -> FloatArray:
    """Log of the free noise scales (q_std, [r_std], [r_depth], init_vel_std).

    ``fit_r=False`` keeps r_std fixed: the estimates (means) of a filter are invariant under
    scaling Q, R and the initial covariance of one axis together, so a loss on the estimates
    alone (the paper loss) identifies only their ratios; fixing r_std at the ML value removes
    that redundant direction per axis.
    """
    parts = [noise.q_std] + ([noise.r_std] if fit_r else [])
    if settings.depth_dependent:
        parts.append(tuple(max(b, 1e-4) for b in noise.r_depth))
    parts.append(noise.init_vel_std[: _n_vel(settings)])
    return np.log(np.concatenate([np.asarray(p, dtype=np.float64) for p in parts]))


def theta_to_noise(theta: FloatArray, settings: FitSettings, base: KFNoise, *, fit_r: bool = True) -> KFNoise:
    """Inverse of :func:`noise_to_theta` (the rest taken from ``base``)."""
    v = np.exp(np.clip(theta, _LOG_LO, _LOG_HI))
    q = v[:4]
    r, i = (v[4:8], 8) if fit_r else (np.asarray(base.r_std), 4)
    rd = base.r_depth
    if settings.depth_dependent:
        rd = tuple(v[i : i + 4])
        i += 4
    nv = _n_vel(settings)
    vel = (*v[i : i + nv], *base.init_vel_std[nv:])
    return KFNoise(
        q_std=tuple(q),
        r_std=tuple(r),
        r_depth=rd if settings.depth_dependent else (0.0,) * POSE_DIM,
        init_vel_std=tuple(vel),
        init_acc_std=base.init_acc_std,
    )


def world_inputs(
    meas: npt.ArrayLike, detected: npt.ArrayLike, T_world_cam: npt.ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """``(meas_ref, T_ref_cam)``: the measurements moved into each window's first camera frame
    (0 where not detected) and the camera poses in it, as the world-frame filters use them."""
    T_ref = relative_to_first(T_world_cam)
    det = np.asarray(detected, dtype=bool)
    z = np.where(det[..., None], np.asarray(meas, dtype=np.float64), 0.0)
    return np.where(det[..., None], poses_to_world(z, T_ref), 0.0), T_ref


def negative_loglik(
    noise: KFNoise,
    settings: FitSettings,
    meas: FloatArray,
    detected: npt.NDArray[np.bool_],
    T_filter_cam: FloatArray | None = None,
) -> float:
    """Mean negative innovation log-likelihood per updated frame (``T_filter_cam``: ``meas`` are
    poses in that frame, :func:`world_inputs`)."""
    r = kf_filter(meas, detected, spec_for(noise, settings), T_filter_cam=T_filter_cam)
    n = max(int(r.updated.sum()), 1)
    return float(-r.loglik.sum() / n)


def mean_paper_loss(
    noise: KFNoise,
    settings: FitSettings,
    meas: FloatArray,
    detected: npt.NDArray[np.bool_],
    gt: FloatArray,
    *,
    smoother: bool,
    mask: npt.NDArray[np.bool_] | None = None,
    T_filter_cam: FloatArray | None = None,
) -> float:
    """Mean paper loss of the filter (or smoother) output over ``mask`` (default: detected),
    against camera-frame ``gt``; with ``T_filter_cam`` the filter runs on ``meas`` in that frame
    (:func:`world_inputs`) and its output is moved back into the camera frame first."""
    spec = spec_for(noise, settings)
    est = estimate_poses(spec, meas, detected, smoother=smoother, T_filter_cam=T_filter_cam)
    if T_filter_cam is not None:
        est = poses_to_camera(est, T_filter_cam)
        est[~np.asarray(detected, dtype=bool).any(axis=1)] = pose_fallback(spec)
    loss = paper_loss(est, gt)
    sel = np.asarray(detected, dtype=bool) if mask is None else mask
    return float(loss[sel].mean()) if sel.any() else float(loss.mean())


def fit_noise(
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    gt: npt.ArrayLike | None,
    settings: FitSettings,
    *,
    objective: str = "ml",
    init: KFNoise | None = None,
    maxiter: int = 200,
    T_world_cam: npt.ArrayLike | None = None,
) -> FitResult:
    """Fit the noise scales of a model-based KF on training windows.

    Args:
        meas, detected, gt: training windows (N, T, 4), (N, T), (N, T, 4) (gt unused by "ml").
        settings: model and angle options (:class:`FitSettings`).
        objective: ``"ml"``, ``"paper-kf"`` or ``"paper-rts"`` (module docstring).
        init: starting noise (default: the generic defaults; paper objectives start from an ML
            fit when not given).
        maxiter: optimiser iterations.
        T_world_cam: (N, T, 4, 4) ego poses: fit the filter run in the world frame (module
            docstring); None: in the camera frame.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; valid: {', '.join(OBJECTIVES)}")
    t0 = time.perf_counter()
    z = np.asarray(meas, dtype=np.float64)
    det = np.asarray(detected, dtype=bool)
    T_ref: FloatArray | None = None
    if T_world_cam is not None:
        z, T_ref = world_inputs(z, det, T_world_cam)
    base = init or (MONO_NOISE if settings.depth_dependent else FIXED_NOISE)
    if objective == "ml":

        def f(theta: FloatArray) -> float:
            return negative_loglik(theta_to_noise(theta, settings, base), settings, z, det, T_ref)

        th0 = noise_to_theta(base, settings)
        res = optimize.minimize(
            f,
            th0,
            method="L-BFGS-B",
            bounds=[(_LOG_LO, _LOG_HI)] * len(th0),
            options={"maxiter": maxiter, "eps": 1e-5},
        )
    else:
        if gt is None:
            raise ValueError(f"objective {objective!r} needs the ground truth gt")
        g = np.asarray(gt, dtype=np.float64)
        if init is None:
            base = fit_noise(
                meas, det, None, settings, objective="ml", maxiter=maxiter, T_world_cam=T_world_cam
            ).noise
        smoother = objective == "paper-rts"

        def f(theta: FloatArray) -> float:
            noise = theta_to_noise(theta, settings, base, fit_r=False)
            return mean_paper_loss(noise, settings, z, det, g, smoother=smoother, T_filter_cam=T_ref)

        th0 = noise_to_theta(base, settings, fit_r=False)
        res = optimize.minimize(
            f,
            th0,
            method="Nelder-Mead",
            options={"maxiter": maxiter * 4, "xatol": 1e-3, "fatol": 1e-7, "adaptive": True},
        )
    noise = theta_to_noise(np.asarray(res.x), settings, base, fit_r=objective == "ml")
    wall = time.perf_counter() - t0
    return FitResult(
        noise, settings, objective, float(res.fun), int(res.nfev), len(z), z.shape[1], wall, maxiter
    )
