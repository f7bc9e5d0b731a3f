"""Report tables: mean ± std over seeds, ranks, ratios, and the figures as PNG files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kalpose_env.windows import build_windows
from train import report


def test_mean_std_ranks_and_ratios() -> None:
    ds = build_windows("linear-gaussian", split="subval", n_tracks=30)
    noisy = ds.meas.copy()
    runs = [
        report.AgentRun("raw", [np.asarray(ds.meas)], [], 0.0),
        report.AgentRun("kf-cv-tuned", [np.asarray(ds.gt) + 0.1], [], 0.0),
        report.AgentRun(
            "learned", [np.asarray(ds.gt) + 0.05, np.asarray(ds.gt) + 0.15, noisy], [0, 1, 2], 0.0
        ),
    ]
    res = report.score_runs(runs, ds)
    learned = res["detected"]["learned"]
    assert learned["n_seeds"] == 3 and learned["train_seeds"] == [0, 1, 2]
    per_seed = [report.evaluate(e, ds.gt, ds.detected, ds.depth, ds.occlusion) for e in runs[2].estimates]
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
