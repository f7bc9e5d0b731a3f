"""Benchmark: the batched KF (agents.kalman) against a per-window filterpy loop.

Both filter the same ``n_windows`` linear-gaussian windows with the source's true model (the
exact prior, first frame update-only) in one run, side by side; the outputs are checked to agree.

    python benchmarks/bench_kf.py            # prints JSON

Reported (CPU seconds, best of a few runs for the fast paths):

* ``kf_batched_s`` — ``kf_filter`` (means, innovations, log-likelihoods; covariances stored once
  per detection pattern, all available through the result);
* ``kf_batched_full_cov_s`` — the same plus materialising the (N, T, 7, 7) covariances;
* ``kf_batched_per_window_cov_s`` — the general path (one covariance recursion per window, the
  one a depth-dependent R needs);
* ``filterpy_loop_s`` — ``KalmanFilter.batch_filter`` per window;
* ``kf_speedup_vs_filterpy`` = filterpy_loop_s / kf_batched_s (target ≥ 100), and the speedups
  of the two other variants.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents.kalman import kf_filter, spec_from_linear_gaussian
from kalpose_env.windows import build_windows


def _best(fn, repeats: int) -> float:  # type: ignore[no-untyped-def]
    best = np.inf
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return float(best)


def bench_kf(
    n_windows: int = 10000, repeats: int = 3, baseline_windows: int | None = None
) -> dict[str, float]:
    """Time the batched KF and a filterpy loop over the same ``n_windows`` windows (CPU seconds).

    ``baseline_windows``: run filterpy on that many of them only and scale its time to all (the
    loop is linear in the windows); None: all. ``kf_per_axis_s``: the per-axis path the agents run
    (:func:`agents.kalman.estimate.estimate_poses`, filter only)."""
    from filterpy.kalman import KalmanFilter

    from agents.kalman.estimate import estimate_poses

    ds = build_windows("linear-gaussian", split="subval", n_tracks=n_windows)
    meas, det = np.asarray(ds.meas), np.asarray(ds.detected)
    model = ds.model
    assert model is not None
    spec = spec_from_linear_gaussian(model)
    t = ds.window
    kf_filter(meas[:100], det[:100], spec)  # warm-up

    t_batched = _best(lambda: kf_filter(meas, det, spec), repeats)
    t_full = _best(lambda: kf_filter(meas, det, spec).P, repeats)
    t_general = _best(lambda: kf_filter(meas, det, spec, share_cov=False), max(1, repeats - 1))
    t_axis = _best(lambda: estimate_poses(spec, meas, det), repeats)

    Fs = [np.eye(7)] + [model.F] * (t - 1)
    Qs = [np.zeros((7, 7))] + [model.Q] * (t - 1)
    nb = len(ds) if baseline_windows is None else min(baseline_windows, len(ds))
    mus = np.empty((nb, t, 7))
    t0 = time.process_time()
    for i in range(nb):
        kf = KalmanFilter(dim_x=7, dim_z=4)
        kf.x = model.m0.copy()
        kf.P = model.P0.copy()
        kf.F, kf.H, kf.Q, kf.R = model.F, model.H, model.Q, model.R
        mus[i] = kf.batch_filter(meas[i], Fs=Fs, Qs=Qs)[0]
    t_filterpy = (time.process_time() - t0) / nb * len(ds)

    r = kf_filter(meas[:nb], det[:nb], spec)
    err = float(np.max(np.abs(r.x - mus)) / np.max(np.abs(mus)))
    err_axis = float(
        np.max(np.abs(estimate_poses(spec, meas[:nb], det[:nb]) - mus[..., :4])) / np.max(np.abs(mus))
    )
    return {
        "n_windows": float(len(ds)),
        "window": float(t),
        "kf_batched_s": t_batched,
        "kf_batched_full_cov_s": t_full,
        "kf_batched_per_window_cov_s": t_general,
        "kf_per_axis_s": t_axis,
        "filterpy_loop_s": t_filterpy,
        "filterpy_windows": float(nb),
        "kf_speedup_vs_filterpy": t_filterpy / t_batched,
        "kf_full_cov_speedup_vs_filterpy": t_filterpy / t_full,
        "kf_per_window_cov_speedup_vs_filterpy": t_filterpy / t_general,
        "kf_shared_per_axis_vs_filterpy": t_filterpy / t_axis,
        "max_rel_diff_vs_filterpy": err,
        "max_rel_diff_per_axis_vs_filterpy": err_axis,
    }


if __name__ == "__main__":
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 10000
    print(json.dumps(bench_kf(n), indent=2))
