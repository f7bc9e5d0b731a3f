"""How much faster is the exact-gradient noise fit than the finite-difference one, at the same optimum?

Fits the same KF noise twice on the same subtrain windows, in one run — ``agents.kalman.fit.fit_noise``
(scipy L-BFGS-B with finite-difference gradients for ML, Nelder–Mead for the paper loss) and
``agents.kalman.fastfit.fit_noise_fast`` (torch float64 autograd through the per-axis KF / RTS,
L-BFGS-B) — and prints, per objective, the objective each reached (evaluated by both
implementations), the evaluations and the seconds, and the speed-up. Then times one fast fit
(ML + paper loss) on ``--big`` windows.

    .venv/bin/python benchmarks/bench_fit.py --scenario kitti-mono --windows 2000 --objective paper-rts
"""

from __future__ import annotations

import argparse
import logging
import os
import time

import torch

from agents.kalman.fastfit import fit_noise_fast
from agents.kalman.fit import fit_noise, mean_paper_loss, negative_loglik
from agents.kalman.params import default_settings
from agents.kalman.torch_filter import evaluate_objective
from kalpose_env.windows import scenario_windows


def objective_numpy(noise, settings, ds, objective: str) -> float:  # type: ignore[no-untyped-def]
    if objective == "ml":
        return negative_loglik(noise, settings, ds.meas, ds.detected)
    return mean_paper_loss(noise, settings, ds.meas, ds.detected, ds.gt, smoother=objective == "paper-rts")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="kitti-mono")
    ap.add_argument("--model", default="cv")
    ap.add_argument("--windows", type=int, default=2000)
    ap.add_argument("--objective", default="paper-rts", choices=("paper-kf", "paper-rts", "ml"))
    ap.add_argument("--maxiter", type=int, default=200)
    ap.add_argument("--big", type=int, default=10000, help="windows of the timed large fast fit (0: skip)")
    ap.add_argument("--skip-old", action="store_true", help="only the fast fits")
    a = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    full = scenario_windows(a.scenario, "subtrain")
    ds = full.spread(a.windows)
    settings = default_settings(a.scenario, a.model)
    objectives = ["ml"] if a.objective == "ml" else ["ml", a.objective]
    print(f"{a.scenario} subtrain, {ds.n_windows} windows × {ds.window} frames, model {a.model}")
    rows = []
    old_ml = new_ml = None
    for obj in objectives:
        res = {}
        if not a.skip_old:
            t = time.perf_counter()
            old = fit_noise(
                ds.meas, ds.detected, ds.gt, settings, objective=obj, init=old_ml, maxiter=a.maxiter
            )
            res["old"] = (old, time.perf_counter() - t)
            old_ml = old.noise if obj == "ml" else old_ml
        t = time.perf_counter()
        new = fit_noise_fast(
            ds.meas, ds.detected, ds.gt, settings, objective=obj, init=new_ml, maxiter=a.maxiter
        )
        res["new"] = (new, time.perf_counter() - t)
        new_ml = new.noise if obj == "ml" else new_ml
        rows.append((obj, res))
    print()
    print("| objective | fit | objective (numpy) | objective (torch) | evaluations | seconds |")
    print("|---|---|---:|---:|---:|---:|")
    for obj, res in rows:
        for name, (fit, wall) in res.items():
            v_np = objective_numpy(fit.noise, settings, ds, obj)
            v_t = evaluate_objective(fit.noise, settings, ds.meas, ds.detected, ds.gt, obj)
            label = "scipy, finite differences" if name == "old" else "torch autograd"
            print(f"| {obj} | {label} | {v_np:.6f} | {v_t:.6f} | {fit.n_eval} | {wall:.1f} |")
    if not a.skip_old:
        print()
        for obj, res in rows:
            (o, to), (n, tn) = res["old"], res["new"]
            vo, vn = objective_numpy(o.noise, settings, ds, obj), objective_numpy(n.noise, settings, ds, obj)
            print(
                f"{obj}: speed-up {to / tn:.1f}× ({to:.1f} s → {tn:.1f} s), "
                f"objective new vs old {100 * (vn - vo) / abs(vo):+.3f} %"
            )
        to = sum(r["old"][1] for _, r in rows)
        tn = sum(r["new"][1] for _, r in rows)
        print(f"whole fit ({' + '.join(objectives)}): {to:.1f} s → {tn:.1f} s, {to / tn:.1f}×")
    if a.big:
        big = full.spread(a.big)
        t = time.perf_counter()
        ml = fit_noise_fast(big.meas, big.detected, big.gt, settings, objective="ml", maxiter=a.maxiter)
        fits = [ml]
        if a.objective != "ml":
            fits.append(
                fit_noise_fast(big.meas, big.detected, big.gt, settings, objective=a.objective, init=ml.noise)
            )
        wall = time.perf_counter() - t
        names = " + ".join(f.objective for f in fits)
        values = ", ".join(f"{f.value:.6f}" for f in fits)
        n_eval = sum(f.n_eval for f in fits)
        print(
            f"\nfast fit on {big.n_windows} windows ({names}): {wall:.1f} s, "
            f"objectives {values}, {n_eval} evaluations"
        )


if __name__ == "__main__":
    main()
