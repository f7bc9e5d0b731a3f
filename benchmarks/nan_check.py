"""Check that training runs stayed NaN-free: every logged loss and every saved weight finite.

    python benchmarks/nan_check.py runs/train/kitti-mono runs/train/kitti-mono-seed1 ...

Prints one line per run and role (iterations logged, last train/val loss, all finite?) and exits 1
if anything is not finite. Used for issue #7's "NaN-free over 5 seeds of the paper recipe".
"""

from __future__ import annotations

import csv
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch

from agents.checkpoint import load_tensors


def main(argv: list[str]) -> int:
    bad = 0
    for run in map(Path, argv):
        for log in sorted(run.glob("*.log.csv")):
            role = log.name.removesuffix(".log.csv")
            rows = list(csv.DictReader(log.open()))
            losses = [float(r[k]) for r in rows for k in ("train_loss", "val_loss") if r.get(k)]
            finite = all(math.isfinite(v) for v in losses)
            state = run / f"{role}.state"
            if (run / f"{role}.state.json").is_file():
                tensors = load_tensors(state)[0]
                finite &= all(
                    bool(torch.isfinite(t).all()) for t in tensors.values() if t.is_floating_point()
                )
            last = rows[-1] if rows else {}
            print(
                f"{run.name:28s} {role:18s} iterations {last.get('iteration', '-'):>5} "
                f"train {float(last.get('train_loss', 'nan')):.3f} "
                f"val {float(last.get('val_loss', 'nan')):.3f} "
                f"{'finite' if finite else 'NON-FINITE'}"
            )
            bad += not finite
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
