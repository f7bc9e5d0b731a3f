"""Fit the KF / RTS noise of a scenario and store it: :func:`fit_and_store` and the
``python -m agents.kalman`` / ``kalpose fit-kf`` command line.

It picks the search — :func:`agents.kalman.fit.fit_noise` (scipy) or
:func:`agents.kalman.fastfit.fit_noise_fast` (exact gradients) — so that neither of those modules
needs the other; the fits land in ``agents/params/kf_tuned.json`` or ``RUN/kf_tuned.json``
(:mod:`agents.kalman.params`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from collections.abc import Sequence
from typing import Any

import numpy as np

from agents.kalman.fit import FIT_METHODS, OBJECTIVES, RUN_PARAMS_NAME, fit_noise
from agents.kalman.params import (
    PARAMS_PATH,
    FitResult,
    default_settings,
    frame_key,
    store_fit,
)
from kalpose_env.ego import check_frame
from kalpose_env.windows import scenario_windows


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
    from agents.kalman.fastfit import fit_noise_fast  # imports torch: only when fitting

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
