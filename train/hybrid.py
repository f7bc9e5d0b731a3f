r"""Training ``hybrid-rts``: a correction of ``rts-robust-tuned`` learned on fresh detector noise.

Recipe (each choice is a :class:`HybridTrainConfig` field):

1. **Base.** ``rts-robust-tuned`` is fitted on the scenario's subtrain windows (seed 0), exactly as
   the agent fits it when loaded, and run in the world frame over every training window.
2. **Fresh detector noise.** A simulated detector measures the training tracks afresh ``draws``
   times (``detector_seed`` = 10000 + 100·train_seed + d; a synthetic source also draws new
   scenes with that seed unless ``fresh_scenes`` is off); epoch e trains on draw e mod ``draws``,
   so a network cannot memorise one noise realisation (the over-fitting the review of the paper
   recipe measured). A file-detector scenario (real detections) has one draw.
3. **Held-out model selection.** Every fourth subtrain sequence (sorted) is held out of training;
   its windows, measured once with a fixed detector seed, give after every epoch the selection
   score: the training loss on detected frames, averaged over all of them (a mean over thousands
   of frames, not a noisy mini-batch). The best epoch's weights are kept.
4. **Loss** per frame, weight 1 on detected frames and ``missed_weight`` on missed ones::

       ℓ_k = ||t̂_k − t_k|| / ||t_k||  +  λ_ψ min(|wrap(ψ̂_k − ψ_k)|, π/6)

   the ARED term itself and a wrapped-L1 yaw term (``1 − cos`` is flat near 0 and leaves a few
   degrees unpaid), truncated at the Acc(π/6) threshold: a heading the base got wrong by more (a
   flip) gives no gradient, since no small correction fixes it.
5. **Optimiser.** AdamW, learning rate warmed up over the first epoch and decayed on a cosine to
   zero, gradient norm clipped at 1.

Output: ``OUT/seedK/hybrid-rts.{json,safetensors}`` per training seed K (``kalpose compare
--weights OUT/seedK``), or with ``ship`` also ``agents/weights/[seedK/]SCENARIO_hybrid-rts``.
"""

from __future__ import annotations

import logging
import math
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.checkpoint import checkpoint_paths, save_tensors
from agents.deepkalpose.shipped import seed_dir
from agents.hybrid.agent import HYBRID_KIND, HYBRID_ROLE, model_fingerprint
from agents.hybrid.network import HybridConfig, HybridNet, base_depth, correction_scales, hybrid_features
from agents.inputs import check_windows
from agents.kalman.robust_agent import RobustAgent, make_robust
from kalpose_env.scenarios import SCENARIOS, scenario_sequences
from kalpose_env.serial import config_to_dict
from kalpose_env.windows import WindowsDataset, scenario_windows

log = logging.getLogger(__name__)

#: Yaw error (rad) beyond which the loss is constant (π/6: the Acc(π/6) threshold).
YAW_CLIP = math.pi / 6
#: The fixed detector seed of the held-out selection windows (the same for every training seed).
VAL_DETECTOR_SEED = 99_999


@dataclass(frozen=True)
class HybridTrainConfig:
    """Everything one training of ``hybrid-rts`` depends on (module docstring)."""

    scenario: str = "kitti-mono"
    train_seed: int = 0
    draws: int = 8
    epochs: int = 32
    batch_size: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-4
    yaw_weight: float = 1.0
    missed_weight: float = 0.25
    hidden: int = 64
    layers: int = 2
    detections: str | None = None
    fresh_scenes: bool = True

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS or SCENARIOS[self.scenario].source == "linear-gaussian":
            raise ValueError(f"hybrid-rts trains on a KITTI or synthetic scenario, not {self.scenario!r}")
        for name in ("draws", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (self.lr > 0 and self.weight_decay >= 0 and self.yaw_weight >= 0 and self.missed_weight >= 0):
            raise ValueError("lr must be > 0 and weight_decay, yaw_weight, missed_weight >= 0")

    @property
    def real_detections(self) -> bool:
        return SCENARIOS[self.scenario].detector == "file"


@dataclass
class Batch:
    """One dataset's tensors: features, base poses, ground truth, depth and loss weights."""

    feats: torch.Tensor
    base: torch.Tensor
    gt: torch.Tensor
    depth: torch.Tensor
    weight: torch.Tensor
    detected: torch.Tensor

    def __len__(self) -> int:
        return int(self.feats.shape[0])

    def take(self, idx: torch.Tensor) -> Batch:
        return Batch(*(getattr(self, f)[idx] for f in ("feats", "base", "gt", "depth", "weight", "detected")))


def split_sequences(scenario: str) -> tuple[list[int], list[int]]:
    """(training, held-out selection) sequences: every fourth subtrain sequence is held out."""
    seqs = sorted(scenario_sequences(scenario, "subtrain") or [])
    if len(seqs) < 2:
        raise ValueError(f"scenario {scenario!r} has {len(seqs)} subtrain sequences; hybrid-rts needs 2+")
    val = seqs[::4]
    return [s for s in seqs if s not in val], val


def draw_options(cfg: HybridTrainConfig, d: int, extra: dict[str, Any]) -> dict[str, Any]:
    """Windows options of training draw ``d``: real detections as they are; a simulated detector
    measures afresh (``detector_seed``), and a synthetic source also draws new scenes (``seed``)."""
    if cfg.real_detections:
        return dict(extra)
    k = 10_000 + 100 * cfg.train_seed + d
    if SCENARIOS[cfg.scenario].source == "synthetic" and cfg.fresh_scenes:
        return {"seed": k}
    return {"detector_seed": k}


def base_poses(base: RobustAgent, ds: WindowsDataset) -> np.ndarray:
    """The base smoother's camera-frame poses, smoothed in the world frame as the agent does."""
    z, valid = check_windows(ds.meas, ds.detected)
    return np.asarray(base.estimate_world_frame(z, valid, ds.T_world_cam), dtype=np.float64)


def make_batch(ds: WindowsDataset, base: np.ndarray, missed_weight: float) -> Batch:
    z, valid = check_windows(ds.meas, ds.detected)
    feats = hybrid_features(z, valid, base, ds.T_world_cam)
    weight = np.where(valid, 1.0, missed_weight)
    return Batch(
        torch.from_numpy(feats),
        torch.from_numpy(base.astype(np.float32)),
        torch.from_numpy(np.asarray(ds.gt, dtype=np.float32)),
        torch.from_numpy(base_depth(base).astype(np.float32)),
        torch.from_numpy(weight.astype(np.float32)),
        torch.from_numpy(valid),
    )


def frame_losses(
    net: HybridNet, b: Batch, yaw_weight: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-frame (N, T): total loss, relative translation error, absolute wrapped yaw error."""
    pred = b.base + correction_scales(net.config, b.depth) * net(b.feats)
    rel = torch.linalg.vector_norm(pred[..., :3] - b.gt[..., :3], dim=-1) / torch.linalg.vector_norm(
        b.gt[..., :3], dim=-1
    ).clamp_min(1e-3)
    d = pred[..., 3] - b.gt[..., 3]
    yaw = torch.atan2(torch.sin(d), torch.cos(d)).abs()
    # truncated beyond YAW_CLIP: a heading off by more (a flip the base kept) pays a constant and
    # gives no gradient, so the few frames no small correction can fix do not steer the network
    return rel + yaw_weight * yaw.clamp_max(YAW_CLIP), rel, yaw


def evaluate(net: HybridNet, b: Batch, yaw_weight: float) -> dict[str, float]:
    """Selection score and metrics on detected frames of ``b`` (mean loss, ARED %, Mederr °)."""
    net.eval()
    with torch.no_grad():
        losses, rels, yaws = [], [], []
        for lo in range(0, len(b), 2048):
            part = b.take(torch.arange(lo, min(lo + 2048, len(b))))
            loss, rel, yaw = frame_losses(net, part, yaw_weight)
            m = part.detected
            losses.append(loss[m])
            rels.append(rel[m])
            yaws.append(yaw[m])
    net.train()
    loss_all, rel_all, yaw_all = torch.cat(losses), torch.cat(rels), torch.cat(yaws)
    return {
        "score": float(loss_all.mean()),
        "ared_pct": 100.0 * float(rel_all.mean()),
        "mederr_deg": math.degrees(float(yaw_all.median())),
    }


def warmup_cosine(peak: float, step: int, warm: int, total: int) -> float:
    """Linear warm-up to ``peak`` over ``warm`` steps, then a cosine from ``peak`` to 0 at step ``total``."""
    if step < warm:
        return peak * (step + 1) / warm
    return 0.5 * peak * (1.0 + math.cos(math.pi * min(step - warm, total - warm) / max(total - warm, 1)))


def _lr_at(cfg: HybridTrainConfig, step: int, warm: int, total: int) -> float:
    """:func:`warmup_cosine` at the recipe's peak learning rate."""
    return warmup_cosine(cfg.lr, step, warm, total)


def train_hybrid(cfg: HybridTrainConfig, out: Path) -> Path:
    """Train one seed; returns the checkpoint path ``out/hybrid-rts.json`` (best epoch)."""
    t0 = time.perf_counter()
    torch.manual_seed(cfg.train_seed)
    rng = np.random.default_rng(cfg.train_seed)
    sc = cfg.scenario
    extra: dict[str, Any] = {"detections": cfg.detections} if cfg.detections else {}
    train_seqs, val_seqs = split_sequences(sc)
    base = make_robust(smoother=True, scenario=sc, train=scenario_windows(sc, "subtrain", **extra))
    fp = model_fingerprint(base.world_model)  # fits on subtrain seed 0, as the agent will
    fit_s = time.perf_counter() - t0
    log.info(
        "%s: base rts-robust-tuned fitted in %.0f s; train %s, select on %s", sc, fit_s, train_seqs, val_seqs
    )

    draws = 1 if cfg.real_detections else cfg.draws
    data: list[Batch] = []
    for d in range(draws):
        opts = draw_options(cfg, d, extra)
        ds = scenario_windows(sc, "subtrain", sequences=train_seqs, **opts)
        data.append(make_batch(ds, base_poses(base, ds), cfg.missed_weight))
        log.info("  draw %d/%d: %d windows", d + 1, draws, ds.n_windows)
    vopts = dict(extra) if cfg.real_detections else {"detector_seed": VAL_DETECTOR_SEED}
    vds = scenario_windows(sc, "subtrain", sequences=val_seqs, **vopts)
    val = make_batch(vds, base_poses(base, vds), cfg.missed_weight)
    data_s = time.perf_counter() - t0 - fit_s

    net = HybridNet(HybridConfig(hidden=cfg.hidden, layers=cfg.layers))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    epoch_steps = [math.ceil(len(data[e % draws]) / cfg.batch_size) for e in range(cfg.epochs)]
    warm, total_steps = epoch_steps[0], sum(epoch_steps)
    start = evaluate(net, val, cfg.yaw_weight)
    history: list[dict[str, float]] = [{"epoch": 0, **start}]
    best = (start["score"], 0, {k: v.clone() for k, v in net.state_dict().items()})
    log.info("  epoch 0 (the base smoother): %s", _fmt(start))
    step = 0
    frames = 0
    for epoch in range(1, cfg.epochs + 1):
        b = data[(epoch - 1) % draws]
        order = torch.from_numpy(rng.permutation(len(b)))
        for lo in range(0, len(b), cfg.batch_size):
            part = b.take(order[lo : lo + cfg.batch_size])
            for g in opt.param_groups:
                g["lr"] = _lr_at(cfg, step, warm, total_steps)
            loss, _, _ = frame_losses(net, part, cfg.yaw_weight)
            total = (loss * part.weight).sum() / part.weight.sum()
            opt.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            step += 1
            frames += int(part.feats.shape[0] * part.feats.shape[1])
        ev = evaluate(net, val, cfg.yaw_weight)
        history.append({"epoch": epoch, **ev})
        if ev["score"] < best[0]:
            best = (ev["score"], epoch, {k: v.clone() for k, v in net.state_dict().items()})
        log.info("  epoch %d: %s", epoch, _fmt(ev))
    net.load_state_dict(best[2])
    wall = time.perf_counter() - t0
    meta = {
        "scenario": sc,
        "detections": cfg.detections,
        "train_seed": cfg.train_seed,
        "config": net.config.to_dict(),
        "base": {"agent": "rts-robust-tuned", "frame": "world", "fingerprint_world": fp},
        "training": {
            "recipe": config_to_dict(cfg),
            "train_sequences": train_seqs,
            "select_sequences": val_seqs,
            "best_epoch": best[1],
            "history": history,
            "cost": {
                "wall_s": round(wall, 1),
                "base_fit_s": round(fit_s, 1),
                "draws_s": round(data_s, 1),
                "frames": frames,
                "windows": len(data[0]),
                "draws": draws,
                "epochs": cfg.epochs,
            },
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    path = save_tensors(out / HYBRID_ROLE, dict(net.state_dict()), HYBRID_KIND, meta)
    log.info(
        "%s seed %d: best epoch %d of %d, %s; %.0f s; wrote %s",
        sc,
        cfg.train_seed,
        best[1],
        cfg.epochs,
        _fmt(history[best[1]]),
        wall,
        path,
    )
    return path


def _fmt(ev: dict[str, float]) -> str:
    return f"score {ev['score']:.5f}, ARED {ev['ared_pct']:.3f} %, Mederr {ev['mederr_deg']:.3f}°"


def ship(path: Path, scenario: str, train_seed: int, role: str = HYBRID_ROLE) -> Path:
    """Copy a trained checkpoint (and its ``ROLE.log.csv`` curve, if written) to
    ``agents/weights/[seedK/]SCENARIO_ROLE.*``, each file atomically."""
    dest_dir = seed_dir(train_seed)
    dest_dir.mkdir(parents=True, exist_ok=True)
    dest = dest_dir / f"{scenario}_{role}"
    pairs = list(zip(checkpoint_paths(path), checkpoint_paths(dest), strict=True))
    curve = Path(path).with_name(f"{role}.log.csv")
    if curve.is_file():
        pairs.append((curve, dest_dir / f"{scenario}_{role}.log.csv"))
    for src, dst in pairs:
        tmp = dst.with_name(dst.name + ".tmp")
        shutil.copyfile(src, tmp)
        tmp.replace(dst)
    return dest


def train_seeds(cfg: HybridTrainConfig, seeds: list[int], out: Path, do_ship: bool = False) -> list[Path]:
    """Train every seed of ``seeds`` into ``out/seedK/`` (and ship each if asked)."""
    paths = []
    for s in seeds:
        p = train_hybrid(replace(cfg, train_seed=s), out / f"seed{s}")
        if do_ship:
            log.info("shipped %s", ship(p, cfg.scenario, s))
        paths.append(p)
    return paths
