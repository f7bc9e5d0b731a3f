r"""Training ``hybrid-rts-noise``: a per-frame error-scale network for ``rts-robust-tuned``.

The network and the agent are :mod:`agents.hybrid.noise`.

Recipe (each choice a :class:`NoiseTrainConfig` field; steps 1–3 and 6 are :mod:`train.hybrid`'s):

1. **Base.** ``rts-robust-tuned`` fitted on the scenario's subtrain windows, as the agent fits it,
   run in the world frame over every training window (its poses give depth and bearing).
2. **Fresh detector noise.** ``draws`` new measurements of the training tracks (new synthetic
   scenes too); epoch e trains on draw e mod ``draws``. Real detection files: one draw.
3. **Held-out selection.** Every fourth subtrain sequence is held out; after every epoch the
   smoother runs there with the network's scales and scores ``mean(ARED_k + min(|Δψ_k|, π/6))``
   over detected frames (the score ``hybrid-rts`` selects on); the best epoch is kept, and epoch 0
   is the base smoother itself, so the selected agent is never worse than its base there.
   (Tried: a refit of the selected epoch count on all nine sequences; subval ARED 2.502 % against
   2.488 % for the selected network, seed 0, so the held-out third stays out.)
4. **Level.** The scales' overall level shifts the balance between the measurements and the
   motion prior the base was tuned with, and the likelihood's optimum is not the ARED optimum:
   a constant ``b`` added to every ``s`` is chosen on the held-out score from
   :data:`LEVEL_GRID` and stored in the network (its ``level`` buffer; 0 for the base itself).
5. **Loss.** The negative log-likelihood of the true errors under the robust model's tail
   mixture with the predicted core scale (the equation in :mod:`agents.hybrid.noise`), on
   detected frames, normalised errors clipped at ±30.
6. **Optimiser.** AdamW, warm-up over the first epoch, cosine decay to zero, gradient norm ≤ 1.

Output: ``OUT/seedK/hybrid-rts-noise.{json,safetensors}`` (``kalpose compare --weights OUT/seedK``),
with ``ship`` also ``agents/weights/[seedK/]SCENARIO_hybrid-rts-noise``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.checkpoint import save_tensors
from agents.hybrid.agent import model_fingerprint
from agents.hybrid.noise import (
    NOISE_KIND,
    NOISE_ROLE,
    NoiseConfig,
    NoiseNet,
    noise_features,
    predict_log_scale,
    scene_of,
)
from agents.inputs import check_windows
from agents.kalman.robust_agent import make_robust
from agents.kalman.robust_model import RobustModel, estimate_robust
from kalpose_env.metrics import relative_translation_error, yaw_error
from kalpose_env.scenarios import SCENARIOS
from kalpose_env.serial import config_to_dict
from kalpose_env.windows import WindowsDataset, scenario_windows
from train.hybrid import (
    VAL_DETECTOR_SEED,
    YAW_CLIP,
    HybridTrainConfig,
    base_poses,
    draw_options,
    ship,
    warmup_cosine,
)
from train.hybrid import split_sequences as hybrid_split

log = logging.getLogger(__name__)
#: Normalised errors beyond this are clipped in the loss (a wrong association, not a scale).
R_CLIP = 30.0
#: Candidate levels b of the log scales (step 4 of the recipe): −0.3 … +0.6 (a scale ×0.74 … ×1.82).
LEVEL_GRID: tuple[float, ...] = tuple(round(0.05 * k, 2) for k in range(-6, 13))


@dataclass(frozen=True)
class NoiseTrainConfig:
    """Everything one training of ``hybrid-rts-noise`` depends on (module docstring)."""

    scenario: str = "kitti-mono"
    train_seed: int = 0
    draws: int = 8
    epochs: int = 16
    batch_size: int = 256
    lr: float = 2e-3
    weight_decay: float = 1e-4
    hidden: int = 64
    layers: int = 2
    detections: str | None = None
    fresh_scenes: bool = True
    #: feed the detector's confidence to the network (:class:`~agents.hybrid.noise.NoiseConfig`)
    score: bool = True
    #: windows option ``score_model`` of every window set the training reads (simulated mono
    #: detector only; None: its default score, the one its result files carry)
    score_model: dict[str, float] | None = None

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS or SCENARIOS[self.scenario].source == "linear-gaussian":
            raise ValueError(
                f"hybrid-rts-noise trains on a KITTI or synthetic scenario, not {self.scenario!r}"
            )
        for name in ("draws", "epochs", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (self.lr > 0 and self.weight_decay >= 0):
            raise ValueError("lr must be > 0 and weight_decay >= 0")

    def as_hybrid(self) -> HybridTrainConfig:
        """The :class:`~train.hybrid.HybridTrainConfig` whose noise draws this training shares."""
        return HybridTrainConfig(
            scenario=self.scenario,
            train_seed=self.train_seed,
            draws=self.draws,
            detections=self.detections,
            fresh_scenes=self.fresh_scenes,
        )


@dataclass
class NoiseData:
    """One dataset prepared for training: features, normalised true errors, mask, the windows."""

    feats: torch.Tensor
    r: torch.Tensor
    detected: torch.Tensor
    ds: WindowsDataset
    base: np.ndarray


def normalised_errors(model: RobustModel, ds: WindowsDataset) -> np.ndarray:
    """(N, T, 3) true x, y, z errors over the fitted stds at the true depth, z's bias removed."""
    z, valid = check_windows(ds.meas, ds.detected)
    gt = np.asarray(ds.gt, dtype=np.float64)
    d = np.clip(gt[..., 2], 1.0, None)
    e = z[..., :3] - gt[..., :3]
    if model.switches.bias:
        e[..., 2] = z[..., 2] / (1.0 + model.bias_at(d)) - gt[..., 2]
    r = e / model.sigma_at(d)[..., :3]
    return np.clip(np.where(valid[..., None], r, 0.0), -R_CLIP, R_CLIP)


def prepare(
    model: RobustModel, base_agent: Any, ds: WindowsDataset, config: NoiseConfig | None = None
) -> NoiseData:
    """The features (for a network of ``config``), true errors and mask of ``ds``."""
    base = base_poses(base_agent, ds)
    cover, trunc = scene_of(ds)
    _, valid = check_windows(ds.meas, ds.detected)
    feats = noise_features(valid, base, cover, trunc, ds.score, config)
    r = normalised_errors(model, ds).astype(np.float32)
    return NoiseData(torch.from_numpy(feats), torch.from_numpy(r), torch.from_numpy(valid), ds, base)


def mixture_nll(s: torch.Tensor, r: torch.Tensor, model: RobustModel) -> torch.Tensor:
    """(N, T) −log p of normalised errors r (N, T, 3) with core scale e^s under the model's tail."""
    q = (r**2).sum(-1)
    core = -0.5 * q * torch.exp(-2.0 * s) - 3.0 * s
    tail = model.tail if model.switches.heavy_tail else None
    if tail is None or not 0.0 < tail.prob < 1.0:
        return -core
    c = float(tail.scale)
    lt = math.log(tail.prob) - 0.5 * q * torch.exp(-2.0 * s) / c**2 - 3.0 * s - 3.0 * math.log(c)
    return -torch.logaddexp(math.log(1.0 - tail.prob) + core, lt)


def smoothed_score(model: RobustModel, ds: WindowsDataset, scale: np.ndarray) -> dict[str, float]:
    """Smooth ``ds`` with per-frame std multipliers ``scale`` (N, T) in the world frame; on detected
    frames: the selection score ``mean(ARED_k + min(|Δψ_k|, π/6))``, ARED % and Mederr °."""
    est = estimate_robust(model, ds.meas, ds.detected, T_world_cam=ds.T_world_cam, scale=scale)
    m = np.asarray(ds.detected, dtype=bool)
    rel = relative_translation_error(est, ds.gt)
    yaw = yaw_error(est, ds.gt)
    return {
        "score": float((rel + np.minimum(yaw, YAW_CLIP))[m].mean()),
        "ared_pct": 100.0 * float(rel[m].mean()),
        "mederr_deg": math.degrees(float(np.median(yaw[m]))),
    }


def held_out_score(net: NoiseNet, model: RobustModel, v: NoiseData) -> dict[str, float]:
    """:func:`smoothed_score` of the held-out windows with the network's scales, and their mean log."""
    s = predict_log_scale(net, v.feats.numpy())
    m = np.asarray(v.ds.detected, dtype=bool)
    return {**smoothed_score(model, v.ds, np.exp(s)), "mean_log_scale": float(s[m].mean())}


def scan_levels(score_at: Callable[[float], dict[str, float]]) -> tuple[float, list[dict[str, float]]]:
    """``(best level, rows by level)`` over :data:`LEVEL_GRID`: ``score_at(b)["score"]``, lowest
    wins (ties: the smallest |b|)."""
    rows = [{"level": b, **score_at(b)} for b in sorted(LEVEL_GRID, key=abs)]
    best = min(rows, key=lambda r: r["score"])
    return float(best["level"]), sorted(rows, key=lambda r: r["level"])


@dataclass
class RunResult:
    """One pass of the epoch loop: the net (its best epoch loaded), the history, the frames seen."""

    net: NoiseNet
    history: list[dict[str, float]]
    best_epoch: int
    frames: int


def net_config(cfg: NoiseTrainConfig, train: WindowsDataset) -> NoiseConfig:
    """The network of ``cfg``; with the score, standardised by its mean and std over the detected
    frames of ``train`` (the subtrain windows the base is fitted on)."""
    if not cfg.score:
        return NoiseConfig(hidden=cfg.hidden, layers=cfg.layers)
    sc = np.asarray(train.score, dtype=np.float64)[np.asarray(train.detected, dtype=bool)]
    std = float(sc.std()) if sc.size else 0.0
    if not std > 0:
        raise ValueError(
            f"{cfg.scenario}: every detection has the same score ({sc[:1]}): nothing to learn from it; "
            "train without the score (--no-score)"
        )
    return NoiseConfig(cfg.hidden, cfg.layers, score=True, score_mean=float(sc.mean()), score_std=std)


def run_epochs(
    cfg: NoiseTrainConfig, model: RobustModel, data: list[NoiseData], val: NoiseData, ncfg: NoiseConfig
) -> RunResult:
    """Train a fresh network of ``ncfg`` on ``data`` (epoch e on draw e mod len) for ``cfg.epochs``
    epochs, score every epoch on ``val`` and keep the best (epoch 0: the base smoother)."""
    torch.manual_seed(cfg.train_seed)
    rng = np.random.default_rng(cfg.train_seed)
    draws = len(data)
    net = NoiseNet(ncfg)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    epoch_steps = [math.ceil(len(data[e % draws].feats) / cfg.batch_size) for e in range(cfg.epochs)]
    warm, total_steps = epoch_steps[0], sum(epoch_steps)
    start = held_out_score(net, model, val)
    history: list[dict[str, float]] = [{"epoch": 0, **start}]
    best = (start["score"], 0, {k: v.clone() for k, v in net.state_dict().items()})
    log.info("  epoch 0 (the base smoother): %s", _fmt(start))
    step = frames = 0
    for epoch in range(1, cfg.epochs + 1):
        b = data[(epoch - 1) % draws]
        order = torch.from_numpy(rng.permutation(len(b.feats)))
        net.train()
        for lo in range(0, len(order), cfg.batch_size):
            idx = order[lo : lo + cfg.batch_size]
            for g in opt.param_groups:
                g["lr"] = warmup_cosine(cfg.lr, step, warm, total_steps)
            m = b.detected[idx].float()
            loss = (mixture_nll(net(b.feats[idx]), b.r[idx], model) * m).sum() / m.sum().clamp_min(1.0)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            step += 1
            frames += int(idx.numel() * b.feats.shape[1])
        ev = held_out_score(net, model, val)
        history.append({"epoch": epoch, **ev})
        if ev["score"] < best[0]:
            best = (ev["score"], epoch, {k: v.clone() for k, v in net.state_dict().items()})
        log.info("  epoch %d: %s", epoch, _fmt(ev))
    net.load_state_dict(best[2])
    return RunResult(net.eval(), history, best[1], frames)


def make_draws(
    cfg: NoiseTrainConfig,
    model: RobustModel,
    base: Any,
    sequences: list[int],
    extra: dict[str, Any],
    ncfg: NoiseConfig | None = None,
) -> list[NoiseData]:
    """The training draws of ``sequences`` (one for real detection files)."""
    hcfg = cfg.as_hybrid()
    draws = 1 if hcfg.real_detections else cfg.draws
    data = []
    for d in range(draws):
        opts = draw_options(hcfg, d, extra)
        if "score_model" in extra:
            opts["score_model"] = extra["score_model"]
        ds = scenario_windows(cfg.scenario, "subtrain", sequences=sequences, **opts)
        data.append(prepare(model, base, ds, ncfg))
        log.info("  draw %d/%d of sequences %s: %d windows", d + 1, draws, sequences, ds.n_windows)
    return data


def select_level(net: NoiseNet, model: RobustModel, val: NoiseData) -> tuple[float, list[dict[str, float]]]:
    """Step 4: :func:`scan_levels` of the network's held-out score; the best level is left in ``net``."""

    def at(b: float) -> dict[str, float]:
        with torch.no_grad():
            net.level.fill_(b)
        return held_out_score(net, model, val)

    level, rows = scan_levels(at)
    with torch.no_grad():
        net.level.fill_(level)
    return level, rows


def train_noise(cfg: NoiseTrainConfig, out: Path) -> Path:
    """Train one seed; returns the checkpoint path ``out/hybrid-rts-noise.json`` (best epoch, best level).

    A selected epoch 0 (no epoch beat the base smoother) ships the untrained network — the base
    itself — with level 0."""
    t0 = time.perf_counter()
    sc = cfg.scenario
    extra: dict[str, Any] = {"detections": cfg.detections} if cfg.detections else {}
    score_opts: dict[str, Any] = {"score_model": dict(cfg.score_model)} if cfg.score_model else {}
    extra.update(score_opts)
    train_seqs, val_seqs = hybrid_split(sc)
    fit_on = scenario_windows(sc, "subtrain", **extra)
    base = make_robust(smoother=True, scenario=sc, train=fit_on)
    model = base.world_model
    fp = model_fingerprint(model)
    ncfg = net_config(cfg, fit_on)
    fit_s = time.perf_counter() - t0
    data = make_draws(cfg, model, base, train_seqs, extra, ncfg)
    vopts = (
        dict(extra) if cfg.as_hybrid().real_detections else {"detector_seed": VAL_DETECTOR_SEED, **score_opts}
    )
    val = prepare(model, base, scenario_windows(sc, "subtrain", sequences=val_seqs, **vopts), ncfg)
    data_s = time.perf_counter() - t0 - fit_s
    sel = run_epochs(cfg, model, data, val, ncfg)
    net, frames, history, best_epoch = sel.net, sel.frames, sel.history, sel.best_epoch
    windows, draws = len(data[0].feats), len(data)
    level, levels = (0.0, []) if best_epoch == 0 else select_level(net, model, val)
    log.info("  level %+.2f: %s", level, _fmt(min(levels, key=lambda r: r["score"])) if levels else "base")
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
            "best_epoch": best_epoch,
            "level": level,
            "levels": levels,
            "history": history,
            "cost": {
                "wall_s": round(wall, 1),
                "base_fit_s": round(fit_s, 1),
                "draws_s": round(data_s, 1),
                "frames": frames,
                "windows": windows,
                "draws": draws,
                "epochs": cfg.epochs,
            },
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    path = save_tensors(out / NOISE_ROLE, dict(net.state_dict()), NOISE_KIND, meta)
    log.info(
        "%s seed %d: best epoch %d of %d, %s; %.0f s; wrote %s",
        sc,
        cfg.train_seed,
        best_epoch,
        cfg.epochs,
        _fmt(history[best_epoch]),
        wall,
        path,
    )
    return path


def _fmt(ev: dict[str, float]) -> str:
    return (
        f"score {ev['score']:.5f}, ARED {ev['ared_pct']:.3f} %, Mederr {ev['mederr_deg']:.3f}°, "
        f"mean s {ev['mean_log_scale']:+.3f}"
    )


def train_seeds(cfg: NoiseTrainConfig, seeds: list[int], out: Path, do_ship: bool = False) -> list[Path]:
    """Train every seed of ``seeds`` into ``out/seedK/`` (and ship each if asked)."""
    paths = []
    for s in seeds:
        p = train_noise(replace(cfg, train_seed=s), out / f"seed{s}")
        if do_ship:
            log.info("shipped %s", ship(p, cfg.scenario, s, role=NOISE_ROLE))
        paths.append(p)
    return paths
