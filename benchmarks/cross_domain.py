"""How do learned filters transfer? Trained on one mono scenario, scored on the other (issue #11).

Every agent is made for its *training* scenario (``make_agent(name, scenario=TRAIN)``: the shipped
weights of that scenario, the noise fits and robust fits made on its subtrain windows) and scored
on the *test* scenario's subval windows, detected frames. Learned agents report mean ± std over
their shipped training seeds. Rows with TRAIN = TEST are the in-domain reference; ``raw`` has no
training. Prints one Markdown table (ARED % / Mederr ° / Acc(π/6) %) and, with ``--json``, the
numbers::

    .venv/bin/python benchmarks/cross_domain.py [--agents raw,rts-cv-tuned,...] [--windows N] [--json F]
"""

from __future__ import annotations

import argparse
import logging
import time
from typing import Any

import numpy as np

from agents import make_agent
from agents.checkpoint import CheckpointError
from kalpose_env.atomic import atomic_write_json
from kalpose_env.metrics import evaluate
from kalpose_env.windows import scenario_windows

SCENARIOS = ("kitti-mono", "synthetic-mono")
DEFAULT_AGENTS = ",".join(
    [
        "raw",
        "rts-cv-tuned",
        "rts-robust-tuned",
        "edlkf-forward",
        "edlkf-backward",
        "deepkalpose",
        "deepkalpose-learned-cob",
        "hybrid-rts",
    ]
)
KEYS = ("ared_pct", "mederr_deg", "acc_pi6_pct")


def score(name: str, train: str, test: str, windows: int | None) -> dict[str, Any]:
    """Mean and std over training seeds of ``name`` trained on ``train``, scored on ``test``."""
    ds = scenario_windows(test).spread(windows)
    first = make_agent(name, scenario=train)
    seeds = list(first.train_seeds) or [first.train_seed]
    runs = []
    t0 = time.perf_counter()
    for s in seeds:
        agent = first if s == first.train_seed else make_agent(name, scenario=train, train_seed=s)
        m = evaluate(agent.estimate(ds), ds.gt, ds.detected, ds.depth, ds.occlusion, "detected")
        runs.append([float(m[k]) for k in KEYS])  # type: ignore[arg-type]
    a = np.asarray(runs)
    out: dict[str, Any] = {k: float(a[:, i].mean()) for i, k in enumerate(KEYS)}
    out |= {f"{k}_std": float(a[:, i].std()) for i, k in enumerate(KEYS)}
    out |= {"n_seeds": len(seeds), "seconds": round(time.perf_counter() - t0, 1)}
    logging.info("%s trained on %s, scored on %s: %s", name, train, test, {k: round(out[k], 3) for k in KEYS})
    return out


def cell(r: dict[str, Any]) -> str:
    def one(k: str, fmt: str) -> str:
        s = format(r[k], fmt)
        return s + (f" ± {format(r[k + '_std'], fmt)}" if r["n_seeds"] > 1 else "")

    return f"{one('ared_pct', '.3f')} / {one('mederr_deg', '.3f')} / {one('acc_pi6_pct', '.2f')}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", default=DEFAULT_AGENTS, help="comma-separated agent names")
    ap.add_argument("--windows", type=int, default=None, help="evenly spread subval windows (default: all)")
    ap.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    names = [n for n in args.agents.split(",") if n]
    res: dict[str, dict[str, dict[str, Any]]] = {}
    for name in names:
        for train in SCENARIOS if name != "raw" else SCENARIOS[:1]:
            for test in SCENARIOS:
                try:
                    res.setdefault(name, {})[f"{train}->{test}"] = score(name, train, test, args.windows)
                except CheckpointError as exc:  # nothing shipped for this training scenario
                    logging.info("skipping %s trained on %s: %s", name, train, exc)
                    break
    head = "| agent | trained on | scored on kitti-mono | scored on synthetic-mono |"
    lines = [head, "|---|---|---|---|"]
    for name in names:
        for train in SCENARIOS if name != "raw" else SCENARIOS[:1]:
            if f"{train}->{SCENARIOS[0]}" not in res.get(name, {}):
                continue
            row = [cell(res[name][f"{train}->{test}"]) for test in SCENARIOS]
            lines.append(f"| {name} | {'—' if name == 'raw' else train} | {row[0]} | {row[1]} |")
    print("\n".join(lines))
    if args.json:
        atomic_write_json(args.json, res)


if __name__ == "__main__":
    main()
