"""Ablation of the improved EDLKF recipe on linear-gaussian: each switch turned off alone.

    python benchmarks/edlkf_recipe_ablation.py --iterations 1000 --out runs/recipe/ablation

Trains ``online-v2`` (the causal EDLKF) once per row, one run after another on one thread (a run
directory that already holds the checkpoint is reused), then scores every run on linear-gaussian
subval beside ``kf-true`` (the MMSE optimum) exactly as ``kalpose compare --scenario
linear-gaussian --agents kf-true,edlkf-online-v2 --weights RUN`` does, and prints a Markdown
table: the subval MSE (dB) and the gap to kf-true. Rows:

* ``improved`` — ``TrainArgs.from_recipe("improved")`` with ``--iterations`` (a short run unless
  ``--iterations 5000``, the recipe's own);
* ``− SWITCH`` — the same with that one switch back at the paper's value;
* ``paper`` — the paper recipe at the same number of iterations.

The detector of linear-gaussian never misses a frame, so ``missed`` (skip: predict only, mask to
the gain) has no row: there it changes nothing. ``--json F`` also writes the table's numbers.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents.checkpoint import exists
from kalpose_env.atomic import atomic_write_json
from train.evaluate import CompareArgs, run_compare
from train.supervised import TrainArgs, run_training

SCENARIO = "linear-gaussian"
ROLE = "online-v2"

#: Row label → (run directory name, TrainArgs fields on top of the improved recipe; ``edlkf`` is
#: appended to the recipe's overrides, so it wins).
ROWS: dict[str, tuple[str, dict[str, Any]]] = {
    "improved": ("improved", {}),
    "− lr schedule (constant lr 1e-3)": ("no-schedule", {"lr_schedule": "constant", "lr": 1e-3}),
    "− first-measurement init (zero)": ("no-init", {"edlkf": (("init", "zero"),)}),
    "− diagonal gain (full 4×4, bounded)": ("no-diagonal", {"edlkf": (("gain", "full"),)}),
    "− gain bound (unbounded diagonal)": ("no-bound", {"edlkf": (("gain_bound", 0.0),)}),
    "− fresh data (one fixed draw)": ("no-fresh", {"fresh_data": 0}),
    "− MSE loss and selection (paper loss, val loss)": ("no-mse", {"loss": "paper", "select": "val-loss"}),
}


def train_args(label: str, iterations: int, seed: int, out: Path) -> TrainArgs:
    """The arguments of one row's training run (``paper``: the paper recipe)."""
    name, fields = ("paper", {}) if label == "paper" else ROWS[label]
    common = {
        "scenario": SCENARIO,
        "roles": (ROLE,),
        "iterations": iterations,
        "seed": seed,
        "out": str(out / f"s{seed}-{name}"),
        "progress": False,
        "threads": 1,
    }
    return TrainArgs.from_recipe("paper" if label == "paper" else "improved", **common, **fields)


def score(run: str | None) -> dict[str, float]:
    """Subval MSE (dB) of the run's edlkf-online-v2 (None: the shipped edlkf-online) and kf-true's."""
    agents = ("kf-true", "edlkf-online-v2") if run else ("kf-true", "edlkf-online")
    res = run_compare(CompareArgs(scenario=SCENARIO, agents=agents, weights=run))["agents"]
    kf = float(res["kf-true"]["mse_db"])
    mse = float(res[agents[1]]["mse_db"])
    return {"mse_db": mse, "kf_true_db": kf, "gap_db": mse - kf}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=1000, help="optimiser steps of every run")
    p.add_argument("--seed", type=int, default=0, help="training seed of every run")
    p.add_argument("--out", type=Path, default=Path("runs/recipe/ablation"), help="parent of the runs")
    p.add_argument("--rows", default=None, help="comma-separated row indices to run (default: all)")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    ns = p.parse_args()
    labels = [*ROWS, "paper"]
    if ns.rows:
        labels = [labels[int(i)] for i in ns.rows.split(",")]
    table: list[dict[str, Any]] = [{"row": "shipped edlkf-online (paper, 4000 it)", **score(None)}]
    for label in labels:
        args = train_args(label, ns.iterations, ns.seed, ns.out)
        run = args.run_dir()
        if not exists(run / ROLE):
            run_training(args)
        with (run / f"{ROLE}.log.csv").open(newline="") as fh:
            wall = float(list(csv.DictReader(fh))[-1]["seconds"])
        table.append({"row": label, "run": str(run), "train_s": wall, **score(str(run))})
    print(f"linear-gaussian subval, edlkf-online-v2 ({ROLE}), {ns.iterations} iterations, seed {ns.seed}")
    print("| recipe | MSE dB | gap to kf-true dB | training s |")
    print("|---|---:|---:|---:|")
    for r in table:
        secs = f"{r['train_s']:.0f}" if "train_s" in r else ""
        print(f"| {r['row']} | {r['mse_db']:.3f} | {r['gap_db']:+.3f} | {secs} |")
    print(f"kf-true {table[0]['kf_true_db']:.3f} dB")
    if ns.json is not None:
        atomic_write_json(ns.json, {"iterations": ns.iterations, "seed": ns.seed, "rows": table})
    return 0


if __name__ == "__main__":
    sys.exit(main())
