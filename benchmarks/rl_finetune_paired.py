"""Supervised-only against RL-fine-tuned EDLKF, paired by training seed, on the subval windows.

Each shipped ``*-rl`` network started from the supervised network of the same training seed, so
the honest comparison is per seed: Δ = fine-tuned − supervised on the same windows (detected
frames, the paper's protocol). Negative ΔARED / ΔMederr and positive ΔAcc are improvements.

    python benchmarks/rl_finetune_paired.py      # one Markdown row per scenario and agent pair
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents import make_agent
from kalpose_env.metrics import evaluate
from train.evaluate import CompareArgs, scenario_windows

PAIRS = (
    ("edlkf-forward", "edlkf-forward-rl"),
    ("edlkf-backward", "edlkf-backward-rl"),
    ("deepkalpose", "deepkalpose-rl"),
)
KEYS = ("ared_pct", "acc_pi6_pct", "acc_pi18_pct", "mederr_deg")
SEEDS = (0, 1, 2)


def main() -> int:
    head = (
        "scenario",
        "agent",
        "ARED % supervised → RL per seed",
        "mean ΔARED",
        "ΔAcc(π/6)",
        "ΔAcc(π/18)",
        "ΔMederr °",
    )
    print("| " + " | ".join(head) + " |")
    print("|---|---|---|---:|---:|---:|---:|")
    for sc in ("synthetic-mono", "kitti-mono"):
        ds = scenario_windows(CompareArgs(scenario=sc, agents=("raw",)))
        for sup, rl in PAIRS:
            per_seed = []
            for s in SEEDS:
                m = [
                    evaluate(
                        make_agent(n, scenario=sc, train_seed=s).estimate(ds),
                        ds.gt,
                        ds.detected,
                        ds.depth,
                        ds.occlusion,
                        "detected",
                    )
                    for n in (sup, rl)
                ]
                per_seed.append((m[0], m[1]))
            delta = np.array([[b[k] - a[k] for k in KEYS] for a, b in per_seed]).mean(axis=0)
            seeds = ", ".join(f"{a['ared_pct']:.3f} → {b['ared_pct']:.3f}" for a, b in per_seed)
            cells = [sc, rl, seeds, f"{delta[0]:+.3f}", *(f"{d:+.2f}" for d in delta[1:])]
            print("| " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
