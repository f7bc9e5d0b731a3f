"""The report's figures read as a person reads them: equal scales on the bird's-eye view, legends
off the data, 'lower is better' on error axes, counts per depth bin, the combination drawn on top
of its branches, the COB's loss on an axis of its own (issue #16). Each figure is captured before
it is saved and its matplotlib objects are checked."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pytest

from kalpose_env.windows import build_windows
from train import figures


@pytest.fixture
def captured(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    figs: list[Any] = []

    def keep(fig: Any, path: Path) -> Path:
        fig.canvas.draw()
        figs.append(fig)
        return path

    monkeypatch.setattr(figures, "_save", keep)
    yield figs
    for f in figs:
        plt.close(f)


@pytest.fixture(scope="module")
def ds() -> Any:
    return build_windows("synthetic", "mono", split="subval").spread(400)


def _estimates(ds: Any) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    raw = np.where(ds.detected[..., None], ds.meas, ds.gt)
    return {
        "raw": raw,
        "edlkf-forward": ds.gt + rng.normal(0, 0.3, ds.gt.shape),
        "edlkf-backward": ds.gt + rng.normal(0, 0.3, ds.gt.shape),
        "deepkalpose": ds.gt + rng.normal(0, 0.2, ds.gt.shape),
    }


def _legend_outside(fig: Any, ax: Any) -> bool:
    leg = ax.get_legend()
    r = fig.canvas.get_renderer()
    lb, ab = leg.get_window_extent(r), ax.get_window_extent(r)
    return lb.x0 >= ab.x1 or lb.y1 <= ab.y0 or lb.x1 <= ab.x0 or lb.y0 >= ab.y1


def test_birdseye_equal_scales_and_legend_off_the_data(captured: list[Any], ds: Any, tmp_path: Path) -> None:
    figures.birdseye_figure(ds, 5, _estimates(ds), tmp_path / "b.png")
    fig = captured[-1]
    ax = fig.axes[0]
    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    box = ax.get_window_extent(fig.canvas.get_renderer())
    # metres per pixel the same on both axes
    assert (x1 - x0) / box.width == pytest.approx((y1 - y0) / box.height, rel=0.02)
    assert _legend_outside(fig, ax)
    comb = next(line for line in ax.get_lines() if line.get_label() == "deepkalpose")
    branch = next(line for line in ax.get_lines() if line.get_label() == "edlkf-forward")
    assert comb.get_zorder() > branch.get_zorder() and comb.get_linewidth() > branch.get_linewidth()


def test_ared_vs_depth_shows_counts_per_bin(captured: list[Any], ds: Any, tmp_path: Path) -> None:
    figures.ared_vs_distance_figure(ds, _estimates(ds), tmp_path / "a.png", bin_m=5.0)
    fig = captured[-1]
    ax, axc = fig.axes
    assert "lower is better" in ax.get_ylabel()
    assert _legend_outside(fig, ax)
    depth = ds.depth[ds.detected]
    edges = np.arange(0.0, max(float(depth.max()), 5.0) + 5.0, 5.0)
    counts = np.histogram(depth, edges)[0]
    heights = [p.get_height() for p in axc.patches]
    assert heights == counts.tolist() and sum(heights) == int(ds.detected.sum())


def test_error_per_step_combination_on_top(captured: list[Any], ds: Any, tmp_path: Path) -> None:
    est = _estimates(ds)
    branches = {n: est[n] for n in ("edlkf-forward", "edlkf-backward", "deepkalpose")}
    figures.error_per_step_figure(ds, branches, tmp_path / "e.png")
    fig = captured[-1]
    ax = fig.axes[0]
    assert "lower is better" in ax.get_ylabel() and _legend_outside(fig, ax)
    comb = next(line for line in ax.get_lines() if line.get_label() == "deepkalpose")
    assert comb.get_linestyle() == "--" and comb.get_zorder() > 2


def test_cob_loss_on_its_own_axis(captured: list[Any], tmp_path: Path) -> None:
    header = "iteration,train_loss,val_loss,best_val,seconds\n"
    fwd, cob = tmp_path / "s_forward.log.csv", tmp_path / "s_cob.log.csv"
    fwd.write_text(header + "200,3.0,3.2,3.2,1\n400,2.5,2.9,2.9,2\n")
    cob.write_text(header + "200,0.9,1.1,1.1,1\n400,0.8,1.0,1.0,2\n")
    figures.training_curves_figure([fwd, cob], tmp_path / "t.png")
    fig = captured[-1]
    assert len(fig.axes) == 2
    labels = [{line.get_label() for line in ax.get_lines()} for ax in fig.axes]
    assert all("s_forward" in lab for lab in labels[0]) and all("s_cob" in lab for lab in labels[1])
    assert all("lower is better" in ax.get_ylabel() for ax in fig.axes)
