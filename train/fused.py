r"""Training ``deepkalpose-fused``: both passes end to end on fresh detector noise, held-out selection.

Recipe (each choice is a :class:`FusedTrainConfig` field):

1. **Motion model.** F and H are known: on linear-gaussian the source's true ones
   (:func:`agents.fused.network.motion_from_model` reads Δt and the velocity axes from ``ds.model``);
   elsewhere constant velocity on all four axes with the scenario's Δt, yaw wrapped, and the depth
   context of :class:`~agents.fused.network.FusedConfig` on. Only the gains are learned.
2. **Held-out selection.** The training windows are split: linear-gaussian holds out every fifth
   track, a KITTI/synthetic scenario every fourth subtrain sequence (as :mod:`train.hybrid`).
   The held-out windows are measured once with a fixed detector seed; after every epoch the
   selection score (the training loss over all of them, not a mini-batch) is computed and the best
   epoch's weights are kept.
3. **Fresh detector noise.** Epoch e measures the training tracks afresh
   (``detector_seed`` = 10000 + 1000·train_seed + e): the same tracks, new noise, nothing to memorise.
4. **Loss** on the (N, T, 4) positions, ``w`` per axis (``axis_weights``, 1 on linear-gaussian:
   the MSE of the metric)::

       L = mean_k,a w_a (p̂^s − p)²  +  λ_f mean_k,a w_a (p̂^f − p)²

   the smoothed MSE plus ``λ_f`` (``filter_weight``) times the forward pass's own MSE: the RTS
   smoother is optimal on top of the optimal filter, so both terms share their minimum on a linear
   Gaussian model, and the second gives the forward gains a direct signal. Yaw errors are wrapped.
   On the KITTI / synthetic scenarios ``loss="ared"`` replaces the squared error of a frame by
   ``||Δt|| / ||t|| + λ_ψ |wrap Δψ|`` (the ARED metric and a wrapped-L1 yaw term; ``1 − cos`` is flat
   near 0), missed frames weighted ``missed_weight``.
5. **Optimiser.** AdamW, learning rate warmed up over the first epoch and decayed on a cosine to
   ``lr / 100``, gradient norm clipped at 1.

Output: ``OUT/seedK/fused.{json,safetensors}`` per training seed K (``kalpose compare
--weights OUT/seedK``), or with ``ship`` also ``agents/weights/[seedK/]SCENARIO_fused``.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from agents.checkpoint import save_tensors
from agents.deepkalpose.shipped import seed_dir
from agents.fused.agent import FUSED_KIND, FUSED_ROLE
from agents.fused.network import FusedConfig, FusedNet, motion_from_model, relative_to_first
from agents.inputs import check_windows
from kalpose_env.geometry import DT, YAW
from kalpose_env.scenarios import SCENARIOS, scenario_sequences
from kalpose_env.serial import config_to_dict
from kalpose_env.windows import WindowsDataset, scenario_windows

log = logging.getLogger(__name__)

#: The fixed detector seed of the held-out selection windows (the same for every training seed).
VAL_DETECTOR_SEED = 99_999


@dataclass(frozen=True)
class FusedTrainConfig:
    """Everything one training of ``deepkalpose-fused`` depends on (module docstring)."""

    scenario: str = "linear-gaussian"
    train_seed: int = 0
    epochs: int = 120
    batch_size: int = 64
    lr: float = 3e-3
    weight_decay: float = 1e-5
    filter_weight: float = 0.5
    hidden: int = 64
    gain_bound: float = 1.0
    axis_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    #: ``mse`` (linear-gaussian: the metric) or ``ared`` (relative translation error + λ_ψ |Δψ|).
    loss: Literal["mse", "ared"] = "mse"
    #: λ_ψ of the ``ared`` loss's wrapped-L1 yaw term.
    yaw_weight: float = 1.0
    #: Loss weight of missed frames in the ``ared`` loss (detected frames: 1).
    missed_weight: float = 0.25
    #: Use at most this many training windows per epoch (0: all).
    max_windows: int = 0

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; valid: {', '.join(SCENARIOS)}")
        if SCENARIOS[self.scenario].detector == "file":
            raise ValueError(f"deepkalpose-fused trains on simulated detections, not {self.scenario!r}")
        for name in ("epochs", "batch_size", "hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_windows < 0:
            raise ValueError(f"max_windows must be >= 0, got {self.max_windows}")
        if not (self.lr > 0 and self.weight_decay >= 0 and self.filter_weight >= 0 and self.gain_bound > 0):
            raise ValueError("lr and gain_bound must be > 0, weight_decay and filter_weight >= 0")
        if not (self.yaw_weight >= 0 and self.missed_weight >= 0):
            raise ValueError("yaw_weight and missed_weight must be >= 0")
        if len(self.axis_weights) != 4 or not all(w >= 0 for w in self.axis_weights):
            raise ValueError(f"axis_weights must be 4 non-negative numbers, got {self.axis_weights}")

    @property
    def linear_gaussian(self) -> bool:
        return SCENARIOS[self.scenario].source == "linear-gaussian"


@dataclass
class Batch:
    """Measurements, mask and ground truth of some windows, as float32 tensors."""

    z: torch.Tensor
    m: torch.Tensor
    gt: torch.Tensor
    #: (N, T) distance of the true position from the camera, ``||t||`` (the ARED denominator).
    dist: torch.Tensor
    #: (N,) depth of each window's first detection (``z`` is relative to it).
    depth: torch.Tensor

    def __len__(self) -> int:
        return int(self.z.shape[0])

    def take(self, idx: torch.Tensor) -> Batch:
        return Batch(self.z[idx], self.m[idx], self.gt[idx], self.dist[idx], self.depth[idx])


def to_batch(ds: WindowsDataset) -> Batch:
    """The windows relative to each one's first detected measurement (as the agent runs them)."""
    z, valid = check_windows(ds.meas, ds.detected)
    rel, first = relative_to_first(z, valid)
    gt = np.asarray(ds.gt, dtype=np.float64) - first[:, None]
    return Batch(
        torch.from_numpy(rel.astype(np.float32)),
        torch.from_numpy(valid),
        torch.from_numpy(gt.astype(np.float32)),
        torch.from_numpy(np.linalg.norm(np.asarray(ds.gt)[..., :3], axis=-1).clip(1e-3).astype(np.float32)),
        torch.from_numpy(first[:, 2].astype(np.float32)),
    )


def split_windows(cfg: FusedTrainConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """The ``scenario_windows`` selections of the training and the held-out windows (module doc, 2)."""
    if cfg.linear_gaussian:
        return {"mod": (5, False)}, {"mod": (5, True)}
    seqs = sorted(scenario_sequences(cfg.scenario, "subtrain") or [])
    if len(seqs) < 2:
        raise ValueError(f"scenario {cfg.scenario!r} has {len(seqs)} subtrain sequences; training needs 2+")
    val = seqs[::4]
    return {"sequences": [s for s in seqs if s not in val]}, {"sequences": val}


def load_windows(cfg: FusedTrainConfig, part: dict[str, Any], detector_seed: int) -> WindowsDataset:
    """Subtrain windows of ``part`` (:func:`split_windows`) measured with ``detector_seed``."""
    if "mod" in part:
        ds = scenario_windows(cfg.scenario, "subtrain", detector_seed=detector_seed)
        mod, held = part["mod"]
        keep = (np.arange(ds.n_windows) % mod == 0) == held
        return ds.subset(np.flatnonzero(keep))
    return scenario_windows(
        cfg.scenario, "subtrain", sequences=part["sequences"], detector_seed=detector_seed
    )


def make_config(cfg: FusedTrainConfig, ds: WindowsDataset) -> FusedConfig:
    """The network config: motion from the data's model (or constant velocity), scales from ``ds``.

    Scales: per axis the robust spread (1.4826 · median |·|) of the frame-to-frame measurement
    differences over consecutive detected frames; on the mono scenarios (``depth_context``) the
    position differences are first brought to the median window depth (× ref_depth / d).
    """
    if cfg.linear_gaussian and ds.model is not None:
        dt, cv = motion_from_model(ds.model)
    else:
        dt, cv = DT, (True, True, True, True)
    z, valid = check_windows(ds.meas, ds.detected)
    both = valid[:, 1:] & valid[:, :-1]
    diff = z[:, 1:] - z[:, :-1]
    diff[..., YAW] = np.remainder(diff[..., YAW] + np.pi, 2 * np.pi) - np.pi
    depth_context = not cfg.linear_gaussian
    ref_depth = 20.0
    if depth_context:  # monocular errors grow with depth: scales at the median window depth
        _, first = relative_to_first(z, valid)
        d = np.clip(first[:, 2], 1.0, None)
        ref_depth = float(np.median(d[valid.any(axis=1)]))
        diff[..., :YAW] *= (ref_depth / d)[:, None, None]
    spread = 1.4826 * np.median(np.abs(diff[both]), axis=0)
    scales = tuple(float(max(s, 1e-3)) for s in spread)
    return FusedConfig(
        dt=dt,
        cv_axes=cv,
        scales=(scales[0], scales[1], scales[2], scales[3]),
        hidden=cfg.hidden,
        gain_bound=cfg.gain_bound,
        wrap_output=not cfg.linear_gaussian,
        depth_context=depth_context,
        ref_depth=ref_depth,
    )


def _yaw_wrapped(d: torch.Tensor) -> torch.Tensor:
    yaw = torch.remainder(d[..., YAW] + math.pi, 2 * math.pi) - math.pi
    return torch.cat([d[..., :YAW], yaw.unsqueeze(-1)], dim=-1)


def ared_frame_losses(p: torch.Tensor, b: Batch, cfg: FusedTrainConfig) -> torch.Tensor:
    """(N, T) ``ared`` loss of positions ``p`` per frame: ``||Δt|| / ||t|| + λ_ψ |wrap Δψ|``."""
    d = _yaw_wrapped(p - b.gt)
    rel = torch.sqrt((d[..., :YAW] ** 2).sum(dim=-1) + 1e-12) / b.dist
    return rel + cfg.yaw_weight * d[..., YAW].abs()


def losses(net: FusedNet, b: Batch, cfg: FusedTrainConfig) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(L, smoothed, filtered)`` of the batch (module docstring, 4): the total and its two terms
    (for ``mse`` the terms are the plain MSEs over frames and axes, every frame counted; for ``ared``
    detected frames weigh 1, missed ones ``missed_weight``)."""
    out = net(b.z, b.m, b.depth)
    if cfg.loss == "mse":
        w = torch.tensor(cfg.axis_weights, dtype=b.z.dtype)
        ds, df = _yaw_wrapped(out.p_smooth - b.gt), _yaw_wrapped(out.p_filt - b.gt)
        es, ef = ds * ds, df * df
        return (es * w).mean() + cfg.filter_weight * (ef * w).mean(), es.mean(), ef.mean()
    wf = torch.where(b.m, 1.0, cfg.missed_weight).to(b.z.dtype)
    ls = (ared_frame_losses(out.p_smooth, b, cfg) * wf).sum() / wf.sum()
    lf = (ared_frame_losses(out.p_filt, b, cfg) * wf).sum() / wf.sum()
    return ls + cfg.filter_weight * lf, ls, lf


def evaluate(net: FusedNet, b: Batch, cfg: FusedTrainConfig) -> dict[str, float]:
    """Selection score (the loss) over all of ``b`` and the metrics: smoothed / filtered MSE in dB
    (``mse``), or ARED % and Mederr ° of the smoothed poses on detected frames (``ared``)."""
    net.eval()
    with torch.no_grad():
        tot, ls, lf = losses(net, b, cfg)
        if cfg.loss == "mse":
            ev = {"smooth_db": 10 * math.log10(float(ls)), "filter_db": 10 * math.log10(float(lf))}
        else:
            out = net(b.z, b.m, b.depth)
            d = _yaw_wrapped(out.p_smooth - b.gt)[b.m]
            ev = {
                "ared_pct": 100.0
                * float((torch.linalg.vector_norm(d[:, :YAW], dim=-1) / b.dist[b.m]).mean()),
                "mederr_deg": math.degrees(float(d[:, YAW].abs().median())),
            }
    net.train()
    return {"score": float(tot), **ev}


def oracle_reference(ds: WindowsDataset) -> dict[str, float]:
    """MSE (dB) of kf-true and rts-true on ``ds`` when it has a true model (linear-gaussian), for the
    log and the checkpoint only: the bound the smoothed score is read against, never trained on."""
    if ds.model is None:
        return {}
    from agents import make_agent
    from kalpose_env.metrics import summarize

    return {
        name: float(summarize(make_agent(name, model=ds.model).estimate(ds), ds.gt)["mse_db"])
        for name in ("kf-true", "rts-true")
    }


def _lr_at(cfg: FusedTrainConfig, step: int, steps_per_epoch: int) -> float:
    total = cfg.epochs * steps_per_epoch
    warm = steps_per_epoch
    if step < warm:
        return cfg.lr * (step + 1) / warm
    frac = (step - warm) / max(total - warm, 1)
    return cfg.lr * (0.01 + 0.99 * 0.5 * (1.0 + math.cos(math.pi * frac)))


def train_fused(cfg: FusedTrainConfig, out: Path, command: str | None = None, do_ship: bool = False) -> Path:
    """Train one seed; returns the checkpoint path ``out/fused.json`` (best epoch); with ``do_ship``
    also writes ``agents/weights/[seedK/]SCENARIO_fused`` (both through the hashed, atomic store)."""
    t0 = time.perf_counter()
    torch.manual_seed(cfg.train_seed)
    rng = np.random.default_rng(cfg.train_seed)
    train_part, val_part = split_windows(cfg)
    first = load_windows(cfg, train_part, 10_000 + 1000 * cfg.train_seed)
    net = FusedNet(make_config(cfg, first))
    vds = load_windows(cfg, val_part, VAL_DETECTOR_SEED)
    val = to_batch(vds)
    log.info(
        "%s seed %d: %d training windows, %d held out; %s",
        cfg.scenario,
        cfg.train_seed,
        first.n_windows,
        vds.n_windows,
        net.config,
    )
    reference = oracle_reference(vds)
    if reference:
        log.info("  held out: %s", ", ".join(f"{k} {v:.3f} dB" for k, v in reference.items()))
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    n_train = first.n_windows if cfg.max_windows == 0 else min(cfg.max_windows, first.n_windows)
    steps_per_epoch = math.ceil(n_train / cfg.batch_size)
    start = evaluate(net, val, cfg)
    history: list[dict[str, float]] = [{"epoch": 0, **start}]
    best = (start["score"], 0, {k: v.clone() for k, v in net.state_dict().items()})
    step = 0
    frames = 0
    for epoch in range(1, cfg.epochs + 1):
        ds = (
            first if epoch == 1 else load_windows(cfg, train_part, 10_000 + 1000 * cfg.train_seed + epoch - 1)
        )
        b = to_batch(ds)
        order = torch.from_numpy(rng.permutation(len(b))[:n_train])
        for lo in range(0, n_train, cfg.batch_size):
            part = b.take(order[lo : lo + cfg.batch_size])
            for g in opt.param_groups:
                g["lr"] = _lr_at(cfg, step, steps_per_epoch)
            total, _, _ = losses(net, part, cfg)
            opt.zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            opt.step()
            step += 1
            frames += int(part.z.shape[0] * part.z.shape[1])
        ev = evaluate(net, val, cfg)
        history.append({"epoch": epoch, **ev})
        if ev["score"] < best[0]:
            best = (ev["score"], epoch, {k: v.clone() for k, v in net.state_dict().items()})
        log.info("  epoch %d: %s", epoch, _fmt(ev))
    net.load_state_dict(best[2])
    wall = time.perf_counter() - t0
    meta = {
        "scenario": cfg.scenario,
        "train_seed": cfg.train_seed,
        "config": net.config.to_dict(),
        "training": {
            "recipe": config_to_dict(cfg),
            "command": command,
            "held_out": config_to_dict_part(val_part),
            "held_out_reference_db": reference,
            "best_epoch": best[1],
            "history": history,
            "cost": {
                "wall_s": round(wall, 1),
                "frames": frames,
                "windows": n_train,
                "draws": cfg.epochs,
                "epochs": cfg.epochs,
            },
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    path = save_tensors(out / FUSED_ROLE, dict(net.state_dict()), FUSED_KIND, meta)
    if do_ship:
        dest_dir = seed_dir(cfg.train_seed)
        dest_dir.mkdir(parents=True, exist_ok=True)
        shipped = save_tensors(
            dest_dir / f"{cfg.scenario}_{FUSED_ROLE}", dict(net.state_dict()), FUSED_KIND, meta
        )
        log.info("shipped %s", shipped)
    log.info(
        "%s seed %d: best epoch %d of %d, %s; %.0f s; wrote %s",
        cfg.scenario,
        cfg.train_seed,
        best[1],
        cfg.epochs,
        _fmt(history[best[1]]),
        wall,
        path,
    )
    return path


def config_to_dict_part(part: dict[str, Any]) -> dict[str, Any]:
    """A JSON-native description of a :func:`split_windows` part."""
    if "mod" in part:
        mod, held = part["mod"]
        return {"windows": f"index % {mod} {'==' if held else '!='} 0"}
    return {"sequences": list(part["sequences"])}


def _fmt(ev: dict[str, float]) -> str:
    if "smooth_db" in ev:
        return (
            f"score {ev['score']:.5f}, smoothed {ev['smooth_db']:.3f} dB, filtered {ev['filter_db']:.3f} dB"
        )
    return f"score {ev['score']:.5f}, ARED {ev['ared_pct']:.3f} %, Mederr {ev['mederr_deg']:.3f}°"


def train_seeds(
    cfg: FusedTrainConfig, seeds: list[int], out: Path, do_ship: bool = False, command: str | None = None
) -> list[Path]:
    """Train every seed of ``seeds`` into ``out/seedK/`` (and ship each if asked)."""
    paths = []
    for s in seeds:
        paths.append(train_fused(replace(cfg, train_seed=s), out / f"seed{s}", command, do_ship))
    return paths
