"""Heading-flip handling on the mono scenarios: the same KF / RTS with and without AB3DMOT's flip.

python benchmarks/kf_flip_ablation.py     # prints ARED / Acc(π/6) per scenario and agent
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents import make_agent
from kalpose_env.metrics import summarize
from train.evaluate import CompareArgs, scenario_windows


def main() -> int:
    print("| scenario | agent | flip handling | ARED % | Acc(π/6) % | Acc(π/18) % | Mederr ° |")
    print("|---|---|---|---:|---:|---:|---:|")
    for scenario in ("synthetic-mono", "kitti-mono"):
        ds = scenario_windows(CompareArgs(scenario=scenario))
        for name in ("kf-cv", "kf-cv-tuned", "rts-cv-tuned"):
            for flip in (False, True):
                est = make_agent(name, scenario=scenario, heading_flip=flip).estimate(ds)
                s = summarize(est, ds.gt, ds.detected)
                print(
                    f"| {scenario} | {name} | {'on' if flip else 'off'} | {s['ared_pct']:.2f} | "
                    f"{s['acc_pi6_pct']:.2f} | {s['acc_pi18_pct']:.2f} | {s['mederr_deg']:.2f} |"
                )
    return 0


if __name__ == "__main__":
    sys.exit(main())
