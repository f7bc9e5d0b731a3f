"""Hit-rate table of the report (issue #18): rates per agent and seed, the Δ against the start of an
RL agent, and the other tables untouched."""

from __future__ import annotations

import numpy as np
import pytest

from kalpose_env.metrics import acc_hit, iou3d_hit
from kalpose_env.windows import build_windows
from train import agent_runs, report


def test_hit_rates_per_seed_and_delta_against_start() -> None:
    ds = build_windows("synthetic", "mono", split="subval").spread(40)
    gt = np.asarray(ds.gt, dtype=np.float64)
    shifted = gt + np.array([0.0, 0.0, 1.0, 0.0])  # 1 m deeper: never a 3D-IoU hit for a car
    runs = [
        agent_runs.AgentRun("raw", [np.asarray(ds.meas, dtype=np.float64)], [], 0.0),
        agent_runs.AgentRun("edlkf-forward", [shifted, gt], [0, 1], 0.0),
        agent_runs.AgentRun("edlkf-forward-rl-iou3d", [gt, gt], [0, 1], 0.0),
    ]
    res = agent_runs.score_runs(runs, ds)["detected"]
    det = np.asarray(ds.detected)
    raw_hits = iou3d_hit(ds.meas, gt, ds.dims)[det]
    assert res["raw"]["iou3d_hit_pct"] == pytest.approx(100 * raw_hits.mean())
    assert res["raw"]["acc_hit_pct"] == pytest.approx(100 * acc_hit(ds.meas, gt)[det].mean())
    sup = res["edlkf-forward"]
    assert sup["per_seed"]["iou3d_hit_pct"] == [0.0, 100.0]
    assert sup["iou3d_hit_pct"] == 50.0 and sup["iou3d_hit_pct_std"] == pytest.approx(
        np.std([0, 100], ddof=1)
    )
    table = report.table_hits(res)
    row = next(line for line in table.splitlines() if line.startswith("| edlkf-forward-rl-iou3d"))
    assert "| edlkf-forward |" in row and "+50.00" in row  # 100 % against the start's 50 %
    assert (
        report.start_of("rl-ppo-iou3d") == "kf-cv-tuned"
        and report.start_of("deepkalpose-rl") == "deepkalpose"
    )
    assert report.start_of("kf-cv-tuned") is None
    md = report.format_report(
        {
            "scenario": "synthetic-mono",
            "split": "subval",
            "n_windows": 40,
            "window": 20,
            "protocols": {"detected": res},
        }
    )
    assert "## Hit rates — 3D IoU > 0.7 and acc, detected frames" in md
    main = md.split("## Table 2 — all agents, detected frames (paper protocol)\n\n")[1].split("\n\n")[0]
    assert main.strip() == report.table_main(res).strip()  # Table 2 has no hit column
    assert "3D-IoU" not in main
