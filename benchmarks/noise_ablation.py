"""What does ``hybrid-rts-noise`` learn beyond a better overall noise level? (issue #11)

``hybrid-rts-noise`` scales ``rts-robust-tuned``'s error stds per frame by ``e^{s_k}``, with
``s_k`` = network output + a level ``b`` chosen on the held-out selection sequences. A constant
scale alone already moves the base (its stds are fitted low), so this script separates the two on
the scenario's subval windows, detected frames, every row smoothed in the world frame:

* ``rts-robust-tuned`` — the base (s = 0);
* ``level only`` — the base with one constant scale ``e^b``, ``b`` chosen from
  :data:`train.hybrid_noise.LEVEL_GRID` on the same held-out sequences and score the training uses
  (model-based: nothing learned but one number);
* ``hybrid-rts-noise`` — the shipped networks, mean ± std over their training seeds;
* ``true occlusion scale`` (the mono scenarios' bound on what occlusion can give) — the base told
  each frame's true occlusion × truncation multiplier of the simulated detector, normalised to a
  geometric mean of 1 over the detected frames, with the same level choice.

Prints a Markdown table (ARED % / Mederr ° / Acc(π/6) %) and logs the scene cover's mean per
occlusion level and its correlation with the level (the numbers the README quotes)::

    .venv/bin/python benchmarks/noise_ablation.py [--scenarios kitti-mono,synthetic-mono] [--json F]
"""

from __future__ import annotations

import argparse
import logging
import time
from typing import Any

import numpy as np
import torch

from agents import make_agent
from agents.hybrid.noise import NoiseNet
from agents.kalman.robust_agent import make_robust
from agents.kalman.robust_model import RobustModel, estimate_robust
from kalpose_env.atomic import atomic_write_json
from kalpose_env.hidden_states import hidden_windows
from kalpose_env.metrics import summarize
from kalpose_env.scene_context import window_cover
from kalpose_env.windows import WindowsDataset, scenario_windows
from train.hybrid import VAL_DETECTOR_SEED, split_sequences
from train.hybrid_noise import NoiseData, prepare, scan_levels, select_level, smoothed_score

KEYS = ("ared_pct", "mederr_deg", "acc_pi6_pct")


def scores(est: np.ndarray, ds: WindowsDataset) -> dict[str, float]:
    d = summarize(est, np.asarray(ds.gt), np.asarray(ds.detected, dtype=bool))
    return {k: float(d[k]) for k in KEYS}


def occlusion_scale(ds: WindowsDataset) -> np.ndarray:
    """(N, T) the simulated detector's occlusion × truncation multiplier, geometric mean 1 (detected)."""
    hid = hidden_windows(ds)
    k = hid.error_scale / np.where(hid.tail, hid.detector.tail_scale, 1.0)
    m = np.asarray(ds.detected, dtype=bool)
    return np.asarray(k / np.exp(np.log(k[m]).mean()), dtype=np.float64)


def best_level_for(scale: np.ndarray, model: RobustModel, val: WindowsDataset) -> float:
    """The level of the training's grid that scores best on ``val`` for fixed per-frame scales."""
    return scan_levels(lambda b: smoothed_score(model, val, scale * np.exp(b)))[0]


def cover_stats(ds: WindowsDataset) -> dict[str, float]:
    """The scene cover of the detected frames: its mean per occlusion level 0..2, its correlation."""
    cover = window_cover(ds)
    m = np.asarray(ds.detected, dtype=bool)
    occ, c = np.asarray(ds.occlusion)[m], cover[m]
    out = {f"cover_mean_occ{k}": float(c[occ == k].mean()) for k in (0, 1, 2)}
    out["cover_corr_occlusion"] = float(np.corrcoef(c, occ)[0, 1])
    return out


def run(scenario: str) -> dict[str, Any]:
    t0 = time.perf_counter()
    base = make_robust(smoother=True, scenario=scenario)
    model = base.world_model
    ds = scenario_windows(scenario, "subval")
    val_ds = scenario_windows(
        scenario, "subtrain", sequences=split_sequences(scenario)[1], detector_seed=VAL_DETECTOR_SEED
    )
    val: NoiseData = prepare(model, base, val_ds)
    rows: dict[str, Any] = {}
    poses = np.asarray(ds.T_world_cam)
    rows["rts-robust-tuned"] = scores(estimate_robust(model, ds.meas, ds.detected, T_world_cam=poses), ds)
    b, _ = select_level(NoiseNet(), model, val)
    one = np.full(ds.detected.shape, float(np.exp(b)))
    rows["level only"] = {
        **scores(estimate_robust(model, ds.meas, ds.detected, T_world_cam=poses, scale=one), ds),
        "level": b,
    }
    agent = make_agent("hybrid-rts-noise", scenario=scenario)
    seeds = list(getattr(agent, "train_seeds", [0]) or [0])
    per_seed = []
    for s in seeds:
        a = make_agent("hybrid-rts-noise", scenario=scenario, train_seed=s)
        per_seed.append(scores(a.estimate(ds), ds))
    rows["hybrid-rts-noise"] = (
        {k: float(np.mean([p[k] for p in per_seed])) for k in KEYS}
        | {f"{k}_std": float(np.std([p[k] for p in per_seed])) for k in KEYS}
        | {"seeds": seeds}
    )
    occ = occlusion_scale(ds)
    bo = best_level_for(occlusion_scale(val_ds), model, val_ds)
    rows["true occlusion scale"] = {
        **scores(estimate_robust(model, ds.meas, ds.detected, T_world_cam=poses, scale=occ * np.exp(bo)), ds),
        "level": bo,
    }
    for name, r in rows.items():
        logging.info("  %s: %s", name, r)
    logging.info("  scene cover of the subval detections: %s", cover_stats(ds))
    logging.info("%s: %.0f s", scenario, time.perf_counter() - t0)
    return rows


def table(results: dict[str, dict[str, Any]]) -> str:
    names = list(next(iter(results.values())).keys())
    lines = ["| scored on | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names)]
    for sc, rows in results.items():
        cells = []
        for n in names:
            r = rows[n]
            std = "" if "ared_pct_std" not in r else f" ± {r['ared_pct_std']:.3f}"
            cells.append(f"{r['ared_pct']:.3f}{std} / {r['mederr_deg']:.3f} / {r['acc_pi6_pct']:.2f}")
        lines.append(f"| {sc} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenarios", default="kitti-mono,synthetic-mono")
    p.add_argument("--json", default=None, help="also write the numbers here")
    ns = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    results = {sc: run(sc) for sc in ns.scenarios.split(",")}
    print(table(results))
    if ns.json:
        atomic_write_json(ns.json, results)


if __name__ == "__main__":
    main()
