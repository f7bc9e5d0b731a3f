"""Does the unsupervised fit recover a detector's noise from its detections alone? (issue #24)

A detector that follows the self-fit's model exactly (:func:`agents.selffit.simulate.simulate_axis_model`:
constant-velocity cars, a random-walk heading, measurement noise ``σ = s + b·depth`` with AR(1)
correlation ρ and a white share, 10 % missed frames) is drawn with known parameters
(:func:`agents.selffit.simulate.default_truth`), fitted by maximum likelihood on its measurements
alone (:func:`agents.selffit.fit.ml_fit`, no truth read), and every fitted value is printed beside
its true one with the stated tolerance (:data:`agents.selffit.simulate.TOLERANCES`: relative for
``q`` and σ, absolute for ρ, the white share and the lag-1 correlation of the noise).

At ρ = 0 the white share is not a parameter (all of the noise is white) and is not listed. What
detections alone cannot tell apart (a constant depth bias, slow AR(1) errors against slow
manoeuvres) is not in this model: see :mod:`agents.selffit`. One table per ρ::

    .venv/bin/python benchmarks/selffit_recovery.py [--rho 0,0.7] [--tracks 200] [--frames 32] [--seed 1]
"""

from __future__ import annotations

import argparse
import time

from agents.selffit import fit_data
from agents.selffit.fit import ml_fit
from agents.selffit.simulate import default_truth, recovery, simulate_axis_model


def table(rho: float, tracks: int, frames: int, seed: int) -> tuple[str, int, int]:
    """The Markdown recovery table at ``rho`` and (rows within tolerance, rows)."""
    truth = default_truth(rho, 1.0 if rho == 0 else 0.3)
    sim = simulate_axis_model(truth, n=tracks, t=frames, seed=seed)
    t0 = time.perf_counter()
    fitted, _ = ml_fit(fit_data(sim.meas, sim.detected), ar=True, maxiter=60)
    secs = time.perf_counter() - t0
    rows = recovery(truth, fitted)
    lines = [
        f"ρ = {rho:g}: {tracks} tracks × {frames} frames, fit {secs:.1f} s",
        "",
        "| parameter | axis | true | fitted | tolerance | within |",
        "|---|---|---:|---:|---:|:---:|",
    ]
    for r in rows:
        tol = f"{r.tol:.0%} rel." if r.relative else f"± {r.tol:g}"
        ok = "yes" if r.ok else "NO"
        lines.append(f"| {r.param} | {r.axis} | {r.true:.4g} | {r.fitted:.4g} | {tol} | {ok} |")
    ok = sum(r.ok for r in rows)
    return "\n".join(lines), ok, len(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rho", default="0,0.7", help="AR(1) coefficients of the noise, comma-separated")
    ap.add_argument("--tracks", type=int, default=200, help="simulated tracks")
    ap.add_argument("--frames", type=int, default=32, help="frames per track")
    ap.add_argument("--seed", type=int, default=1, help="simulation seed")
    args = ap.parse_args()
    for rho in (float(r) for r in args.rho.split(",") if r):
        text, ok, n = table(rho, args.tracks, args.frames, args.seed)
        print(text)
        print(f"\n{ok} of {n} parameters within tolerance\n")


if __name__ == "__main__":
    main()
