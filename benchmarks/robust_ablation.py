"""What is each piece of rts-robust-tuned worth? Each switch turned off alone, on the same windows.

Fits ``rts-robust-tuned`` on the scenario's subtrain windows once with every switch on and once
per switch turned off (:class:`~agents.kalman.robust_fit.RobustSwitches`; ``tail_em`` off keeps
the heavy-tail model but estimates the state in the forward pass only; ``motion=ca`` replaces the
constant-velocity prior; ``frame=camera`` smooths in the camera frame instead of the world
frame), scores each on the subval windows (detected frames) beside
``rts-cv-tuned`` and ``rts-oracle``, and prints a Markdown table (ARED, Mederr, Acc(π/6), ARED ×
rts-cv-tuned and × rts-oracle)::

    .venv/bin/python benchmarks/robust_ablation.py --scenario kitti-mono [--windows 2000] [--json F]
"""

from __future__ import annotations

import argparse
import logging
import time
from typing import Any

from agents import make_agent
from kalpose_env.atomic import atomic_write_json
from kalpose_env.metrics import evaluate
from kalpose_env.windows import scenario_windows

#: (row label, switch keywords) — every switch on, then each one off alone.
VARIANTS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("all on", {}),
    ("ar1 off", {"ar1": False}),
    ("heavy_tail off", {"heavy_tail": False}),
    ("tail_em off (forward weights)", {"tail_em": False}),
    ("prior_mix off", {"prior_mix": False}),
    ("bias off", {"bias": False}),
    ("yaw_clean off", {"yaw_clean": False}),
    ("motion ca (not cv)", {"motion": "ca"}),
    ("camera frame (not world)", {"frame": "camera"}),
)
KEYS = ("ared_pct", "mederr_deg", "acc_pi6_pct")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="kitti-mono", choices=("kitti-mono", "synthetic-mono"))
    ap.add_argument("--windows", type=int, default=None, help="evenly spread subval windows (default: all)")
    ap.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ds = scenario_windows(args.scenario).spread(args.windows)
    train = scenario_windows(args.scenario, "subtrain")
    rows: dict[str, dict[str, float]] = {}

    def score(label: str, name: str, **kw: Any) -> None:
        t0 = time.perf_counter()
        est = make_agent(name, scenario=args.scenario, train=train, **kw).estimate(ds)
        m = evaluate(est, ds.gt, ds.detected, ds.depth, ds.occlusion, "detected")
        rows[label] = {k: float(m[k]) for k in KEYS} | {"seconds": time.perf_counter() - t0}  # type: ignore[arg-type]
        logging.info("%s: %s", label, {k: round(v, 3) for k, v in rows[label].items()})

    score("rts-cv-tuned", "rts-cv-tuned")
    for label, kw in VARIANTS:
        score(label, "rts-robust-tuned", **kw)
    score("rts-oracle", "rts-oracle")
    cv, oracle = rows["rts-cv-tuned"]["ared_pct"], rows["rts-oracle"]["ared_pct"]
    print(f"{args.scenario} · subval · {ds.n_windows} windows · detected frames\n")
    print("| rts-robust-tuned | ARED % | Mederr ° | Acc(π/6) % | ARED ×rts-cv-tuned | ARED ×rts-oracle |")
    print("|---|---:|---:|---:|---:|---:|")
    for label, r in rows.items():
        print(
            f"| {label} | {r['ared_pct']:.3f} | {r['mederr_deg']:.3f} | {r['acc_pi6_pct']:.2f} | "
            f"{r['ared_pct'] / cv:.3f} | {r['ared_pct'] / oracle:.3f} |"
        )
    if args.json:
        atomic_write_json(args.json, {"scenario": args.scenario, "n_windows": ds.n_windows, "rows": rows})


if __name__ == "__main__":
    main()
