r"""RL fine-tuning of ``hybrid-rts`` on a hit-or-miss reward (``kalpose finetune-rl-hybrid``).

The supervised hybrid (:mod:`train.hybrid`) learns its correction δ from ARED + wrapped-L1 yaw; the
metric people report is hit-or-miss — a frame counts when the 3D IoU of the estimated box (estimated
pose, the frame's true box size) with the true box is > 0.7 (``reward="iou3d"``,
:func:`kalpose_env.metrics.iou3d_hit`) — and its gradient is zero almost everywhere. This trainer
optimises that indicator directly with PPO, starting from the shipped supervised weights.

**Formulation: a contextual bandit per frame.** A whole-window smoother cannot step causally, so a
window is one episode: the observation is the window's features φ (:func:`hybrid_features`, the base
poses ``b`` of ``rts-robust-tuned`` precomputed once per data draw), the action the correction
``a ∈ R^{T×4}`` (in the network's units δ), the policy a Gaussian around the network's output::

    π_θ(a | φ) = Π_k N(a_k; μ_θ(φ)_k, diag σ²),   μ_θ = HybridNet_θ(φ),   σ = exp(log σ) per axis
    x̂_k(a)    = b_k + [s_p d_k a_x, s_p d_k a_y, s_p d_k a_z, s_ψ a_ψ]          (apply_correction)
    r_k(a)    = 1[IoU3D(box(x̂_k, dims_k), box(gt_k, dims_k)) > 0.7]   on detected frames k

μ starts at the supervised network (same training seed), so the deterministic policy at iteration 0
*is* ``hybrid-rts``; σ is small and fixed by default (``init_std`` in δ units: a position unit is
``s_p d`` metres, 0.05·20 m = 1 m at 20 m, so the default σ_x = 0.03 moves a box by ~3 cm there, σ_z
= 0.05 by ~5 cm; a yaw unit is s_ψ = 0.2 rad, σ_ψ = 0.05 is 0.01 rad). Why small and fixed (kitti-mono,
seed 0, 8 iterations each): PPO maximises the *smoothed* objective E_ε[Σ r_k(μ + σε)], whose
maximiser moves away from the deterministic one as σ grows — with σ = (0.1, 0.05, 0.15, 0.15) the
held-out deterministic hit rate fell from 44.71 % to 44.36 %, and a learned σ (``learn_std``) only
shrinks (σ_x 0.06 → 0.03 in 9 iterations: less noise is the cheapest way to more hits), while σ =
(0.03, 0.015, 0.05, 0.05) fixed rose to 44.81 %.

Frame k's reward depends on its own action a_k only (``x̂_k`` is ``b_k`` plus ``a_k``'s correction),
so the window's return ``Σ_k r_k`` has the per-frame policy gradient::

    ∇ E[Σ_k r_k] = Σ_k E[(r_k − β_k) ∇ log N(a_k; μ_θ(φ)_k, σ²)]

for any baseline β_k that does not depend on a_k. **Baseline:** ``K`` actions are sampled per
window (``samples``) and frame k of sample j gets the leave-one-out mean of the other samples'
hits at that frame, ``β_kj = (Σ_{j'≠j} r_kj') / (K − 1)``, so ``A_kj = r_kj − β_kj`` is zero wherever
every sample hits or every sample misses, and only the frames on the edge of the 0.7 threshold
push μ — toward the perturbations that hit. No critic is needed.

**PPO** (Schulman et al. 2017) on those per-frame advantages, ``ppo_epochs`` passes over the batch in
minibatches of windows, with the probability ratio of each frame's action::

    ρ_kj(θ) = exp(log π_θ(a_kj | φ) − log π_θold(a_kj | φ))
    L(θ)    = − Σ_{k,j} m_k min(ρ_kj A_kj, clip(ρ_kj, 1 − ε, 1 + ε) A_kj) / (K Σ_k m_k)

(``m_k``: detected). At ρ = 1 (the first step on a batch) ``∇L = −mean(A ∇ log π)``, the
REINFORCE gradient with the baseline above. σ is learned by the same loss (its own learning rate)
unless ``learn_std`` is off.

**Data and selection** as :mod:`train.hybrid` does it (its functions are reused): the base smoother
fitted on subtrain, the training sequences measured afresh ``draws`` times (iteration i uses draw
i mod draws and a random ``windows_per_iter`` of its windows), and after every iteration the
deterministic policy (μ) is scored on the held-out sequences' windows (the fixed
``VAL_DETECTOR_SEED``): the hit rate on detected frames. The kept weights are the best of that
curve *including iteration 0 = the supervised start*: ``best_iteration`` 0 means RL did not help.

Cost: ``env_steps`` counts the frames scored by the reward (detected frames × K per iteration);
``frames`` the window-frames passed through the network in PPO updates; ``supervised`` carries the
start's own training cost (RL on top of supervised training is the sum).

Outputs (``out``): ``hybrid-rts-rl-REWARD.{json,safetensors}`` (a hybrid checkpoint any ``hybrid-rts``
loader reads) and ``hybrid-rts-rl-REWARD.log.csv`` (the curve); ``ship`` copies both to
``agents/weights/[seedK/]SCENARIO_hybrid-rts-rl-REWARD.*`` (agent ``hybrid-rts-rl-iou3d``).

The IoU of a pose and the true pose with the *same* box size is computed here by
:func:`kalpose_env.boxes.same_size_iou3d`, a vectorised exact rectangle intersection (tested equal to
:func:`kalpose_env.boxes.iou3d_pairs`, ~50× faster): the reward is evaluated on millions of frames.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
from torch import nn

from agents.checkpoint import save_tensors
from agents.deepkalpose.shipped import role_path
from agents.hybrid.agent import HYBRID_KIND, HYBRID_ROLE, load_hybrid_net, model_fingerprint
from agents.hybrid.network import HybridNet, base_depth
from agents.hybrid.rl import RL_REWARDS, rl_role
from agents.inputs import check_windows
from agents.kalman.robust_agent import make_robust
from kalpose_env.atomic import atomic_write_csv
from kalpose_env.boxes import same_size_iou3d
from kalpose_env.geometry import YAW
from kalpose_env.metrics import IOU3D_THRESHOLD, acc_hit
from kalpose_env.scenarios import SCENARIOS
from kalpose_env.serial import config_to_dict
from kalpose_env.windows import WindowsDataset, scenario_windows
from train.hybrid import VAL_DETECTOR_SEED, HybridTrainConfig, base_poses, draw_options, ship, split_sequences

log = logging.getLogger(__name__)

#: Rewards this trainer optimises (KalPose-v0's hit-or-miss rewards).
HIT_REWARDS: Final[tuple[str, ...]] = RL_REWARDS
CURVE_FIELDS: Final[tuple[str, ...]] = (
    "iteration",
    "env_steps",
    "wall_s",
    "val_hit_pct",
    "best_val_hit_pct",
    "val_ared_pct",
    "val_mederr_deg",
    "train_hit_pct",
    "train_mean_hit_pct",
    "sigma_x",
    "sigma_y",
    "sigma_z",
    "sigma_yaw",
)


# --------------------------------------------------------------------------------------------- reward


def hit_reward(kind: str, est: np.ndarray, gt: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """Per-frame 0/1 reward of KalPose-v0's ``kind`` (``iou3d`` or ``acc``), shape ``est.shape[:-1]``."""
    if kind == "iou3d":
        return (same_size_iou3d(est, gt, dims) > IOU3D_THRESHOLD).astype(np.float64)
    if kind == "acc":
        return acc_hit(est, np.broadcast_to(gt, est.shape)).astype(np.float64)
    raise ValueError(f"reward must be one of {HIT_REWARDS}, got {kind!r}")


# --------------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class RLHybridConfig:
    """Everything one RL fine-tuning of ``hybrid-rts`` depends on (module docstring)."""

    scenario: str = "kitti-mono"
    train_seed: int = 0
    reward: str = "iou3d"
    iterations: int = 20
    windows_per_iter: int = 4096
    samples: int = 4
    ppo_epochs: int = 4
    minibatch: int = 512
    lr: float = 3e-4
    std_lr: float = 3e-3
    learn_std: bool = False
    init_std: tuple[float, float, float, float] = (0.03, 0.015, 0.05, 0.05)
    clip: float = 0.2
    draws: int = 6
    max_grad_norm: float = 1.0
    start: str | None = None
    max_windows: int | None = None
    detections: str | None = None

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS or SCENARIOS[self.scenario].source == "linear-gaussian":
            raise ValueError(f"hybrid-rts RL trains on a KITTI or synthetic scenario, not {self.scenario!r}")
        if self.reward not in HIT_REWARDS:
            raise ValueError(f"reward must be one of {HIT_REWARDS}, got {self.reward!r}")
        for name in ("iterations", "windows_per_iter", "ppo_epochs", "minibatch", "draws"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.samples < 2:
            raise ValueError(f"samples must be >= 2 (the leave-one-out baseline), got {self.samples}")
        if len(self.init_std) != 4 or not all(s > 0 for s in self.init_std):
            raise ValueError(f"init_std must be 4 positive numbers, got {self.init_std}")
        if not (self.lr > 0 and self.std_lr > 0 and 0 < self.clip < 1 and self.max_grad_norm > 0):
            raise ValueError("lr, std_lr, max_grad_norm must be > 0 and clip in (0, 1)")
        if self.max_windows is not None and self.max_windows < 2:
            raise ValueError(f"max_windows must be >= 2, got {self.max_windows}")

    @property
    def role(self) -> str:
        return rl_role(self.reward)


# ----------------------------------------------------------------------------------------------- data


@dataclass
class RLData:
    """One dataset's network inputs (torch) and what the reward needs (numpy float64)."""

    feats: torch.Tensor
    base: np.ndarray
    depth: np.ndarray
    gt: np.ndarray
    dims: np.ndarray
    detected: np.ndarray

    def __len__(self) -> int:
        return int(self.feats.shape[0])

    def take(self, idx: np.ndarray) -> RLData:
        return RLData(
            self.feats[torch.from_numpy(idx)],
            self.base[idx],
            self.depth[idx],
            self.gt[idx],
            self.dims[idx],
            self.detected[idx],
        )


def make_data(ds: WindowsDataset, base: np.ndarray) -> RLData:
    from agents.hybrid.network import hybrid_features

    z, valid = check_windows(ds.meas, ds.detected)
    return RLData(
        torch.from_numpy(hybrid_features(z, valid, base, ds.T_world_cam)),
        np.asarray(base, dtype=np.float64),
        base_depth(base),
        np.asarray(ds.gt, dtype=np.float64),
        np.asarray(ds.dims, dtype=np.float64),
        np.asarray(valid, dtype=bool),
    )


def scales_np(net: HybridNet, depth: np.ndarray) -> np.ndarray:
    """(…, T, 4) metres / radians per δ unit (:func:`agents.hybrid.network.correction_scales`)."""
    cfg = net.config
    out = np.empty((*depth.shape, 4))
    out[..., :3] = cfg.pos_scale * depth[..., None]
    out[..., YAW] = cfg.yaw_scale
    return out


def estimates(net: HybridNet, d: RLData, action: np.ndarray) -> np.ndarray:
    """Poses ``b + scales · a`` for actions ``a`` (N, T, 4) or (N, K, T, 4) (yaw left unwrapped: the
    rewards read it through sin / cos)."""
    if action.ndim == 4:
        out: np.ndarray = d.base[:, None] + scales_np(net, d.depth)[:, None] * action
        return out
    res: np.ndarray = d.base + scales_np(net, d.depth) * action
    return res


# --------------------------------------------------------------------------------------------- policy


class GaussianHybrid(nn.Module):
    """``π_θ(a | φ) = N(HybridNet_θ(φ), diag exp(2 log σ))`` per frame (module docstring)."""

    def __init__(self, net: HybridNet, init_std: tuple[float, ...], learn_std: bool = True) -> None:
        super().__init__()
        self.net = net
        self.log_std = nn.Parameter(
            torch.log(torch.tensor(init_std, dtype=torch.float32)), requires_grad=learn_std
        )

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """(N, T, 4) mean action μ_θ(φ)."""
        out: torch.Tensor = self.net(feats)
        return out

    def log_prob(self, action: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
        """Per-frame ``log N(a_k; μ_k, σ²)`` summed over the 4 axes: shape ``action.shape[:-1]``."""
        z = (action - mean) / self.log_std.exp()
        out: torch.Tensor = (-0.5 * z * z - self.log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        return out


def loo_advantages(r: np.ndarray) -> np.ndarray:
    """``A_kj = r_kj − mean_{j'≠j} r_kj'`` over the sample axis 1 of ``r`` (N, K, T)."""
    k = r.shape[1]
    res: np.ndarray = r - (r.sum(axis=1, keepdims=True) - r) / (k - 1)
    return res


def ppo_loss(
    logp_new: torch.Tensor, logp_old: torch.Tensor, adv: torch.Tensor, mask: torch.Tensor, clip: float
) -> torch.Tensor:
    """``−Σ m min(ρ A, clip(ρ, 1−ε, 1+ε) A) / Σ m`` with ``ρ = exp(logp_new − logp_old)``."""
    ratio = torch.exp(logp_new - logp_old)
    surr = torch.minimum(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv)
    return -(surr * mask).sum() / mask.sum().clamp_min(1.0)


def mean_actions(policy: GaussianHybrid, feats: torch.Tensor) -> np.ndarray:
    out = np.empty((*feats.shape[:2], 4), dtype=np.float64)
    with torch.no_grad():
        for lo in range(0, len(feats), 4096):
            out[lo : lo + 4096] = policy(feats[lo : lo + 4096]).double().numpy()
    return out


def evaluate(policy: GaussianHybrid, d: RLData, reward: str) -> dict[str, float]:
    """The deterministic policy (μ) on ``d``'s detected frames: hit rate %, ARED %, Mederr °."""
    est = estimates(policy.net, d, mean_actions(policy, d.feats))
    m = d.detected
    hits = hit_reward(reward, est[m], d.gt[m], d.dims[m])
    rel = np.linalg.norm(est[m][:, :3] - d.gt[m][:, :3], axis=-1) / np.linalg.norm(d.gt[m][:, :3], axis=-1)
    dy = np.abs(np.arctan2(np.sin(est[m][:, 3] - d.gt[m][:, 3]), np.cos(est[m][:, 3] - d.gt[m][:, 3])))
    return {
        "hit_pct": 100.0 * float(hits.mean()),
        "ared_pct": 100.0 * float(rel.mean()),
        "mederr_deg": math.degrees(float(np.median(dy))),
    }


# ---------------------------------------------------------------------------------------------- train


def _subset(ds: WindowsDataset, n: int | None) -> WindowsDataset:
    return ds if n is None or ds.n_windows <= n else ds.spread(n)


def finetune_hybrid(cfg: RLHybridConfig, out: Path) -> Path:
    """Fine-tune one seed; returns the checkpoint path ``out/hybrid-rts-rl-REWARD.json`` (best iteration)."""
    t0 = time.perf_counter()
    torch.manual_seed(cfg.train_seed)
    rng = np.random.default_rng(cfg.train_seed)
    sc = cfg.scenario
    extra: dict[str, Any] = {"detections": cfg.detections} if cfg.detections else {}
    start_path = role_path(HYBRID_ROLE, sc, cfg.start, cfg.train_seed)
    net, start_meta = load_hybrid_net(start_path)
    train_seqs, val_seqs = split_sequences(sc)
    fit_on = _subset(scenario_windows(sc, "subtrain", **extra), cfg.max_windows)
    base = make_robust(smoother=True, scenario=sc, train=fit_on)
    fp = model_fingerprint(base.world_model)
    want = start_meta.get("base", {}).get("fingerprint_world")
    if want is not None and want != fp:
        log.warning("%s: the base smoother fits to other numbers (%s) than the start's (%s)", sc, fp, want)
    fit_s = time.perf_counter() - t0

    hcfg = HybridTrainConfig(
        scenario=sc, train_seed=cfg.train_seed, draws=cfg.draws, detections=cfg.detections
    )
    draws = 1 if hcfg.real_detections else cfg.draws
    data: list[RLData] = []
    for d in range(draws):
        ds = _subset(
            scenario_windows(sc, "subtrain", sequences=train_seqs, **draw_options(hcfg, d, extra)),
            cfg.max_windows,
        )
        data.append(make_data(ds, base_poses(base, ds)))
        log.info("  draw %d/%d: %d windows", d + 1, draws, ds.n_windows)
    vopts = dict(extra) if hcfg.real_detections else {"detector_seed": VAL_DETECTOR_SEED}
    vds = _subset(scenario_windows(sc, "subtrain", sequences=val_seqs, **vopts), cfg.max_windows)
    val = make_data(vds, base_poses(base, vds))
    data_s = time.perf_counter() - t0 - fit_s

    policy = GaussianHybrid(net, cfg.init_std, cfg.learn_std)
    groups: list[dict[str, Any]] = [{"params": list(net.parameters()), "lr": cfg.lr}]
    if cfg.learn_std:
        groups.append({"params": [policy.log_std], "lr": cfg.std_lr})
    opt = torch.optim.Adam(groups)

    def snapshot() -> dict[str, torch.Tensor]:
        return {k: v.detach().clone() for k, v in net.state_dict().items()}

    ev = evaluate(policy, val, cfg.reward)
    best = (ev["hit_pct"], 0, snapshot())
    env_steps = frames = 0
    curve: list[dict[str, Any]] = []

    def record(it: int, ev: dict[str, float], train_hit: float, train_mean_hit: float) -> None:
        sig = policy.log_std.detach().exp().tolist()
        curve.append(
            {
                "iteration": it,
                "env_steps": env_steps,
                "wall_s": round(time.perf_counter() - t0, 1),
                "val_hit_pct": round(ev["hit_pct"], 4),
                "best_val_hit_pct": round(best[0], 4),
                "val_ared_pct": round(ev["ared_pct"], 4),
                "val_mederr_deg": round(ev["mederr_deg"], 4),
                "train_hit_pct": "" if math.isnan(train_hit) else round(train_hit, 4),
                "train_mean_hit_pct": "" if math.isnan(train_mean_hit) else round(train_mean_hit, 4),
                **{f"sigma_{a}": round(s, 5) for a, s in zip(("x", "y", "z", "yaw"), sig, strict=True)},
            }
        )

    record(0, ev, math.nan, math.nan)
    log.info(
        "  iteration 0 (the supervised start): held-out hit %.3f %%, ARED %.3f %%",
        ev["hit_pct"],
        ev["ared_pct"],
    )
    k = cfg.samples
    for it in range(1, cfg.iterations + 1):
        pool = data[(it - 1) % draws]
        idx = np.sort(rng.choice(len(pool), size=min(cfg.windows_per_iter, len(pool)), replace=False))
        b = pool.take(idx)
        mu = mean_actions(policy, b.feats)  # (n, T, 4)
        sig = policy.log_std.detach().exp().double().numpy()
        act = mu[:, None] + sig * rng.standard_normal((len(b), k, *mu.shape[1:]))  # (n, K, T, 4)
        est = estimates(net, b, act)
        m = b.detected
        r = np.zeros(act.shape[:3])
        sel = np.broadcast_to(m[:, None, :], r.shape)
        r[sel] = hit_reward(
            cfg.reward,
            est[sel],
            np.broadcast_to(b.gt[:, None], est.shape)[sel],
            np.broadcast_to(b.dims[:, None], (*est.shape[:3], 3))[sel],
        )
        env_steps += int(sel.sum())
        adv = torch.from_numpy(loo_advantages(r).astype(np.float32))
        mask = torch.from_numpy(np.ascontiguousarray(sel).astype(np.float32))
        act_t = torch.from_numpy(act.astype(np.float32))
        with torch.no_grad():
            logp_old = policy.log_prob(act_t, torch.from_numpy(mu.astype(np.float32))[:, None])
        train_hit = 100.0 * float(r[sel].mean())
        mean_hit = 100.0 * float(hit_reward(cfg.reward, estimates(net, b, mu)[m], b.gt[m], b.dims[m]).mean())
        for _ in range(cfg.ppo_epochs):
            perm = rng.permutation(len(b))
            for lo in range(0, len(b), cfg.minibatch):
                j = torch.from_numpy(perm[lo : lo + cfg.minibatch])
                mean = policy(b.feats[j])
                loss = ppo_loss(
                    policy.log_prob(act_t[j], mean[:, None]), logp_old[j], adv[j], mask[j], cfg.clip
                )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(list(policy.parameters()), cfg.max_grad_norm)
                opt.step()
                frames += int(j.numel() * b.feats.shape[1])
        ev = evaluate(policy, val, cfg.reward)
        if ev["hit_pct"] > best[0]:
            best = (ev["hit_pct"], it, snapshot())
        record(it, ev, train_hit, mean_hit)
        log.info(
            "  iteration %d: held-out hit %.3f %% (best %.3f, it %d), ARED %.3f %%; batch hit %.2f %% "
            "sampled / %.2f %% mean; σ %s",
            it,
            ev["hit_pct"],
            best[0],
            best[1],
            ev["ared_pct"],
            train_hit,
            mean_hit,
            np.round(policy.log_std.detach().exp().numpy(), 4).tolist(),
        )
    net.load_state_dict(best[2])
    wall = time.perf_counter() - t0
    start_cost = start_meta.get("training", {}).get("cost") or {}
    meta = {
        "scenario": sc,
        "detections": cfg.detections,
        "train_seed": cfg.train_seed,
        "config": net.config.to_dict(),
        "base": dict(
            start_meta.get("base") or {"agent": "rts-robust-tuned", "frame": "world", "fingerprint_world": fp}
        ),
        "training": {
            "method": "ppo",
            "reward": cfg.reward,
            "start": _repo_relative(start_path),
            "recipe": config_to_dict(cfg),
            "train_sequences": train_seqs,
            "select_sequences": val_seqs,
            "best_iteration": best[1],
            "improved": best[1] > 0,
            "select_hit_pct_start": curve[0]["val_hit_pct"],
            "select_hit_pct_best": round(best[0], 4),
            "cost": {
                "wall_s": round(wall, 1),
                "base_fit_s": round(fit_s, 1),
                "draws_s": round(data_s, 1),
                "frames": frames,
                "env_steps": env_steps,
                "iterations": cfg.iterations,
                "supervised": start_cost,
                "total_wall_s": round(wall + float(start_cost.get("wall_s", 0.0)), 1),
            },
        },
    }
    out.mkdir(parents=True, exist_ok=True)
    path = save_tensors(out / cfg.role, dict(net.state_dict()), HYBRID_KIND, meta)
    atomic_write_csv(out / f"{cfg.role}.log.csv", CURVE_FIELDS, curve)
    log.info(
        "%s seed %d: best iteration %d of %d, held-out hit %.3f %% (start %.3f %%); %.0f s; wrote %s",
        sc,
        cfg.train_seed,
        best[1],
        cfg.iterations,
        best[0],
        curve[0]["val_hit_pct"],
        wall,
        path,
    )
    return path


def _repo_relative(path: Path) -> str:
    """``path`` relative to the repository root when it lies inside it (no machine paths in
    shipped metadata), else as given."""
    root = Path(__file__).resolve().parent.parent
    p = Path(path).resolve()
    return str(p.relative_to(root)) if p.is_relative_to(root) else str(path)


def finetune_seeds(cfg: RLHybridConfig, seeds: list[int], out: Path, do_ship: bool = False) -> list[Path]:
    """Fine-tune every seed of ``seeds`` into ``out/seedK/`` (and ship each if asked)."""
    paths = []
    for s in seeds:
        p = finetune_hybrid(replace(cfg, train_seed=s), out / f"seed{s}")
        if do_ship:
            log.info("shipped %s", ship(p, cfg.scenario, s, cfg.role))
        paths.append(p)
    return paths
