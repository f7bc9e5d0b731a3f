"""Does smoothing a detector's files help or hurt, per detector, per way of choosing the noise? (issue #24)

For every detector the result files are smoothed (:func:`train.smooth.smooth_directory` as
``kalpose smooth`` does: the model-based smoothers on whole tracks, the self-fit on windows of T;
linked with the gates :func:`agents.selffit.data.choose_link` picks from the files, camera
frame, no ego poses) by each smoother and scored against the labels. Rows (smoothers):

* ``raw`` — the files as they are;
* ``rts-cv`` — the constant-velocity RTS smoother with its generic defaults
  (``make_agent("rts-cv", frame="camera")``: no fit to any detector);
* ``supervised`` — ``rts-robust-tuned`` fitted with labels on that detector
  (``make_agent("rts-robust-tuned", scenario=S, frame="camera")``): ``kitti-pointrcnn`` (fitted on the
  9 other PointRCNN sequences) for PointRCNN, ``kitti-mono`` (fitted on the subtrain windows) for
  the simulated mono files; none exists for ``lifted2d_rrc`` nor for the white mono detector (—);
* ``self-fit`` — the unsupervised fit on the scored files themselves
  (``agents.selffit.self_fit_files(DIR, sequences=...)``, no labels read) run by
  ``SelfFitAgent(fit, "robust")``; axes its safety rule keeps raw stay raw;
* ``kitti-mono fit`` — ``rts-robust-tuned`` with the kitti-mono fit applied anyway (the mismatch: what
  a user gets who smooths any detector with the simulated mono detector's noise; on the simulated
  mono files it is the supervised row).

Detectors (column groups): ``pointrcnn`` (real LiDAR, the held-out sequences 5, 7, 10, 19),
``lifted2d_rrc`` (real camera: RRC 2D boxes lifted to 3D, no heading: its Mederr is meaningless, the
same 4 sequences), ``mono`` (the simulated mono detector's result files, kitti subval sequences, seed
0, :func:`kalpose_env.simulated_detections.write_mono_detections`) and ``mono-white`` (the same
detector with temporally white errors, ``MonoDetector(error_correlation=0.0)``; its detection and
heavy-tail states stay as persistent as the default's).

Metrics: AP_3D@0.7 and AP_BEV@0.7 moderate (R40, :func:`kalpose_env.kitti_ap.evaluate_kitti_ap`) of
the files; ARED % and Mederr ° of the files' positions against the labels on the detected frames of
the windows (``build_windows("kitti", "file", 20, 1, "all", 0, ...)`` on the files: the labels'
tracks, every window of 20 frames, stride 1, each frame's matched detection; tracks shorter than 20
frames are not in the windows); the number of window frames matched (``n det``: the association of
smoothed files may match other frames than the raw files'); and the track-bootstrap 95 % interval
of the ARED difference to raw (:mod:`train.intervals`, 1000 resamples of the labels' tracks, seed 0)
on the window frames matched in both the raw and the smoothed files. Prints one Markdown table and,
with ``--json``, the numbers::

    .venv/bin/python benchmarks/leave_detector_out.py [--detectors pointrcnn,lifted2d_rrc,mono,mono-white]
        [--out runs/leave-detector-out] [--json F]
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents import make_agent
from agents.base import Agent
from agents.selffit import SelfFitAgent, choose_link, self_fit_files
from kalpose_env.atomic import atomic_write_json
from kalpose_env.detectors import MonoDetector
from kalpose_env.kitti_ap import evaluate_kitti_ap
from kalpose_env.linking import LINK_PRESETS
from kalpose_env.metrics import summarize
from kalpose_env.paths import data_path, kitti_root
from kalpose_env.scenarios import POINTRCNN_HELDOUT, split_sequences
from kalpose_env.simulated_detections import MonoFileModel, write_mono_detections
from kalpose_env.windows import WindowsDataset, build_windows
from train.intervals import Draw, bootstrap_table
from train.smooth import smooth_directory
from train.track_estimates import SmoothSettings

SMOOTHERS = ("raw", "rts-cv", "supervised", "self-fit", "kitti-mono fit")


@dataclass(frozen=True)
class Detector:
    """One column group: where its files come from, which sequences are scored, its supervised fit."""

    label: str
    sequences: tuple[int, ...]
    supervised: str | None
    source: str | None = None  # a folder under the data root; None: simulated into the work folder
    mono: MonoDetector | None = None


DETECTORS: dict[str, Detector] = {
    "pointrcnn": Detector(
        "PointRCNN (real LiDAR), held-out 5 7 10 19",
        tuple(POINTRCNN_HELDOUT),
        "kitti-pointrcnn",
        source="detections/pointrcnn",
    ),
    "lifted2d_rrc": Detector(
        "lifted2d_rrc (real camera, no heading), 5 7 10 19",
        tuple(POINTRCNN_HELDOUT),
        None,
        source="detections/lifted2d_rrc",
    ),
    "mono": Detector(
        "simulated mono, kitti subval, seed 0",
        tuple(split_sequences("subval")),
        "kitti-mono",
        mono=MonoDetector(),
    ),
    "mono-white": Detector(
        "simulated mono, white errors (error_correlation 0), kitti subval, seed 0",
        tuple(split_sequences("subval")),
        None,
        mono=MonoDetector(error_correlation=0.0),
    ),
}


def detector_files(name: str, det: Detector, work: Path) -> Path:
    """The detector's result files: the stored folder, or the simulated files written into ``work``."""
    if det.source is not None:
        return data_path(*det.source.split("/"))
    out = work / "files" / name
    out.mkdir(parents=True, exist_ok=True)
    write_mono_detections(
        out, kitti_root(), list(det.sequences), seed=0, detector=det.mono, model=MonoFileModel()
    )
    return out


def windows(files: Path, seqs: list[int]) -> WindowsDataset:
    return build_windows("kitti", "file", 20, 1, "all", 0, sequences=seqs, detections=str(files))


def file_scores(files: Path, seqs: list[int]) -> tuple[dict[str, Any], WindowsDataset]:
    """AP of the files and the position error of their matched detections on the windows."""
    r40 = evaluate_kitti_ap(kitti_root(), files, seqs).to_dict()["R40"]
    ds = windows(files, seqs)
    m = summarize(np.asarray(ds.meas), np.asarray(ds.gt), np.asarray(ds.detected, dtype=bool))
    return {
        "ap3d_07_moderate": float(r40["3d@0.7"][1]),
        "apbev_07_moderate": float(r40["bev@0.7"][1]),
        "ared_pct": float(m["ared_pct"]),
        "mederr_deg": float(m["mederr_deg"]),
        "n_detected": int(m["n_frames"]),
        "association": ds.notes.get("association", ""),
    }, ds


def ared_delta(raw: WindowsDataset, ds: WindowsDataset) -> dict[str, Any]:
    """Track-bootstrap interval of ARED(smoothed) − ARED(raw) on the frames both matched."""
    if raw.gt.shape != ds.gt.shape or not np.array_equal(raw.gt, ds.gt):
        raise RuntimeError("the windows of the raw and the smoothed files differ: cannot pair them")
    both = np.asarray(raw.detected, dtype=bool) & np.asarray(ds.detected, dtype=bool)
    est = {"raw": [np.asarray(raw.meas)], "smoothed": [np.asarray(ds.meas)]}
    draw = Draw(np.asarray(raw.gt), both, np.asarray(raw.sequence), np.asarray(raw.track), est)
    table = bootstrap_table([draw], "detected", reference="raw", keys=("ared_pct",))
    return {
        "delta_ared_pct": table["agents"]["smoothed"]["delta_ared_pct"],
        "n_common": int(both.sum()),
        "n_tracks": int(table["n_tracks"]),
    }


def make_smoothers(det: Detector, files: Path, seqs: list[int]) -> dict[str, Callable[[], tuple[Agent, str]]]:
    """Row name → a maker of (agent, note); rows without an agent are left out."""

    def self_fit() -> tuple[Agent, str]:
        fit, summary = self_fit_files(files, sequences=seqs)
        return SelfFitAgent(fit, "robust"), summary

    out: dict[str, Callable[[], tuple[Agent, str]]] = {
        "rts-cv": lambda: (make_agent("rts-cv", frame="camera"), "")
    }
    if det.supervised is not None:
        sup = det.supervised
        out["supervised"] = lambda: (make_agent("rts-robust-tuned", scenario=sup, frame="camera"), sup)
    out["self-fit"] = self_fit
    out["kitti-mono fit"] = lambda: (
        make_agent("rts-robust-tuned", scenario="kitti-mono", frame="camera"),
        "kitti-mono",
    )
    return out


def run_detector(name: str, det: Detector, work: Path) -> dict[str, Any]:
    t0 = time.perf_counter()
    seqs = list(det.sequences)
    files = detector_files(name, det, work)
    link = choose_link(files, seqs)
    logging.info("%s: %s, sequences %s, link %s", name, files, seqs, link)
    rows: dict[str, Any] = {}
    raw, raw_ds = file_scores(files, seqs)
    rows["raw"] = raw
    logging.info("  raw: %s", {k: v for k, v in raw.items() if k != "association"})
    for row, maker in make_smoothers(det, files, seqs).items():
        t1 = time.perf_counter()
        agent, note = maker()
        out = work / "smoothed" / name / row.replace(" ", "-")
        stats = smooth_directory(
            agent, files, out, seqs, SmoothSettings(link=LINK_PRESETS[link]), None, overwrite=True
        )
        r, ds = file_scores(out, seqs)
        r |= ared_delta(raw_ds, ds)
        r |= {"note": note, "smooth": stats.to_dict(), "seconds": round(time.perf_counter() - t1, 1)}
        rows[row] = r
        logging.info("  %s: %s", row, {k: v for k, v in r.items() if k not in ("association", "smooth")})
    return {
        "label": det.label,
        "sequences": seqs,
        "link": link,
        "rows": rows,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def cells(r: dict[str, Any], raw: dict[str, Any]) -> list[str]:
    """AP_3D, AP_BEV, ARED, Δ ARED [CI], Mederr, n matched of one row."""
    out = [f"{r[k]:.2f}" for k in ("ap3d_07_moderate", "apbev_07_moderate", "ared_pct")]
    d = r.get("delta_ared_pct")
    out.append("—" if d is None else f"{d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}]")
    out.append(f"{r['mederr_deg']:.2f}")
    n = r["n_detected"] - raw["n_detected"]
    out.append(f"{r['n_detected']}" + (f" ({n:+d})" if n else ""))
    return out


def table(res: dict[str, dict[str, Any]]) -> str:
    lines = [
        "| detector (link) | smoother | AP_3D@0.7 mod. | AP_BEV@0.7 mod. | ARED % | Δ ARED to raw [95 %] "
        "| Mederr ° | matched frames |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in res.values():
        raw = r["rows"]["raw"]
        for row in SMOOTHERS:
            head = f"{r['label']} ({r['link']})" if row == "raw" else ""
            got = r["rows"].get(row)
            body = ["—"] * 6 if got is None else cells(got, raw)
            lines.append(f"| {head} | {row} | " + " | ".join(body) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--detectors", default=",".join(DETECTORS), help="comma-separated subset of " + ", ".join(DETECTORS)
    )
    ap.add_argument("--out", default="runs/leave-detector-out", help="work folder (files, smoothed files)")
    ap.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    names = [n for n in args.detectors.split(",") if n]
    unknown = [n for n in names if n not in DETECTORS]
    if unknown:
        ap.error(f"unknown detector(s) {', '.join(unknown)}; valid: {', '.join(DETECTORS)}")
    work = Path(args.out)
    res = {n: run_detector(n, DETECTORS[n], work) for n in names}
    print(
        "AP: R40, moderate. ARED, Mederr: the window frames matched to the files' detections; Δ ARED: "
        "track-bootstrap 95 % interval on the frames matched in both the raw and the smoothed files; "
        "matched frames: window frames (change to raw)."
    )
    print(table(res))
    if args.json:
        atomic_write_json(args.json, res)


if __name__ == "__main__":
    main()
