"""How much of ``hybrid-rts-noise``'s gain rests on the simulated detector's score model? (issues #11, #25)

``hybrid-rts-noise`` reads the detector's confidence (``ds.score``). The simulated mono detector's
score is an assumption (:mod:`kalpose_env.simulated_detections`): its logit falls by
``score_error`` per unit of relative position error, so it tells the network part of the frame's
own error. The default ``score_error`` = 4.5 is calibrated to the real PointRCNN score (issue #25);
the shipped networks were trained under the old default 10 (``old-default``). This script measures
the assumption against the real detectors and scores and retrains the agent under other score models:

1. **Calibration.** :mod:`kalpose_env.score_calibration`: the Spearman correlation of the score
   with the relative position error ``‖t̂ − t‖ / ‖t‖`` of the detected frames within depth bins,
   averaged over the bins (depth lowers both, so the pooled correlation would mostly measure
   depth), and the AUC of ``−score`` for the worst 10 % of errors per bin. Rows: the real
   detectors (PointRCNN, LiDAR; ``lifted2d_rrc``, a camera detector; matched to the labels by 2D
   IoU ≥ 0.5) and the simulated mono detector at each score model on the same 13 subtrain KITTI
   sequences; and synthetic-mono from its subtrain windows (each detected frame once).
2. **Scoring the shipped agent** (``--compare``). For each score model, ``hybrid-rts-noise`` as
   shipped (every training seed of ``--seeds``) against its base ``rts-robust-tuned`` on the
   ``--scenario`` subval windows with that score model (detected frames, each agent's own frame),
   with the track-bootstrap 95 % interval of each ARED and of the paired difference
   (:mod:`train.intervals`, as ``kalpose compare --reference rts-robust-tuned``).
3. **Retraining** (``--train``). For each score model of ``--variants`` (``score_error`` values,
   ``old-default``, or ``none``: the network without the score feature, ``--no-score``; the old
   default's is the shipped agent), ``hybrid-rts-noise`` is trained as shipped
   (:func:`train.hybrid_noise.train_noise`, every window set with that score model) for
   ``--seeds`` and scored on subval windows with the same score model (detected frames, world
   frame): ARED % / Mederr ° / Acc(π/6) %.

Variants are the default (calibrated, always first) and ``--variants``. Prints Markdown tables::

    .venv/bin/python benchmarks/score_sensitivity.py [--compare] [--train] [--scenario kitti-mono]
        [--variants old-default,0] [--seeds 0,1,2] [--out runs/score-sensitivity] [--json F]
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents import make_agent
from kalpose_env.atomic import atomic_write_json
from kalpose_env.metrics import summarize
from kalpose_env.paths import data_path, kitti_root
from kalpose_env.scenarios import POINTRCNN_ALL
from kalpose_env.score_calibration import (
    match_file_detections,
    score_informativeness,
    simulated_matches,
    windows_matches,
)
from kalpose_env.serial import config_to_dict
from kalpose_env.simulated_detections import DEFAULT_SCORE_ERROR, SCORE_PRESETS
from kalpose_env.windows import WindowsDataset, scenario_windows
from train.agent_runs import run_agents
from train.hybrid_noise import NoiseTrainConfig, train_noise
from train.intervals import Draw, bootstrap_table

KEYS = ("ared_pct", "mederr_deg", "acc_pi6_pct")


#: ``--variants`` entry for the network without the score feature.
NO_SCORE = "none"
#: ``--variants`` entry for the score model before the calibration (the shipped networks').
OLD = "old-default"
#: The real detectors with scores (label, directory under the data root).
REAL = (
    ("PointRCNN (real, LiDAR)", "detections/pointrcnn"),
    ("lifted2d_rrc (real, camera)", "detections/lifted2d_rrc"),
)


def score_model(error: float | str | None) -> dict[str, float] | None:
    """The ``score_model`` windows option of a variant, always explicit (a training recipe then says
    which score it read even after a change of default); None for the network without the score."""
    if error == NO_SCORE:
        return None
    if error is None:
        return dict(SCORE_PRESETS["default"])
    if error == OLD:
        return dict(SCORE_PRESETS[OLD])
    return {"score_error": float(error)}


def label(error: float | str | None) -> str:
    if error is None:
        return f"{DEFAULT_SCORE_ERROR:g} (default)"
    if error == OLD:
        return f"{SCORE_PRESETS[OLD]['score_error']:g} (old-default)"
    return error if isinstance(error, str) else f"{error:g}"


def calibration(variants: list[float | str | None]) -> list[dict[str, Any]]:
    root = kitti_root()
    seqs = list(POINTRCNN_ALL)
    rows: list[dict[str, Any]] = []
    for name, d in REAL:
        rows.append(
            {"windows": name} | score_informativeness(match_file_detections(data_path(d), root, seqs))
        )
    for e in variants:
        if e == NO_SCORE:
            continue
        m = simulated_matches(root, seqs, 0, score_model=score_model(e))
        rows.append(
            {"windows": f"kitti-mono (13 subtrain sequences), score_error {label(e)}"}
            | score_informativeness(m)
        )
    for e in variants:
        if e == NO_SCORE:
            continue
        ds = scenario_windows("synthetic-mono", "subtrain", score_model=score_model(e))
        rows.append(
            {"windows": f"synthetic-mono subtrain, score_error {label(e)}"}
            | score_informativeness(windows_matches(ds))
        )
    return rows


def compare_shipped(
    scenario: str, variants: list[float | str | None], seeds: list[int]
) -> list[dict[str, Any]]:
    """The shipped ``hybrid-rts-noise`` (training seeds ``seeds``) against ``rts-robust-tuned`` on
    the subval windows of every score model, with the track-bootstrap intervals (module docstring)."""
    names = ["rts-robust-tuned", "hybrid-rts-noise"]
    rows = []
    for e in variants:
        if e == NO_SCORE:
            continue
        ds = scenario_windows(scenario, "subval", score_model=score_model(e))
        train = scenario_windows(scenario, "subtrain", score_model=score_model(e))
        kwargs = {"scenario": scenario, "train": train, "model": ds.model, "seed": 0}
        runs = run_agents(names, ds, kwargs, seeds)
        draw = Draw(ds.gt, ds.detected, ds.sequence, ds.track, {r.name: r.estimates for r in runs})
        table = bootstrap_table([draw], "detected", reference="rts-robust-tuned")
        a = table["agents"]
        rows.append(
            {
                "score_error": label(e),
                "seeds": runs[1].seeds,
                "n_tracks": table["n_tracks"],
                "rts_robust_tuned_ared": a["rts-robust-tuned"]["ared_pct"],
                "hybrid_rts_noise_ared": a["hybrid-rts-noise"]["ared_pct"],
                "delta_ared": a["hybrid-rts-noise"]["delta_ared_pct"],
            }
        )
        logging.info("  score_error %s: %s", label(e), rows[-1])
    return rows


def scores(agent: Any, ds: WindowsDataset) -> dict[str, float]:
    est = agent.estimate(ds)
    d = summarize(est, np.asarray(ds.gt), np.asarray(ds.detected, dtype=bool))
    return {k: float(d[k]) for k in KEYS}


def trained(cfg: NoiseTrainConfig, out: Path) -> Path:
    """The checkpoint of ``cfg`` in ``out``: an earlier run's when its recipe is exactly ``cfg``
    (so an interrupted benchmark resumes), else a new training."""
    path = out / "hybrid-rts-noise.json"
    if path.is_file():
        recipe = json.loads(path.read_text(encoding="utf-8")).get("training", {}).get("recipe")
        if recipe == config_to_dict(cfg):
            logging.info("  reusing %s (the same recipe)", path)
            return path
    return train_noise(cfg, out)


def retrain(
    scenario: str, variants: list[float | str | None], seeds: list[int], out: Path
) -> list[dict[str, Any]]:
    rows = []
    for e in variants:
        ds = scenario_windows(scenario, "subval", score_model=score_model(e))
        per_seed = []
        for s in seeds:
            t0 = time.perf_counter()
            if e == OLD:  # the shipped agent: trained under the old default
                agent = make_agent("hybrid-rts-noise", scenario=scenario, train_seed=s)
            else:
                cfg = replace(
                    NoiseTrainConfig(scenario=scenario),
                    train_seed=s,
                    score=e != NO_SCORE,
                    score_model=score_model(e),
                )
                path = trained(cfg, out / f"{scenario}-score_error-{label(e)}" / f"seed{s}")
                agent = make_agent("hybrid-rts-noise", scenario=scenario, checkpoint=path.parent)
            per_seed.append(scores(agent, ds))
            logging.info(
                "  score_error %s seed %d: %s (%.0f s)", e, s, per_seed[-1], time.perf_counter() - t0
            )
        row: dict[str, Any] = {"score_error": label(e), "seeds": seeds}
        row |= {k: float(np.mean([p[k] for p in per_seed])) for k in KEYS}
        row |= {f"{k}_std": float(np.std([p[k] for p in per_seed])) for k in KEYS}
        rows.append(row)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="kitti-mono", help="scenario of --compare and --train")
    p.add_argument(
        "--variants",
        default="old-default,0",
        help="score models besides the calibrated default: score_error values, old-default (10), "
        "none (no score)",
    )
    p.add_argument("--seeds", default="0", help="training seeds of --compare and --train, comma-separated")
    p.add_argument("--compare", action="store_true", help="score the shipped agent under each score model")
    p.add_argument("--train", action="store_true", help="also retrain and score (minutes per seed)")
    p.add_argument("--out", default="runs/score-sensitivity", help="run directory of the retraining")
    p.add_argument("--json", default=None, help="also write the numbers here")
    ns = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    variants: list[float | str | None] = [None]
    variants += [v if v in (NO_SCORE, OLD) else float(v) for v in ns.variants.split(",") if v]
    result: dict[str, Any] = {"calibration": calibration(variants)}
    print(
        "| detections | Spearman(score, rel. error) within depth bins | AUC(−score, worst 10 %) |\n"
        "|---|---:|---:|"
    )
    for r in result["calibration"]:
        print(f"| {r['windows']} | {r['spearman']:.3f} | {r['auc_worst10']:.3f} |")
    seeds = [int(s) for s in ns.seeds.split(",")]
    if ns.compare:
        result["compare"] = compare_shipped(ns.scenario, variants, seeds)
        print(
            f"\n{ns.scenario} subval, detected frames, shipped hybrid-rts-noise (seeds {seeds}) "
            "vs rts-robust-tuned,"
        )
        print("track-bootstrap 95 % intervals (1000 resamples, seed 0)")
        print(
            "| score_error | rts-robust-tuned ARED % | hybrid-rts-noise ARED % | Δ ARED [95 % CI] |\n"
            "|---|---:|---:|---:|"
        )
        for r in result["compare"]:
            cell = [
                f"{v[0]:.3f} [{v[1]:.3f}, {v[2]:.3f}]"
                for v in (r["rts_robust_tuned_ared"], r["hybrid_rts_noise_ared"])
            ]
            d = r["delta_ared"]
            print(f"| {r['score_error']} | {cell[0]} | {cell[1]} | {d[0]:+.3f} [{d[1]:+.3f}, {d[2]:+.3f}] |")
    if ns.train:
        result["retrain"] = retrain(ns.scenario, variants, seeds, Path(ns.out))
        print(f"\n{ns.scenario} subval, detected frames, hybrid-rts-noise trained with each score model")
        print("| score_error | ARED % | Mederr ° | Acc(π/6) % |\n|---:|---:|---:|---:|")
        for r in result["retrain"]:
            std = f" ± {r['ared_pct_std']:.3f}" if len(r["seeds"]) > 1 else ""
            cells = f"{r['ared_pct']:.3f}{std} | {r['mederr_deg']:.3f} | {r['acc_pi6_pct']:.2f}"
            print(f"| {r['score_error']} | {cells} |")
    if ns.json:
        atomic_write_json(ns.json, result)


if __name__ == "__main__":
    main()
