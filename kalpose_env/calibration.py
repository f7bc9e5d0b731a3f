"""Calibration of the ``mono`` detector against real monocular 3D detector errors on KITTI.

``calibration_table(tracks, detector, seed)`` measures a detector model on ground-truth tracks
and bins the result by ground-truth depth exactly like the real table of
``data/mono_detector_stats.md`` (:data:`REAL_TABLE`): per bin the number of GT car
frames, recall (all cars and visible cars), and the error statistics of the detected frames.
``compare_to_target`` applies the calibration targets of the ``mono`` issue:

==================================  ====================================
median |dz| and median |dx|         within ±25 % of the real figure
recall of visible cars              within ±0.1 of the real figure
fraction of |dyaw| > 90° (flips)    within ±0.02 of the real figure
==================================  ====================================

Run ``python -m kalpose_env.calibration --source kitti --seed 0`` (wired as ``kalpose
calibrate``) to print the simulated table beside the real one with every check.

With ``--source kitti`` it then prints :func:`score_table`: the score's information about the
frame's own error (Spearman within depth bins, AUC for the worst 10 %) and the errors' temporal
structure (frame-to-frame correlation ρ per axis, tail share, persistence of the worst 10 % and of
the tails) of the simulated detector (its default score and the old ``score_error = 10``) beside the
two real detectors with scores in ``data/detections/`` (PointRCNN, LiDAR; ``lifted2d_rrc``, a
camera detector), all on their 13 subtrain sequences, and the simulator's assumed latent values
(:mod:`kalpose_env.score_calibration` defines every statistic).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from kalpose_env.detectors import Detector, MonoDetector
from kalpose_env.geometry import TRANSLATION, YAW, Z, angle_diff
from kalpose_env.tracks import Track

FloatArray = npt.NDArray[np.float64]

#: Depth bins of the real table: (label, low, high) on ground-truth z, metres, low <= z < high.
#: The first bin also takes the (rare) labels with z < 0.
DEPTH_BINS: Final[tuple[tuple[str, float, float], ...]] = (
    ("0–10 m", -np.inf, 10.0),
    ("10–20 m", 10.0, 20.0),
    ("20–30 m", 20.0, 30.0),
    ("30–40 m", 30.0, 40.0),
    ("40+ m", 40.0, np.inf),
    ("all", -np.inf, np.inf),
)

#: Column keys of a calibration row and their headers in ``mono_detector_stats.md``.
COLUMNS: Final[dict[str, str]] = {
    "bin": "GT depth",
    "gt_cars": "GT cars",
    "recall_all": "recall all",
    "recall_vis": "recall vis",
    "matched": "matched",
    "med_abs_dx": "med abs dx",
    "med_abs_dy": "med abs dy",
    "med_abs_dz": "med abs dz",
    "mean_dz": "mean dz",
    "std_dz": "std dz",
    "p90_abs_dz": "p90 abs dz",
    "med_abs_dz_over_z": "med abs dz / z",
    "med_abs_dyaw_deg": "med abs dyaw (deg)",
    "frac_abs_dyaw_gt_90": "frac abs dyaw > 90°",
}

#: A GT car counts as visible for "recall vis" when occluded <= 1 and truncated <= 0.3.
VISIBLE_MAX_OCCLUSION: Final[int] = 1
VISIBLE_MAX_TRUNCATION: Final[float] = 0.3


def _real_row(values: Sequence[Any]) -> dict[str, Any]:
    return dict(zip(COLUMNS, values, strict=True))


#: The real table: MonoDLE on 1641 KITTI tracking frames, matched to GT Car by 2D IoU >= 0.5.
#: Source: ``data/mono_detector_stats.md`` (figures copied verbatim).
REAL_TABLE: Final[tuple[dict[str, Any], ...]] = (
    _real_row(["0–10 m", 855, 0.43, 0.96, 369, 0.10, 0.04, 0.24, 0.09, 0.44, 0.65, 0.029, 1.6, 0.038]),
    _real_row(["10–20 m", 1588, 0.87, 0.98, 1375, 0.11, 0.05, 0.40, 0.02, 0.84, 1.16, 0.027, 1.5, 0.037]),
    _real_row(["20–30 m", 1625, 0.87, 0.95, 1420, 0.12, 0.05, 0.83, 0.08, 1.37, 2.10, 0.033, 1.5, 0.043]),
    _real_row(["30–40 m", 1201, 0.84, 0.92, 1010, 0.13, 0.06, 1.18, -0.09, 1.90, 2.96, 0.034, 1.4, 0.050]),
    _real_row(["40+ m", 1395, 0.54, 0.57, 749, 0.10, 0.09, 1.77, -1.41, 2.61, 4.25, 0.039, 1.7, 0.043]),
    _real_row(["all", 6664, 0.74, 0.85, 4923, 0.11, 0.05, 0.69, -0.20, 1.68, 2.53, 0.031, 1.5, 0.042]),
)

#: The calibration targets: (column, kind, tolerance). ``relative``: |sim/real − 1| <= tol;
#: ``absolute``: |sim − real| <= tol.
TARGETS: Final[tuple[tuple[str, str, float], ...]] = (
    ("med_abs_dz", "relative", 0.25),
    ("med_abs_dx", "relative", 0.25),
    ("recall_vis", "absolute", 0.10),
    ("frac_abs_dyaw_gt_90", "absolute", 0.02),
)


def _stat(values: FloatArray, fn: str) -> float:
    if len(values) == 0:
        return float("nan")
    if fn == "median":
        return float(np.median(values))
    if fn == "mean":
        return float(np.mean(values))
    if fn == "std":
        return float(np.std(values))
    if fn == "p90":
        return float(np.percentile(values, 90))
    raise ValueError(fn)


def _ratio(num: int, den: int) -> float:
    return num / den if den else float("nan")


def calibration_table(tracks: Sequence[Track], detector: Detector, seed: int) -> list[dict[str, Any]]:
    """Detect ``tracks`` with ``detector`` and bin recall and errors like :data:`REAL_TABLE`.

    Errors are detection minus GT (``dyaw`` wrapped) over the detected frames; the bins are
    :data:`DEPTH_BINS` on GT depth. Returns one dict per bin with the keys of :data:`COLUMNS`.
    """
    if not tracks:
        raise ValueError("calibration_table needs at least one track")
    detections = detector.detect(tracks, seed)
    gt = np.concatenate([t.gt for t in tracks])
    meas = np.concatenate([m for m, _ in detections])
    det = np.concatenate([d for _, d in detections]).astype(bool)
    occ = np.concatenate([t.occlusion for t in tracks])
    trunc = np.concatenate([t.truncation for t in tracks])
    visible = (occ <= VISIBLE_MAX_OCCLUSION) & (trunc <= VISIBLE_MAX_TRUNCATION)
    err = meas - gt
    err[:, YAW] = angle_diff(meas[:, YAW], gt[:, YAW])
    z = gt[:, Z]
    rows: list[dict[str, Any]] = []
    for label, lo, hi in DEPTH_BINS:
        in_bin = (z >= lo) & (z < hi)
        m = in_bin & det
        dx, dy, dz = (err[m, TRANSLATION]).T
        adyaw = np.abs(err[m, YAW])
        rows.append(
            {
                "bin": label,
                "gt_cars": int(in_bin.sum()),
                "recall_all": _ratio(int(m.sum()), int(in_bin.sum())),
                "recall_vis": _ratio(int((m & visible).sum()), int((in_bin & visible).sum())),
                "matched": int(m.sum()),
                "med_abs_dx": _stat(np.abs(dx), "median"),
                "med_abs_dy": _stat(np.abs(dy), "median"),
                "med_abs_dz": _stat(np.abs(dz), "median"),
                "mean_dz": _stat(dz, "mean"),
                "std_dz": _stat(dz, "std"),
                "p90_abs_dz": _stat(np.abs(dz), "p90"),
                "med_abs_dz_over_z": _stat(np.abs(dz) / np.maximum(np.abs(z[m]), 1e-3), "median"),
                "med_abs_dyaw_deg": float(np.degrees(_stat(adyaw, "median"))),
                "frac_abs_dyaw_gt_90": _stat((adyaw > np.pi / 2).astype(np.float64), "mean"),
            }
        )
    return rows


def compare_to_target(
    sim: Sequence[dict[str, Any]], real: Sequence[dict[str, Any]] = REAL_TABLE
) -> list[dict[str, Any]]:
    """Apply :data:`TARGETS` to every bin; one check dict per (bin, target).

    Each check has ``bin``, ``metric``, ``sim``, ``real``, ``kind`` (``relative`` or
    ``absolute``), ``tolerance``, ``low``/``high`` (the accepted interval), ``error`` (relative
    or absolute deviation) and ``passed``. Rows are matched by their ``bin`` label.
    """
    real_by_bin = {r["bin"]: r for r in real}
    checks: list[dict[str, Any]] = []
    for row in sim:
        ref = real_by_bin.get(row["bin"])
        if ref is None:
            raise KeyError(f"no real row for bin {row['bin']!r}")
        for metric, kind, tol in TARGETS:
            s, r = float(row[metric]), float(ref[metric])
            if kind == "relative":
                low, high = r * (1.0 - tol), r * (1.0 + tol)
                error = s / r - 1.0 if r else float("inf")
            else:
                low, high = r - tol, r + tol
                error = s - r
            checks.append(
                {
                    "bin": row["bin"],
                    "metric": metric,
                    "sim": s,
                    "real": r,
                    "kind": kind,
                    "tolerance": tol,
                    "low": low,
                    "high": high,
                    "error": error,
                    "passed": bool(np.isfinite(s) and low <= s <= high),
                }
            )
    return checks


def _fmt(key: str, v: Any) -> str:
    if isinstance(v, str):
        return v
    if key in ("gt_cars", "matched"):
        return str(int(v))
    if not np.isfinite(v):
        return "nan"
    if key in ("med_abs_dz_over_z", "frac_abs_dyaw_gt_90"):
        return f"{v:.3f}"
    if key == "med_abs_dyaw_deg":
        return f"{v:.1f}"
    if key in ("mean_dz",):
        return f"{v:+.2f}"
    return f"{v:.2f}"


def format_calibration(sim: Sequence[dict[str, Any]], real: Sequence[dict[str, Any]] = REAL_TABLE) -> str:
    """A Markdown report: per bin each column as ``sim / real``, then every target check."""
    real_by_bin = {r["bin"]: r for r in real}
    keys = list(COLUMNS)
    lines = [
        "Simulated / real per GT depth bin (real: data/mono_detector_stats.md)",
        "",
        "| " + " | ".join(COLUMNS[k] for k in keys) + " |",
        "|" + "---|" * len(keys),
    ]
    for row in sim:
        ref = real_by_bin.get(row["bin"], {})
        cells = [row["bin"]]
        for k in keys[1:]:
            r = ref.get(k)
            cells.append(f"{_fmt(k, row[k])} / {_fmt(k, r)}" if r is not None else _fmt(k, row[k]))
        lines.append("| " + " | ".join(cells) + " |")
    checks = compare_to_target(sim, real)
    lines += [
        "",
        "Targets",
        "",
        "| GT depth | metric | sim | real | accepted | deviation | result |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in checks:
        dev = f"{100 * c['error']:+.0f} %" if c["kind"] == "relative" else f"{c['error']:+.3f}"
        lines.append(
            f"| {c['bin']} | {COLUMNS[c['metric']]} | {_fmt(c['metric'], c['sim'])} | "
            f"{_fmt(c['metric'], c['real'])} | [{c['low']:.3f}, {c['high']:.3f}] | {dev} | "
            f"{'pass' if c['passed'] else 'FAIL'} |"
        )
    n_pass = sum(c["passed"] for c in checks)
    lines += ["", f"{n_pass}/{len(checks)} targets pass"]
    return "\n".join(lines)


def load_source_tracks(source: str, seed: int, kitti_root: str | Path | None = None) -> list[Track]:
    """Ground-truth tracks for calibration: all 21 KITTI sequences, or the 21 synthetic scenes."""
    if source == "kitti":
        from kalpose_env.kitti import load_kitti_tracks
        from kalpose_env.paths import kitti_root as resolve_root
        from kalpose_env.scenarios import N_SEQUENCES

        return load_kitti_tracks(resolve_root(kitti_root), range(N_SEQUENCES))
    if source == "synthetic":
        from kalpose_env.scenes import synthetic_tracks  # only the chosen source is loaded

        return list(synthetic_tracks(range(21), seed=seed))
    raise ValueError(f"unknown calibration source {source!r}; valid: kitti, synthetic")


#: The real detectors with scores of ``data/detections/`` (label, directory under the data root).
REAL_SCORED_DETECTORS: Final[tuple[tuple[str, str], ...]] = (
    ("PointRCNN (real, LiDAR)", "detections/pointrcnn"),
    ("lifted2d_rrc (real, camera)", "detections/lifted2d_rrc"),
)


def score_table(kitti_root: str | Path | None = None, seed: int = 0) -> list[dict[str, Any]]:
    """One row per detector: ``detector``, the score statistics (``spearman``, ``auc_worst10``) and
    the temporal ones (``rho_x`` … ``worst10_persistence``) of
    :mod:`kalpose_env.score_calibration`, on the 13 sequences of the real files (the qd-3dt
    subtrain): the simulated mono detector at its default score and at the old default (seed
    ``seed``), PointRCNN and lifted2d_rrc (matched to the labels by 2D IoU ≥ 0.5); last the
    simulator's assumed values (``rho`` as ``rho_*``, ``tail_prob`` as ``tail_share``, the tail
    chain as ``tail_persistence``)."""
    from kalpose_env import score_calibration as sc
    from kalpose_env.paths import data_path
    from kalpose_env.paths import kitti_root as resolve_root
    from kalpose_env.scenarios import POINTRCNN_ALL
    from kalpose_env.simulated_detections import SCORE_PRESETS

    root = resolve_root(kitti_root)
    seqs = list(POINTRCNN_ALL)
    sets = [
        sc.simulated_matches(root, seqs, seed, name="simulated mono, default score"),
        sc.simulated_matches(
            root,
            seqs,
            seed,
            score_model=SCORE_PRESETS["old-default"],
            name="simulated mono, old-default score",
        ),
    ]
    sets += [
        sc.match_file_detections(data_path(*d.split("/")), root, seqs, name=n)
        for n, d in REAL_SCORED_DETECTORS
    ]
    rows: list[dict[str, Any]] = [
        {"detector": m.name, "matched": len(m)} | sc.score_informativeness(m) | sc.temporal_structure(m)
        for m in sets
    ]
    a = sc.assumed_values()
    rows.append(
        {
            "detector": "simulator's assumed latent values",
            **{f"rho_{k}": a["rho"] for k in ("x", "y", "z", "rel_depth")},
            "tail_share": a["tail_prob"],
            "tail_persistence": a["tail_persistence"],
        }
    )
    return rows


#: Columns of :func:`format_score_table`: (key, header).
SCORE_COLUMNS: Final[tuple[tuple[str, str], ...]] = (
    ("spearman", "Spearman(score, rel. err) in depth bins"),
    ("auc_worst10", "AUC(−score, worst 10 %)"),
    ("rho_x", "ρ dx"),
    ("rho_y", "ρ dy"),
    ("rho_z", "ρ dz"),
    ("rho_rel_depth", "ρ dz/z"),
    ("tail_share", "tail share"),
    ("tail_persistence", "P(tail → tail)"),
    ("worst10_persistence", "P(worst 10 % → worst 10 %)"),
)


def format_score_table(rows: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of :func:`score_table` (``–`` where a row has no such value)."""
    lines = [
        "Score and temporal structure of the errors, 13 subtrain sequences (kalpose_env.score_calibration):",
        "ρ = frame-to-frame Spearman correlation of the depth-standardised errors (a Gaussian AR(1) with",
        "coefficient 0.7 has 0.683); tail = |standardised dz/z| > 3; worst 10 % = relative error per",
        "depth bin. The assumed row is the simulator's latent AR(1) coefficient, tail fraction and chain.",
        "",
        "| detector | matched | " + " | ".join(h for _, h in SCORE_COLUMNS) + " |",
        "|---|---:|" + "---:|" * len(SCORE_COLUMNS),
    ]
    for r in rows:
        cells = [str(r["detector"]), str(int(r["matched"])) if "matched" in r else "–"]
        cells += [f"{float(r[k]):.3f}" if k in r and np.isfinite(r[k]) else "–" for k, _ in SCORE_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``kalpose calibrate``: print the ``mono`` calibration table beside the real one.

    Returns 0, or 1 with ``--strict`` when a target fails.
    """
    parser = argparse.ArgumentParser(
        prog="kalpose calibrate",
        description="Compare the mono detector model with real monocular detector errors "
        "(data/mono_detector_stats.md), per GT depth bin.",
    )
    parser.add_argument("--source", choices=("kitti", "synthetic"), default="kitti")
    parser.add_argument("--seed", type=int, default=0, help="detector (and scene) seed")
    parser.add_argument(
        "--kitti-root",
        default=None,
        help="KITTI tracking root (default: $KALPOSE_KITTI_ROOT or data/kitti_tracking)",
    )
    parser.add_argument("--strict", action="store_true", help="exit with status 1 when a target fails")
    args = parser.parse_args(argv)
    tracks = load_source_tracks(args.source, args.seed, args.kitti_root)
    sim = calibration_table(tracks, MonoDetector(), args.seed)
    n_frames = sum(len(t) for t in tracks)
    print(f"mono detector on {args.source}: {len(tracks)} tracks, {n_frames} frames, seed {args.seed}")
    print(format_calibration(sim, REAL_TABLE))
    if args.source == "kitti":
        print()
        print(format_score_table(score_table(args.kitti_root, args.seed)))
    failed = [c for c in compare_to_target(sim, REAL_TABLE) if not c["passed"]]
    return 1 if (args.strict and failed) else 0


if __name__ == "__main__":
    raise SystemExit(main())
