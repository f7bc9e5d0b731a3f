"""Report tables: mean ± std over seeds, ranks, ratios, and the figures as PNG files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kalpose_env.metrics import evaluate
from kalpose_env.windows import build_windows
from train import agent_runs, report


def test_mean_std_ranks_and_ratios() -> None:
    ds = build_windows("linear-gaussian", split="subval", n_tracks=30)
    noisy = ds.meas.copy()
    runs = [
        agent_runs.AgentRun("raw", [np.asarray(ds.meas)], [], 0.0),
        agent_runs.AgentRun("kf-cv-tuned", [np.asarray(ds.gt) + 0.1], [], 0.0),
        agent_runs.AgentRun(
            "learned", [np.asarray(ds.gt) + 0.05, np.asarray(ds.gt) + 0.15, noisy], [0, 1, 2], 0.0
        ),
    ]
    res = agent_runs.score_runs(runs, ds)
    learned = res["detected"]["learned"]
    assert learned["n_seeds"] == 3 and learned["train_seeds"] == [0, 1, 2]
    per_seed = [evaluate(e, ds.gt, ds.detected, ds.depth, ds.occlusion) for e in runs[2].estimates]
    ared = np.array([p["ared_pct"] for p in per_seed])
    assert learned["ared_pct"] == pytest.approx(ared.mean())
    assert learned["ared_pct_std"] == pytest.approx(ared.std(ddof=1))
    table = report.table_main(res["detected"])
    assert "± " in table.splitlines()[-1]  # the learned row shows mean ± std
    kf_row = next(line for line in table.splitlines() if line.startswith("| kf-cv-tuned"))
    assert "**" in kf_row  # best ARED is bold
    ratio = res["detected"]["kf-cv-tuned"]["ared_pct"] / res["detected"]["raw"]["ared_pct"]
    assert f"{ratio:.3f}" in kf_row


def test_figures_are_pngs(tmp_path: Path) -> None:
    from train import figures

    ds = build_windows("linear-gaussian", split="subval", n_tracks=30)
    est = {"raw": np.asarray(ds.meas), "ideal": np.asarray(ds.gt)}
    for path in (
        figures.birdseye_figure(ds, 0, est, tmp_path / "a.png"),
        figures.ared_vs_distance_figure(ds, est, tmp_path / "b.png"),
        figures.error_per_step_figure(ds, est, tmp_path / "c.png"),
    ):
        assert path.read_bytes()[:4] == b"\x89PNG"


def test_training_cost_summary_and_table() -> None:
    ds = build_windows("linear-gaussian", split="subval", n_tracks=10)
    costs = [
        {"wall_s": 100.0, "frames": 640, "env_steps": 64},
        {"wall_s": 300.0, "frames": 640, "env_steps": 64},
    ]
    runs = [
        agent_runs.AgentRun("raw", [np.asarray(ds.meas)], [], 0.0),
        agent_runs.AgentRun("rl-x", [np.asarray(ds.meas)] * 2, [0, 1], 0.0, {"training": costs}),
        agent_runs.AgentRun(
            "cob-x", [np.asarray(ds.meas)], [], 0.0, {"training": [{"wall_s": None, "frames": 5}]}
        ),
    ]
    rows = agent_runs.score_runs(runs, ds)["detected"]
    t = rows["rl-x"]["training"]
    assert t["wall_s"] == 200.0 and t["wall_s_std"] == pytest.approx(np.std([100, 300], ddof=1))
    assert t["frames"] == 640 and t["n_seeds"] == 2
    assert "training" not in rows["raw"]
    assert rows["cob-x"]["training"]["wall_s"] is None
    table = report.table_training(rows)
    assert table is not None
    lines = table.splitlines()
    assert len(lines) == 4  # header, rule, the two trained agents
    assert lines[2] == "| rl-x | 2 | 200 ± 141 | 640 | 64 |"
    assert lines[3] == "| cob-x | 1 | not logged | 5 | 0 |"
    assert report.table_training({"raw": rows["raw"]}) is None


def test_rl_curves_figure_from_shipped_curves(tmp_path: Path) -> None:
    """The RL learning-curve figure reads the shipped tuner curves of every seed (and none → None)."""
    from train import figures
    from train.evaluate import rl_curves

    path = rl_curves("kitti-mono", ["rl-ppo", "rl-torchrl-ppo"], tmp_path / "rl.png")
    assert path is not None and path.read_bytes()[:4] == b"\x89PNG"
    assert rl_curves("kitti-mono", ["raw"], tmp_path / "none.png") is None
    log = tmp_path / "x_forward-rl.log.csv"
    log.write_text("iteration,train_loss,val_loss,best_val,seconds\n0,,1.5,1.5,0\n100,,1.4,1.4,2\n")
    out = figures.rl_curves_figure({}, {"forward branch": [log]}, tmp_path / "ft.png")
    assert out is not None and out.read_bytes()[:4] == b"\x89PNG"
