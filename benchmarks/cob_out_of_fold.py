"""Does the learned COB lose by learning from in-sample branch estimates? (issue #11, finding 9)

The paper's learned COB is trained on the frozen branches' estimates of their *own* training
windows (``kalpose train``'s ``cob_data="train"``). The branches fitted that very detector noise, so
those estimates are better than the ones the COB will see on new data. ``cob_data="fresh"`` trains
it instead on a fresh detector draw of the same training tracks, which no branch saw
(:func:`train.supervised.cob.cob_windows`).

For every shipped training seed of each scenario, this script copies the shipped ``forward`` and
``backward`` branches into a run directory, trains the COB both ways with the paper's COB settings
(the seed's own validation split, 2000 iterations, the best validation checkpoint), and scores
``deepkalpose-learned-cob`` on subval windows, detected frames: ARED % / Mederr ° / Acc(π/6) %. The
first row is the shipped COB (``train``, trained inside ``kalpose train``). A ``train`` retrain
that matches it shows that the benchmark rebuilt the run faithfully. Prints a Markdown table::

    .venv/bin/python benchmarks/cob_out_of_fold.py [--scenarios kitti-mono,synthetic-mono]
        [--seeds 0,1,2] [--out runs/cob-oof] [--json F]
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents import make_agent
from agents.deepkalpose.shipped import role_path
from kalpose_env.atomic import atomic_write_json
from kalpose_env.metrics import summarize
from kalpose_env.windows import WindowsDataset, scenario_windows
from train.supervised import TrainArgs
from train.supervised.cob import train_cob
from train.supervised.data import train_val_windows

KEYS = ("ared_pct", "mederr_deg", "acc_pi6_pct")
VARIANTS = ("train", "fresh")


def score(agent: Any, ds: WindowsDataset) -> dict[str, float]:
    d = summarize(agent.estimate(ds), np.asarray(ds.gt), np.asarray(ds.detected, dtype=bool))
    return {k: float(d[k]) for k in KEYS}


def retrained(scenario: str, seed: int, variant: str, out: Path) -> Path:
    """A run directory with the shipped branches of ``seed`` and a COB trained on ``variant``."""
    run = out / scenario / f"seed{seed}" / variant
    run.mkdir(parents=True, exist_ok=True)
    for role in ("forward", "backward"):
        src = role_path(role, scenario, None, seed)
        for suffix in (".json", ".safetensors"):
            shutil.copyfile(src.with_suffix(suffix), run / f"{role}{suffix}")
    args = TrainArgs(
        scenario=scenario, seed=seed, roles=("cob",), out=str(run), progress=False, cob_data=variant
    )
    _, train_ds, val_ds = train_val_windows(args)
    result = train_cob(args, train_ds, val_ds)
    logging.info(
        "  %s seed %d %s: best val %.4f at %d",
        scenario,
        seed,
        variant,
        result["best_val"],
        result["best_iteration"],
    )
    return run


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", default="kitti-mono,synthetic-mono")
    p.add_argument("--seeds", default="0,1,2", help="shipped training seeds, comma-separated")
    p.add_argument("--out", type=Path, default=Path("runs/cob-oof"), help="parent of the run directories")
    p.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    ns = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    seeds = [int(s) for s in ns.seeds.split(",")]
    result: dict[str, Any] = {}
    lines = [
        "| scenario | learned COB trained on | ARED % | Mederr ° | Acc(π/6) % | per seed ARED |",
        "|---|---|---:|---:|---:|---|",
    ]
    for sc in ns.scenarios.split(","):
        t0 = time.perf_counter()
        ds = scenario_windows(sc, "subval")
        rows: dict[str, list[dict[str, float]]] = {"shipped": [], **{v: [] for v in VARIANTS}}
        for s in seeds:
            rows["shipped"].append(
                score(make_agent("deepkalpose-learned-cob", scenario=sc, train_seed=s), ds)
            )
            for v in VARIANTS:
                run = retrained(sc, s, v, ns.out)
                rows[v].append(score(make_agent("deepkalpose-learned-cob", checkpoint=str(run)), ds))
        result[sc] = rows
        labels = {
            "shipped": "shipped (train, paper)",
            "train": "train, retrained here",
            "fresh": "fresh draw (out of sample)",
        }
        for name, per in rows.items():
            mean = {k: float(np.mean([r[k] for r in per])) for k in KEYS}
            std = float(np.std([r["ared_pct"] for r in per], ddof=1)) if len(per) > 1 else 0.0
            each = " / ".join(f"{r['ared_pct']:.3f}" for r in per)
            lines.append(
                f"| {sc} | {labels[name]} | {mean['ared_pct']:.3f} ± {std:.3f} | {mean['mederr_deg']:.3f} | "
                f"{mean['acc_pi6_pct']:.2f} | {each} |"
            )
        logging.info("%s: %.0f s", sc, time.perf_counter() - t0)
    print("\n".join(lines))
    if ns.json is not None:
        atomic_write_json(ns.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
