"""How much of ``hybrid-rts-noise``'s gain rests on the simulated detector's score model? (issue #11)

``hybrid-rts-noise`` reads the detector's confidence (``ds.score``). The simulated mono detector's
score is an assumption (:mod:`kalpose_env.simulated_detections`): its logit falls by
``score_error`` = 10 per unit of relative position error, so it tells the network part of the
frame's own error. This script measures that assumption against a real detector and retrains the
agent with weaker score models:

1. **Calibration.** The Spearman correlation of the score with the relative position error
   ``‖t̂ − t‖ / ‖t‖`` of the detected frames, within 10 m depth bins (depth lowers both, so the
   pooled correlation would mostly measure depth), averaged over the bins; and with the KITTI
   occlusion level. Rows: the real PointRCNN detections (``kitti-pointrcnn``, a LiDAR detector:
   the one real detector with scores we have) and the mono scenarios at each score model.
2. **Retraining** (``--train``). For each score model of ``--variants`` (``score_error`` values,
   or ``none``: the network without the score feature, ``--no-score``; the default model is the
   shipped agent's), ``hybrid-rts-noise`` is trained as shipped
   (:func:`train.hybrid_noise.train_noise`, every window set with that score model) for
   ``--seeds`` and scored on subval windows with the same score model (detected frames, world
   frame): ARED % / Mederr ° / Acc(π/6) %.

Prints Markdown tables::

    .venv/bin/python benchmarks/score_sensitivity.py [--train] [--scenario synthetic-mono]
        [--variants 0,5] [--seeds 0] [--out runs/score-sensitivity] [--json F]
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
from scipy.stats import spearmanr

from agents import make_agent
from kalpose_env.atomic import atomic_write_json
from kalpose_env.metrics import summarize
from kalpose_env.serial import config_to_dict
from kalpose_env.windows import WindowsDataset, scenario_windows
from train.hybrid_noise import NoiseTrainConfig, train_noise

KEYS = ("ared_pct", "mederr_deg", "acc_pi6_pct")
DEPTH_BINS = (10.0, 20.0, 30.0, 40.0)


def score_correlations(ds: WindowsDataset) -> dict[str, float]:
    """Spearman ρ of the score with the relative position error (mean over depth bins of at least
    100 detections) and with the occlusion level, over the detected frames."""
    m = np.asarray(ds.detected, dtype=bool)
    gt, z = np.asarray(ds.gt)[m], np.asarray(ds.meas)[m]
    rel = np.linalg.norm(z[:, :3] - gt[:, :3], axis=1) / np.maximum(np.linalg.norm(gt[:, :3], axis=1), 1e-6)
    s = np.asarray(ds.score, dtype=np.float64)[m]
    bins = np.digitize(gt[:, 2], DEPTH_BINS)
    rho = [
        float(spearmanr(s[bins == b], rel[bins == b])[0]) for b in np.unique(bins) if (bins == b).sum() >= 100
    ]
    return {
        "rho_error_within_depth": float(np.mean(rho)),
        "rho_occlusion": float(spearmanr(s, np.asarray(ds.occlusion)[m])[0]),
    }


#: ``--variants`` entry for the network without the score feature.
NO_SCORE = "none"


def score_model(error: float | str | None) -> dict[str, float] | None:
    return None if error is None or error == NO_SCORE else {"score_error": float(error)}


def label(error: float | str | None) -> str:
    return "10 (default)" if error is None else error if isinstance(error, str) else f"{error:g}"


def calibration(variants: list[float | str | None]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = [
        {"windows": "kitti-pointrcnn (real PointRCNN, subtrain)"}
        | score_correlations(scenario_windows("kitti-pointrcnn", "subtrain"))
    ]
    for sc in ("kitti-mono", "synthetic-mono"):
        for e in variants:
            if e == NO_SCORE:
                continue
            ds = scenario_windows(sc, "subtrain", score_model=score_model(e))
            rows.append({"windows": f"{sc}, score_error {label(e)}"} | score_correlations(ds))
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
            if e is None:  # the shipped agent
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
    p.add_argument("--scenario", default="synthetic-mono", help="scenario of the retraining")
    p.add_argument(
        "--variants", default="0,5", help="score_error values besides the default 10, or none (no score)"
    )
    p.add_argument("--seeds", default="0", help="training seeds of the retraining, comma-separated")
    p.add_argument("--train", action="store_true", help="also retrain and score (minutes per seed)")
    p.add_argument("--out", default="runs/score-sensitivity", help="run directory of the retraining")
    p.add_argument("--json", default=None, help="also write the numbers here")
    ns = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    variants: list[float | str | None] = [None]
    variants += [v if v == NO_SCORE else float(v) for v in ns.variants.split(",") if v]
    result: dict[str, Any] = {"calibration": calibration(variants)}
    print("| windows | ρ(score, rel. error) within depth bins | ρ(score, occlusion) |\n|---|---:|---:|")
    for r in result["calibration"]:
        print(f"| {r['windows']} | {r['rho_error_within_depth']:.3f} | {r['rho_occlusion']:.3f} |")
    if ns.train:
        seeds = [int(s) for s in ns.seeds.split(",")]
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
