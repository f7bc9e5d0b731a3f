"""How do the headline agents fare over a family of simulated mono detectors? (issue #25 items 2, 8)

The kitti-mono numbers rest on one simulated detector (:class:`kalpose_env.detectors.MonoDetector`
at its defaults). This script scores the headline agents under a family of detectors around it, each
a ``MonoDetector`` with one field changed (the windows option ``detector_kwargs``; the scenes,
tracks and the data seed 0 of ``scenario_windows("kitti-mono", ...)`` stay the same):

* ``rho0``, ``rho0.4``, ``rho0.7`` (the default), ``rho0.9`` — ``error_correlation`` ρ, the AR(1)
  coefficient of the continuous errors from frame to frame (0: white errors);
* ``tail-low``, ``tail-high`` (at ρ 0.7) — ``state_persistence`` λ, the persistence of the sticky
  chain of the heavy-tail state (and, the same λ, of the detection state: the detector has one
  field for both). Its tail chain ``P(tail → tail) = λ + (1 − λ)·tail_prob``
  (:func:`kalpose_env.score_calibration.assumed_values`) is 0.721 at the default λ 0.7;
  ``tail-low`` is λ 0 (0.07: a tail frame is followed by a tail frame no more often than any frame,
  a tail lasts 1.08 frames), ``tail-high`` λ 0.9032 (0.91: the ``lifted2d_rrc``-like persistence
  that ``kalpose calibrate`` measures on the real camera detector).

The score model (what ``hybrid-rts-noise`` reads) is varied by ``benchmarks/score_sensitivity.py``;
it is not redone here.

Per setting the subtrain windows (for fitting) and the subval windows (for scoring) are built with
that detector, and the agents are:

* ``raw`` — the detections;
* ``kf-cv-tuned``, ``rts-cv-tuned`` — REFITTED on the setting's subtrain windows, capped at
  ``--max-fit-windows`` (default 2000, evenly spread, as the shipped fits): ML, then the paper loss
  of the filter / smoother, exact gradients (:func:`agents.kalman.fastfit.fit_or_reuse`, the fast
  objective of ``kalpose fit-kf``; reused from ``OUT/kf_fit_cache.json`` for the same data). The
  fast fit is of the camera-frame filter, so these two run in the camera frame (the shipped
  kitti-mono ones run in the world frame with a world-frame fit);
* ``rts-robust-tuned`` — REFITTED on the setting's subtrain windows
  (``make_agent("rts-robust-tuned", scenario="kitti-mono", train=...)``: its fit is keyed by the
  data's fingerprint, :mod:`agents.fit_cache`, so ρ 0.7 is the shipped fit), its own cap of 3000
  windows, world frame (its default);
* ``deepkalpose``, ``hybrid-rts`` — AS SHIPPED: the kitti-mono weights of the training seeds
  ``--train-seeds`` (default 0, 1, 2; the mean over seeds), trained on the default detector
  (``hybrid-rts``'s base smoother is fitted on the default detector's subtrain, as when trained).

Scored on the detected frames of the subval windows (the paper's protocol): ARED %, Mederr °,
Acc(π/6) %, ARED × raw, ARED × ``kf-cv-tuned`` (the paper's ratio: DeepKalPose over its model-based
KF), and the track-bootstrap 95 % interval of each ARED (:mod:`train.intervals`, 1000 resamples of
the tracks, seed 0; the seeds averaged inside each resample). A second table sets DeepKalPose's
ratios at ρ 0 and ρ 0.7 beside the paper's Table 2 (Di Bella, Lyu, Munteanu, "DeepKalPose",
Electronics Letters 60(8) e13191, 2024; arXiv 2404.16558:
ARED 0.73× raw, 0.79× its model-based KF, Acc(π/6) +4.5 points; KITTI tracking, a real monocular
detector; docs/results.md "Against the paper"). The closing line names the agent whose worst ARED
over the settings run is lowest (and the one whose worst ARED × raw is lowest), computed from the
table. In the full run below (issue #25: all six settings, 2000 fit windows, seeds 0, 1, 2; 7 min
wall, 6.5 CPU-minutes on one thread) that is ``rts-robust-tuned`` on both counts: worst ARED
3.085 % and 0.758× raw, both at ρ 0.9 (the shipped ``hybrid-rts`` ties it at ρ 0.7, 2.490 against
2.493 %, and falls behind it at every other setting, 3.249 % at ρ 0.9: its network learned the
default detector). The printed line, not this paragraph, is what a rerun's numbers say.

Prints Markdown tables and, with ``--json``, the numbers::

    nice -n 10 env OMP_NUM_THREADS=1 .venv/bin/python benchmarks/sensitivity.py
        [--settings rho0,rho0.4,rho0.7,rho0.9,tail-low,tail-high] [--max-fit-windows 2000]
        [--train-seeds 0,1,2] [--out runs/sensitivity] [--json F]
"""

from __future__ import annotations

import argparse
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import torch

from agents import make_agent
from agents.base import Agent
from agents.kalman.params import write_params
from kalpose_env.atomic import atomic_write_json
from kalpose_env.detectors import MonoDetector
from kalpose_env.metrics import summarize
from kalpose_env.score_calibration import assumed_values
from kalpose_env.windows import WindowsDataset, scenario_windows
from train.intervals import Draw, bootstrap_table

SCENARIO: Final = "kitti-mono"
KEYS: Final = ("ared_pct", "mederr_deg", "acc_pi6_pct")
AGENTS: Final = ("raw", "kf-cv-tuned", "rts-cv-tuned", "rts-robust-tuned", "deepkalpose", "hybrid-rts")
#: Agents refitted per setting (the rest are as shipped).
REFITTED: Final = ("kf-cv-tuned", "rts-cv-tuned", "rts-robust-tuned")
#: Learned agents with shipped weights per training seed.
LEARNED: Final = ("deepkalpose", "hybrid-rts")
#: The paper's Table 2 (arXiv 2404.16558; docs/results.md "Against the paper").
PAPER: Final = {"ared_x_raw": 0.73, "ared_x_kf": 0.79, "acc_gain": 4.5}
#: The tail chain's persistence P(tail → tail) ``kalpose calibrate`` measures on lifted2d_rrc.
TAIL_HIGH: Final = 0.91


def persistence_for(tail_persistence: float, tail_prob: float = MonoDetector().tail_prob) -> float:
    """The ``state_persistence`` λ whose tail chain has ``P(tail → tail) = tail_persistence``."""
    return (tail_persistence - tail_prob) / (1.0 - tail_prob)


@dataclass(frozen=True)
class Setting:
    """One detector of the family: its label and the ``MonoDetector`` fields changed."""

    label: str
    kwargs: dict[str, Any] = field(default_factory=dict)

    def detector(self) -> MonoDetector:
        return MonoDetector(**self.kwargs)


SETTINGS: Final[dict[str, Setting]] = {
    "rho0": Setting("ρ 0 (white errors)", {"error_correlation": 0.0}),
    "rho0.4": Setting("ρ 0.4", {"error_correlation": 0.4}),
    "rho0.7": Setting("ρ 0.7 (default)"),
    "rho0.9": Setting("ρ 0.9", {"error_correlation": 0.9}),
    "tail-low": Setting("ρ 0.7, tail λ 0 (short-lived)", {"state_persistence": 0.0}),
    "tail-high": Setting(
        f"ρ 0.7, tail λ {persistence_for(TAIL_HIGH):.4f} (lifted2d_rrc-like)",
        {"state_persistence": round(persistence_for(TAIL_HIGH), 4)},
    ),
}


def windows(setting: Setting, split: str) -> WindowsDataset:
    """The kitti-mono windows of ``split`` measured by the setting's detector (data seed 0)."""
    if not setting.kwargs:  # the default detector: exactly the scenario's windows
        return scenario_windows(SCENARIO, split)
    return scenario_windows(SCENARIO, split, detector_kwargs=dict(setting.kwargs))


def make(name: str, fit_ds: WindowsDataset, fit_cap: int, work: Path, seed: int) -> Agent:
    """The agent ``name`` of one setting: refitted on ``fit_ds`` or as shipped (module docstring)."""
    if name in ("kf-cv-tuned", "rts-cv-tuned"):
        # a params file without fits: make_tuned then fits on train= (fit_or_reuse) instead of
        # loading the shipped kitti-mono noise
        empty = work / "no-stored-fits.json"
        if not empty.is_file():
            write_params({"entries": {}}, empty)
        return make_agent(
            name,
            frame="camera",
            scenario=SCENARIO,
            train=fit_ds.spread(fit_cap),
            params_path=str(empty),
            fit_cache=str(work / "kf_fit_cache.json"),
        )
    if name == "rts-robust-tuned":
        return make_agent(name, scenario=SCENARIO, train=fit_ds)
    if name in LEARNED:
        return make_agent(name, scenario=SCENARIO, train_seed=seed)
    return make_agent(name)


def metrics(est: npt.NDArray[np.float64], ds: WindowsDataset) -> dict[str, float]:
    d = summarize(est, np.asarray(ds.gt), np.asarray(ds.detected, dtype=bool))
    return {k: float(d[k]) for k in KEYS}


def run_setting(name: str, setting: Setting, fit_cap: int, seeds: list[int], work: Path) -> dict[str, Any]:
    t0 = time.perf_counter()
    fit_ds = windows(setting, "subtrain")
    ds = windows(setting, "subval")
    logging.info(
        "%s: %s, subtrain %d windows (KF fits on %d), subval %d windows",
        name,
        setting.kwargs or "defaults",
        fit_ds.n_windows,
        min(fit_cap, fit_ds.n_windows),
        ds.n_windows,
    )
    ests: dict[str, list[npt.NDArray[np.float64]]] = {}
    rows: dict[str, Any] = {}
    for agent_name in AGENTS:
        t1 = time.perf_counter()
        use = seeds if agent_name in LEARNED else [0]
        ests[agent_name] = [make(agent_name, fit_ds, fit_cap, work, s).estimate(ds) for s in use]
        per_seed = [metrics(e, ds) for e in ests[agent_name]]
        row: dict[str, Any] = {k: float(np.mean([p[k] for p in per_seed])) for k in KEYS}
        if len(use) > 1:
            row |= {f"{k}_per_seed": [p[k] for p in per_seed] for k in KEYS}
        row |= {
            "seeds": use if agent_name in LEARNED else [],
            "refitted": agent_name in REFITTED,
            "seconds": round(time.perf_counter() - t1, 1),
        }
        rows[agent_name] = row
        logging.info("  %s: %s", agent_name, {k: round(row[k], 3) for k in (*KEYS, "seconds")})
    draw = Draw(ds.gt, ds.detected, ds.sequence, ds.track, ests)
    table = bootstrap_table([draw], "detected", reference="raw", keys=("ared_pct",))
    raw, kf = rows["raw"], rows["kf-cv-tuned"]
    for agent_name, row in rows.items():
        row["ared_ci"] = table["agents"][agent_name]["ared_pct"]
        row["ared_x_raw"] = row["ared_pct"] / raw["ared_pct"]
        row["ared_x_kf"] = row["ared_pct"] / kf["ared_pct"]
        row["acc_gain"] = row["acc_pi6_pct"] - raw["acc_pi6_pct"]
    return {
        "label": setting.label,
        "detector_kwargs": dict(setting.kwargs),
        "tail_persistence": assumed_values(setting.detector())["tail_persistence"],
        "n_fit_windows": min(fit_cap, fit_ds.n_windows),
        "n_subtrain_windows": fit_ds.n_windows,
        "n_windows": ds.n_windows,
        "n_detected": int(np.asarray(ds.detected).sum()),
        "n_tracks": int(table["n_tracks"]),
        "rows": rows,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def main_table(res: dict[str, dict[str, Any]]) -> str:
    lines = [
        "| detector | P(tail→tail) | agent | ARED % [95 %] | Mederr ° | Acc(π/6) % | ARED × raw "
        "| ARED × kf-cv-tuned |",
        "|---|---:|---|---:|---:|---:|---:|---:|",
    ]
    for r in res.values():
        for i, (agent_name, row) in enumerate(r["rows"].items()):
            head = f"{r['label']} | {r['tail_persistence']:.3f}" if i == 0 else " | "
            ci = row["ared_ci"]
            tag = " (refit)" if row["refitted"] else (" (shipped)" if agent_name in LEARNED else "")
            lines.append(
                f"| {head} | {agent_name}{tag} | {ci[0]:.3f} [{ci[1]:.3f}, {ci[2]:.3f}] "
                f"| {row['mederr_deg']:.3f} | {row['acc_pi6_pct']:.2f} | {row['ared_x_raw']:.3f} "
                f"| {row['ared_x_kf']:.3f} |"
            )
    return "\n".join(lines)


def paper_table(res: dict[str, dict[str, Any]]) -> str | None:
    """DeepKalPose's ratios at ρ 0 and ρ 0.7 beside the paper's Table 2 (None: neither was run)."""
    got = [n for n in ("rho0", "rho0.7") if n in res]
    if not got:
        return None
    lines = [
        "| DeepKalPose (shipped, kitti-mono) | ARED × raw | ARED × model-based KF (kf-cv-tuned, refit) "
        "| Acc(π/6) − raw, points |",
        "|---|---:|---:|---:|",
        f"| paper, Table 2 (real mono detector) | {PAPER['ared_x_raw']:.2f} | {PAPER['ared_x_kf']:.2f} "
        f"| +{PAPER['acc_gain']:.1f} |",
    ]
    for n in got:
        row = res[n]["rows"]["deepkalpose"]
        lines.append(
            f"| here, {res[n]['label']} | {row['ared_x_raw']:.3f} | {row['ared_x_kf']:.3f} "
            f"| {row['acc_gain']:+.2f} |"
        )
    return "\n".join(lines)


def worst_case(res: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Per agent its worst ARED and worst ARED × raw over the settings; the agents best at each."""
    worst: dict[str, Any] = {}
    for a in AGENTS:
        ared = {n: r["rows"][a]["ared_pct"] for n, r in res.items()}
        ratio = {n: r["rows"][a]["ared_x_raw"] for n, r in res.items()}
        wa, wr = max(ared, key=ared.__getitem__), max(ratio, key=ratio.__getitem__)
        worst[a] = {"ared_pct": [ared[wa], wa], "ared_x_raw": [ratio[wr], wr]}
    best = min(worst, key=lambda a: worst[a]["ared_pct"][0])
    best_ratio = min(worst, key=lambda a: worst[a]["ared_x_raw"][0])
    return {"per_agent": worst, "best_worst_ared": best, "best_worst_ratio": best_ratio}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--settings", default=",".join(SETTINGS), help="comma-separated subset of " + ", ".join(SETTINGS)
    )
    ap.add_argument(
        "--max-fit-windows", type=int, default=2000, help="subtrain windows the KF / RTS noise fits use"
    )
    ap.add_argument("--train-seeds", default="0,1,2", help="training seeds of the shipped learned agents")
    ap.add_argument("--out", default="runs/sensitivity", help="work folder (the KF fit cache)")
    ap.add_argument("--json", default=None, help="also write the numbers to this JSON file")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    names = [n for n in args.settings.split(",") if n]
    unknown = [n for n in names if n not in SETTINGS]
    if unknown:
        ap.error(f"unknown setting(s) {', '.join(unknown)}; valid: {', '.join(SETTINGS)}")
    seeds = [int(s) for s in args.train_seeds.split(",") if s]
    work = Path(args.out)
    work.mkdir(parents=True, exist_ok=True)
    t0, c0 = time.perf_counter(), time.process_time()
    res = {n: run_setting(n, SETTINGS[n], args.max_fit_windows, seeds, work) for n in names}
    worst = worst_case(res)
    print(
        f"{SCENARIO} subval windows, detected frames, one simulated mono detector per row group (data "
        f"seed 0); kf-cv-tuned / rts-cv-tuned refitted (camera frame, {args.max_fit_windows} subtrain "
        "windows), rts-robust-tuned refitted (world frame, 3000), deepkalpose / hybrid-rts as shipped "
        f"(training seeds {seeds}, mean). ARED interval: track bootstrap, 95 %, 1000 resamples."
    )
    print(main_table(res))
    paper = paper_table(res)
    if paper is not None:
        print(
            "\nPaper reproduction (Di Bella, Lyu, Munteanu, DeepKalPose, Electronics Letters 2024, "
            "arXiv 2404.16558, Table 2):"
        )
        print(paper)
    pa = worst["per_agent"]
    b, br = worst["best_worst_ared"], worst["best_worst_ratio"]
    print(
        f"\nWorst case over {', '.join(names)}: best agent {b} (worst ARED {pa[b]['ared_pct'][0]:.3f} % "
        f"at {pa[b]['ared_pct'][1]}); lowest worst ARED × raw: {br} ({pa[br]['ared_x_raw'][0]:.3f} "
        f"at {pa[br]['ared_x_raw'][1]})."
    )
    out = {
        "scenario": SCENARIO,
        "max_fit_windows": args.max_fit_windows,
        "train_seeds": seeds,
        "paper": PAPER,
        "settings": res,
        "worst_case": worst,
        "wall_s": round(time.perf_counter() - t0, 1),
        "cpu_s": round(time.process_time() - c0, 1),
    }
    logging.info("wall %.0f s, CPU %.0f s", out["wall_s"], out["cpu_s"])
    if args.json:
        atomic_write_json(args.json, out)


if __name__ == "__main__":
    main()
