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
:func:`fit_and_store`). ``kalpose fit-kf SCENARIO`` is the same command line; it fits with exact
gradients by default (``--method fast``, :mod:`agents.kalman.fastfit`, a progress line every 10
iterations) and ``--method scipy`` runs the searches above. A user's detections:
``kalpose fit-kf kitti-file --detections DIR [--sequences …] --out RUN`` fits on those files and
writes ``RUN/kf_tuned.json``, which ``kalpose compare / debug / smooth --weights RUN`` read.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from collections.abc import Sequence
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from scipy import optimize

from agents.kalman.estimate import estimate_poses, pose_fallback
from agents.kalman.filter import kf_filter
from agents.kalman.models import FIXED_NOISE, MONO_NOISE, KFNoise
from agents.kalman.params import (
    PARAMS_PATH,
    FitResult,
    FitSettings,
    default_settings,
    frame_key,
    spec_for,
    store_fit,
)
from kalpose_env.ego import check_frame, poses_to_camera, poses_to_world, relative_to_first
from kalpose_env.geometry import POSE_DIM
from kalpose_env.metrics import paper_loss
from kalpose_env.windows import scenario_windows

FloatArray = npt.NDArray[np.float64]
OBJECTIVES: Final[tuple[str, ...]] = ("ml", "paper-kf", "paper-rts")
#: How :func:`fit_and_store` searches: ``scipy`` (this module) or ``fast`` (exact gradients).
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


def fit_and_store(
    scenario: str,
    models: Sequence[str] = ("cv",),
    objectives: Sequence[str] = OBJECTIVES,
    *,
    seed: int = 0,
    max_windows: int | None = 2000,
    maxiter: int = 200,
    path: str | os.PathLike[str] = PARAMS_PATH,
    frame: str = "camera",
    method: str = "scipy",
    **options: Any,
) -> dict[str, dict[str, FitResult]]:
    """Fit the noise of each model × objective on the scenario's ``subtrain`` split and store it.

    ``max_windows`` subsamples the training windows (evenly, deterministic) to bound the time;
    ``frame="world"`` fits the world-frame filter (stored under ``SCENARIO@world``);
    ``method``: ``"scipy"`` (:func:`fit_noise`) or ``"fast"`` (exact gradients,
    :func:`agents.kalman.fastfit.fit_noise_fast`; camera frame only); ``options`` go to
    :func:`~kalpose_env.windows.scenario_windows` (``detections``, ``sequences``, ``kitti_root`` …).

    Raises:
        ValueError: an unknown method, ``fast`` in the world frame, or training windows without a
            single detected frame (a fit on missed frames would only return its start).
        FileNotFoundError: a detections directory without the file of a training sequence.
    """
    check_frame(frame)
    if method not in FIT_METHODS:
        raise ValueError(f"unknown fit method {method!r}; valid: {', '.join(FIT_METHODS)}")
    if method == "fast" and frame != "camera":
        raise ValueError("the fast fit runs the camera-frame filter only; use method 'scipy' for frame world")
    ds = scenario_windows(scenario, "subtrain", seed=seed, **options).spread(max_windows)
    meas, det, gt = ds.meas, ds.detected, ds.gt
    if not np.asarray(det).any():
        raise ValueError(
            f"the subtrain windows of {scenario!r} hold no detected frame: nothing to fit the noise to"
        )
    poses = ds.T_world_cam if frame == "world" else None
    out: dict[str, dict[str, FitResult]] = {}
    for model in models:
        settings = default_settings(scenario, model)
        if method == "fast":
            from agents.kalman.fastfit import fit_noise_fast  # fastfit imports this module

            ml = fit_noise_fast(meas, det, gt, settings, objective="ml", maxiter=maxiter)
        else:
            ml = fit_noise(meas, det, gt, settings, objective="ml", maxiter=maxiter, T_world_cam=poses)
        out[model] = {}
        for obj in objectives:
            if obj == "ml":
                fit = ml
            elif method == "fast":
                fit = fit_noise_fast(meas, det, gt, settings, objective=obj, init=ml.noise, maxiter=maxiter)
            else:
                fit = fit_noise(
                    meas, det, gt, settings, objective=obj, init=ml.noise, maxiter=maxiter, T_world_cam=poses
                )
            store_fit(frame_key(scenario, frame), fit, split="subtrain", seed=seed, path=path)
            out[model][obj] = fit
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m agents.kalman SCENARIO [--models cv ca] [--objectives ...]`` (= ``kalpose
    fit-kf``); ``--detections DIR`` fits on a directory of result files, ``--out RUN`` stores the
    fits in ``RUN/kf_tuned.json`` instead of the shipped file."""
    ap = argparse.ArgumentParser(prog="kalpose fit-kf", description=__doc__.split("\n")[0])
    ap.add_argument("scenario")
    ap.add_argument("--models", nargs="+", default=["cv"])
    ap.add_argument("--objectives", nargs="+", default=list(OBJECTIVES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-windows", type=int, default=2000)
    ap.add_argument("--maxiter", type=int, default=200)
    ap.add_argument("--path", default=None, help=f"fits file to merge into (default {PARAMS_PATH})")
    ap.add_argument("--out", default=None, help=f"run directory: store the fits in OUT/{RUN_PARAMS_NAME}")
    ap.add_argument(
        "--frame", default="camera", choices=("camera", "world"), help="fit the camera- or world-frame filter"
    )
    ap.add_argument(
        "--method",
        default="fast",
        choices=FIT_METHODS,
        help="fast: exact gradients (default, camera frame); scipy: finite differences / Nelder-Mead",
    )
    ap.add_argument("--detections", default=None, help="directory of KITTI result files (file scenarios)")
    ap.add_argument("--sequences", type=int, nargs="+", default=None, help="training sequences")
    ap.add_argument("--kitti-root", default=None, help="KITTI tracking root (or KALPOSE_KITTI_ROOT)")
    a = ap.parse_args(argv)
    if a.out is not None and a.path is not None:
        ap.error("give --out RUN or --path FILE, not both")
    path = os.path.join(a.out, RUN_PARAMS_NAME) if a.out is not None else (a.path or str(PARAMS_PATH))
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(message)s")
    options: dict[str, Any] = {}
    if a.detections is not None:
        options["detections"] = a.detections
    if a.sequences is not None:
        options["sequences"] = a.sequences
    if a.kitti_root is not None:
        options["kitti_root"] = a.kitti_root
    res = fit_and_store(
        a.scenario,
        a.models,
        a.objectives,
        seed=a.seed,
        max_windows=a.max_windows,
        maxiter=a.maxiter,
        path=path,
        frame=a.frame,
        method=a.method,
        **options,
    )
    print(f"stored the {a.scenario} fits in {path}")
    for model, fits in res.items():
        for obj, fit in fits.items():
            print(
                json.dumps(
                    {
                        "model": model,
                        "objective": obj,
                        "value": fit.value,
                        "n_eval": fit.n_eval,
                        "noise": fit.noise.to_dict(),
                    }
                )
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
