"""Figures of the paper (matplotlib, PNG): trajectories, ARED against distance, error per step, training.

All functions take the arrays of one :class:`~kalpose_env.windows.WindowsDataset` and estimates
(N, T, 4) in forward time keyed by agent name, and write one PNG atomically. Drawn to be read:
legends outside the data (right of the plot), equal axis scales on the bird's-eye view, "lower
is better" on every error axis, the number of frames behind each point of a binned curve, the
combination of two branches (a COB, DeepKalPose) drawn thick and dashed on top of its branches,
and losses of different kinds (an EDLKF's, the COB's) on axes of their own.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import numpy.typing as npt

from kalpose_env.atomic import atomic_write_bytes
from kalpose_env.geometry import TRANSLATION, X, Z
from kalpose_env.metrics import relative_translation_error
from kalpose_env.windows import WindowsDataset

FloatArray = npt.NDArray[np.float64]
COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf")


def _legend_outside(ax: plt.Axes, **kw: object) -> None:
    """The legend to the right of the axes, off the data."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, **kw)  # type: ignore[arg-type]


def is_combined(name: str) -> bool:
    """Whether a series is the combination of two branches (drawn on top, dashed)."""
    low = name.lower()
    return "cob" in low or low.startswith("deepkalpose")


def _style(name: str, color: str) -> dict[str, object]:
    if is_combined(name):
        return {"color": color, "ls": "--", "lw": 2.6, "zorder": 5}
    return {"color": color, "lw": 1.4}


def _save(fig: plt.Figure, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def pick_hard_window(ds: WindowsDataset) -> int:
    """A far or occluded window with detections: the highest mean depth among those with a frame
    at occlusion >= 2 (or simply the farthest if none is occluded)."""
    depth = ds.depth.mean(axis=1)
    occluded = (ds.occlusion >= 2).any(axis=1) & (ds.detected.sum(axis=1) >= ds.window // 2)
    cand = np.flatnonzero(occluded) if occluded.any() else np.arange(ds.n_windows)
    return int(cand[np.argmax(depth[cand])])


def birdseye_figure(ds: WindowsDataset, index: int, estimates: Mapping[str, FloatArray], path: Path) -> Path:
    """Bird's-eye trajectories of one window: GT, raw detections and each agent (paper Fig. 3 right)."""
    fig, ax = plt.subplots(figsize=(7.0, 6.5))
    gt = ds.gt[index]
    det = ds.detected[index]
    ax.plot(gt[:, X], gt[:, Z], "-", color="black", lw=2.5, alpha=0.75, zorder=4, label="ground truth")
    ax.plot(ds.meas[index, det, X], ds.meas[index, det, Z], "x", color="#7f7f7f", ms=7, label="detections")
    for c, (name, est) in zip(COLORS, estimates.items(), strict=False):
        ax.plot(est[index, :, X], est[index, :, Z], marker="o", ms=3, label=name, **_style(name, c))  # type: ignore[arg-type]
    ax.set_aspect("equal", adjustable="datalim")
    ids = ds.ids(index)
    occ = int(ds.occlusion[index].max())
    ax.set_title(
        f"{ids['source']} seq {ids['sequence']} track {ids['track']} frames {ids['first_frame']}–"
        f"{ids['first_frame'] + ds.window - 1}\nmean depth {ds.depth[index].mean():.1f} m, "
        f"max occlusion {occ}, {int(det.sum())}/{ds.window} detected"
    )
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("z (m, forward)")
    ax.grid(alpha=0.3)
    _legend_outside(ax, fontsize=8)
    return _save(fig, path)


def ared_vs_distance_figure(
    ds: WindowsDataset,
    estimates: Mapping[str, FloatArray],
    path: Path,
    mask: npt.NDArray[np.bool_] | None = None,
    bin_m: float = 5.0,
) -> Path:
    """Mean ARED per depth bin with a ±1 std band (paper Fig. 4), and below it the number of
    frames in each bin (bins with fewer than 20 frames are not drawn)."""
    sel = ds.detected if mask is None else mask
    depth = ds.depth[sel]
    edges = np.arange(0.0, max(float(depth.max()), bin_m) + bin_m, bin_m)
    centres = 0.5 * (edges[:-1] + edges[1:])
    b = np.digitize(depth, edges) - 1
    counts = np.bincount(b, minlength=len(centres))[: len(centres)]
    fig, (ax, axc) = plt.subplots(
        2, 1, figsize=(8.5, 5.6), sharex=True, gridspec_kw={"height_ratios": [3, 1], "hspace": 0.08}
    )
    for c, (name, est) in zip(COLORS, estimates.items(), strict=False):
        err = 100.0 * relative_translation_error(est, ds.gt)[sel]
        mean = np.array([err[b == k].mean() if counts[k] >= 20 else np.nan for k in range(len(centres))])
        std = np.array([err[b == k].std() if counts[k] >= 20 else np.nan for k in range(len(centres))])
        ax.plot(centres, mean, label=name, **_style(name, c))  # type: ignore[arg-type]
        ax.fill_between(centres, np.maximum(mean - std, 0), mean + std, color=c, alpha=0.12)
    ax.set_ylabel("ARED (%) — lower is better")
    ax.set_ylim(bottom=0)
    ax.set_title("relative translation error against distance (mean ± 1 std)")
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    axc.bar(centres, counts, width=0.85 * bin_m, color="#7f7f7f")
    for x, n in zip(centres, counts, strict=True):
        if n:
            axc.text(x, n, f"{n:,}", ha="center", va="bottom", fontsize=6)
    axc.set_ylabel("frames")
    axc.set_ylim(0, max(int(counts.max()), 1) * 1.3)
    axc.set_xlabel(f"ground-truth depth z (m), {bin_m:g} m bins")
    axc.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def error_per_step_figure(
    ds: WindowsDataset,
    branches: Mapping[str, FloatArray],
    path: Path,
    mask: npt.NDArray[np.bool_] | None = None,
) -> Path:
    """Mean translation error at each step k of the window, e.g. forward vs backward vs COB."""
    sel = ds.detected if mask is None else mask
    fig, ax = plt.subplots(figsize=(8.5, 4.2))
    k = np.arange(ds.window)
    for c, (name, est) in zip(COLORS, branches.items(), strict=False):
        err = np.linalg.norm(est[..., TRANSLATION] - ds.gt[..., TRANSLATION], axis=-1)
        mean = np.array([err[sel[:, j], j].mean() for j in k])
        ax.plot(k, mean, marker="o", ms=3, label=name, **_style(name, c))  # type: ignore[arg-type]
    ax.set_xlabel("frame index k inside the window (forward time)")
    ax.set_ylabel("mean translation error (m) — lower is better")
    ax.set_title("error per step: each branch is best near its start")
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    return _save(fig, path)


def training_curves_figure(logs: Sequence[Path], path: Path) -> Path | None:
    """Train/validation loss against iteration from CSV logs (columns iteration, train_loss, val_loss).

    The learned COB's loss (a log whose name holds ``cob``) is the loss of a combination on frozen
    branches, a different quantity from an EDLKF's: it gets an axis of its own, on the right."""
    series = []
    for log in logs:
        if not log.is_file():
            continue
        with log.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        if not rows:
            continue
        series.append((log, rows))
    if not series:
        return None
    groups = [
        ("EDLKF branches", [(lg, r) for lg, r in series if "cob" not in lg.name.lower()]),
        ("learned COB (on frozen branches)", [(lg, r) for lg, r in series if "cob" in lg.name.lower()]),
    ]
    groups = [(title, g) for title, g in groups if g]
    fig, axes = plt.subplots(1, len(groups), figsize=(7.0 * len(groups), 4.2), squeeze=False)
    colors = iter(COLORS * 3)
    for ax, (title, group) in zip(axes[0], groups, strict=True):
        for log, rows in group:
            c = next(colors)
            keys = rows[0].keys()
            it_key = "iteration" if "iteration" in keys else next(iter(keys))
            for col, style in (("train_loss", "-"), ("val_loss", "--")):
                pts = [(float(r[it_key]), float(r[col])) for r in rows if r.get(col) not in (None, "", "nan")]
                if pts:
                    xs, ys = zip(*pts, strict=True)
                    run = log.name.removesuffix(".log.csv")
                    ax.plot(xs, ys, style, color=c, label=f"{run} {col.replace('_', ' ')}")
        ax.set_xlabel("iteration")
        ax.set_ylabel("loss (L1 xyz + 1 − cos yaw) — lower is better")
        ax.set_yscale("log")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%.3g"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%.3g"))
        ax.tick_params(axis="y", which="minor", labelsize=7)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2)
    return _save(fig, path)


def _read_rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def rl_curves_figure(
    tuner_curves: Mapping[str, Sequence[Path]], finetune_logs: Mapping[str, Sequence[Path]], path: Path
) -> Path | None:
    """RL learning curves against environment steps, one line per training seed.

    Left: the noise tuners (``<algo>-<scenario>-curve.csv``): deterministic eval loss relative to
    the base ``kf-cv-tuned`` filter on the same windows, in % (below 0 = better than the tuned KF).
    Right: RL fine-tuning of the EDLKF (``SCENARIO_ROLE-rl.log.csv``): held-out validation loss
    relative to the supervised start, in %. Labels are the keys (algorithm / branch).
    """
    panels = [p for p in (tuner_curves, finetune_logs) if any(f.is_file() for fs in p.values() for f in fs)]
    if not panels:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.2), squeeze=False)
    for ax, curves in zip(axes[0], panels, strict=True):
        tuner = curves is tuner_curves
        for c, (label, files) in zip(COLORS, curves.items(), strict=False):
            for j, f in enumerate(fs for fs in files if fs.is_file()):
                rows = _read_rows(f)
                x_key = "env_steps" if tuner else "iteration"
                y_key = "eval_loss" if tuner else "val_loss"
                pts = [(float(r[x_key]), r) for r in rows if r.get(y_key) not in (None, "", "nan")]
                if not pts:
                    continue
                base = float(pts[0][1]["base_eval_loss"]) if tuner else float(pts[0][1][y_key])
                xs = [x for x, _ in pts]
                ys = [100.0 * (float(r[y_key]) / base - 1.0) for _, r in pts]
                ax.plot(xs, ys, "-", color=c, alpha=0.85, label=label if j == 0 else None)
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(
            ("eval loss vs kf-cv-tuned, %" if tuner else "held-out val loss vs supervised start, %")
            + "\n(lower is better)"
        )
        ax.set_title("RL noise tuners (one line per seed)" if tuner else "EDLKF RL fine-tuning (per seed)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    return _save(fig, path)
