"""Compare EDLKF variants trained by ``kalpose train --out DIR`` on the same windows.

    python benchmarks/edlkf_variants.py --scenario kitti-mono RUN_DIR [RUN_DIR ...]

Prints ARED / Acc / Mederr (detected frames) of the forward branch of each run directory, beside raw.
Used for the init (zero vs first valid measurement) and missed-detection (mean substitution vs skip)
comparisons of issue #4.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents import make_agent
from kalpose_env.metrics import summarize
from train.evaluate import CompareArgs, scenario_windows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("runs", nargs="+")
    p.add_argument("--scenario", default="kitti-mono")
    p.add_argument("--role", default="edlkf-forward")
    ns = p.parse_args()
    ds = scenario_windows(CompareArgs(scenario=ns.scenario))
    print("| run | ARED % | Acc(π/6) % | Acc(π/18) % | Mederr ° | MSE dB |")
    print("|---|---:|---:|---:|---:|---:|")
    rows = [("raw", make_agent("raw"))] + [(r, make_agent(ns.role, checkpoint=r)) for r in ns.runs]
    for name, agent in rows:
        s = summarize(agent.estimate(ds), ds.gt, ds.detected)
        print(
            f"| {name} | {s['ared_pct']:.2f} | {s['acc_pi6_pct']:.2f} | {s['acc_pi18_pct']:.2f} | "
            f"{s['mederr_deg']:.2f} | {s['mse_db']:.2f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
