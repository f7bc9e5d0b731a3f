r"""The enhanced deep-learning Kalman filter (EDLKF) of DeepKalPose, after KalmanNet.

State and measurement are the pose ``r = [x, y, z, θ]`` (4,). The filter runs in *normalised*
coordinates: ``x̃ = (x - μ) / σ`` for x, y, z (μ, σ from the training measurements, stored in the
checkpoint) and θ in radians, so one gain scale fits every axis. ``B`` is the batch, ``T`` the
window length, ``C`` the STFEM channels, ``H`` the GRU width.

One step k = 1 … T (KalmanNet's predict → gain → update cycle, with every model part learned)::

    S                 (B, T, 6)   window input: [x̃, ỹ, z̃, cos θ, sin θ] · mask, mask
    P = STFEM(S)      (B, T, C)   temporal conv net over the whole window (causal: past only)
    N_k = SFEM(x̂_{k-1}, x̂_{k-1} ⊖ x̂_{k-2})                       (B, Ns)   MLP
    A_k = [N_k, P_k]                                                (B, Ns + C)
    x̂⁻_k = x̂_{k-1} ⊕ SEM(A_k)   four heads: Δx, Δy, Δz and (c, s) → Δθ = atan2(s, 1 + c)
    features (each (B, 5) = [Δx, Δy, Δz, sin Δθ, cos Δθ - 1] / scale, then asinh):
        F1 = r_k ⊖ r_{k-1}        observation difference
        F2 = r_k ⊖ x̂⁻_k           innovation
        F3 = x̂_{k-1} ⊖ x̂_{k-2}    forward evolution
        F4 = x̂_{k-1} ⊖ x̂⁻_{k-1}   forward update
    h^a_k = GRU_a([F3, F4], h^a_{k-1})            (B, H)   the state-side ("Q") memory
    h^b_k = GRU_b([F1, F2, h^a_k], h^b_{k-1})     (B, H)   the observation-side ("S") memory
    K_k   = Linear([h^a_k, h^b_k])                (B, 4, 4)
    x̂_k   = x̂⁻_k + K_k · wrap(r_k ⊖ x̂⁻_k)         yaw innovation wrapped to [-π, π)

``⊖`` is the difference with the yaw component wrapped, ``⊕`` adds and wraps the yaw. The two GRUs
replace the Kalman gain *and* both noise covariances. Output: the estimates ``x̂_1 … x̂_T`` mapped
back to metres / radians. Inputs start at ``x̂_0`` = physical zero (the paper, ``init="zero"``) or
the first valid measurement (``init="first"``); ``x̂_{-1} = x̂⁻_0 = x̂_0`` and ``r_0 := r_1``.

Missed detections (``missed``): ``"mean"`` — the paper's substitution of the mean of the window's
valid measurements (with ``context="causal"`` the running mean of the valid ones so far); ``"skip"``
— the mask-aware variant: no update (``x̂_k = x̂⁻_k``, F2 = 0, the mask fed to GRU_b).

``context="window"`` (offline, the paper) lets the STFEM see the whole window (centred convs);
``context="causal"`` (the online mode) uses left-padded causal convs, so the output at step k depends
only on frames ≤ k and stepping equals the batched pass on partially revealed windows.

Ablation switches: ``use_stfem=False`` drops P (A = N). Forward / backward / both is the choice of
branches in :mod:`agents.deepkalpose` (a backward EDLKF is an EDLKF trained on reversed windows).

Two APIs that give identical outputs (a test checks it): :meth:`EDLKF.forward` over whole windows
``(B, T, 4)``, a Python loop over T only, and :meth:`EDLKF.step_window` for one step with a
recurrent :class:`Carry`, from the (possibly partially revealed) window of an observation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Final, Literal, NamedTuple

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agents.checkpoint import CheckpointError, load_state_into, load_tensors, save_tensors
from kalpose_env.geometry import POSE_DIM, TRANSLATION, YAW

Context = Literal["window", "causal"]
Missed = Literal["mean", "skip"]
Init = Literal["zero", "first"]
CONTEXTS: Final[tuple[str, ...]] = ("window", "causal")
MISSED: Final[tuple[str, ...]] = ("mean", "skip")
INITS: Final[tuple[str, ...]] = ("zero", "first")
#: Features per pose difference: [Δx, Δy, Δz, sin Δθ, cos Δθ - 1].
FEAT_DIM: Final[int] = 5
#: Channels of the STFEM input: [x̃, ỹ, z̃, cos θ, sin θ] · mask, mask.
WINDOW_CHANNELS: Final[int] = 6
TWO_PI: Final[float] = 2.0 * math.pi
#: Features are soft-clipped: φ = tanh(f / (FEAT_SOFTCLIP · robust scale)).
FEAT_SOFTCLIP: Final[float] = 4.0


@dataclass(frozen=True)
class EDLKFConfig:
    """Architecture and behaviour switches of one EDLKF (stored in every checkpoint)."""

    hidden: int = 48
    """Width H of each gain GRU."""
    sfem_hidden: int = 32
    """Width of the SFEM MLP and of its feature N."""
    stfem_channels: int = 32
    """Channels C of the STFEM and of its feature P."""
    stfem_dilations: tuple[int, ...] = (1, 2, 4, 8)
    """Dilations of the STFEM's kernel-3 residual conv blocks (receptive field 1 + 2·Σd = 31)."""
    sem_hidden: int = 16
    """Hidden width of each of the four State Estimation Module heads."""
    use_stfem: bool = True
    """Ablation switch: False drops the window feature P (the FSP sees only the previous state)."""
    sfem_velocity: bool = True
    """Feed x̂_{k-1} ⊖ x̂_{k-2} to the SFEM besides x̂_{k-1} (our pose-only state has no velocity)."""
    context: str = "window"
    """``window`` (offline, centred STFEM) or ``causal`` (online, past-only STFEM and mean)."""
    missed: str = "mean"
    """``mean`` (paper's mean substitution) or ``skip`` (mask-aware: no update when missed)."""
    init: str = "zero"
    """``zero`` (paper: physical zero) or ``first`` (the first valid measurement)."""

    def __post_init__(self) -> None:
        for name, value, valid in (
            ("context", self.context, CONTEXTS),
            ("missed", self.missed, MISSED),
            ("init", self.init, INITS),
        ):
            if value not in valid:
                raise ValueError(f"unknown EDLKF {name} {value!r}; valid: {', '.join(valid)}")
        if min(self.hidden, self.sfem_hidden, self.stfem_channels, self.sem_hidden) < 1:
            raise ValueError("EDLKF widths must be positive")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["stfem_dilations"] = list(self.stfem_dilations)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EDLKFConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown EDLKF config keys {sorted(unknown)}")
        kw = dict(d)
        if "stfem_dilations" in kw:
            kw["stfem_dilations"] = tuple(int(v) for v in kw["stfem_dilations"])
        return cls(**kw)


@dataclass(frozen=True)
class Normalisation:
    """Input statistics (from the training windows), stored in the checkpoint.

    ``mean``/``std`` (3,) of the detected x, y, z; ``feat_scale`` (5,) robust scale (1.4826 MAD) of
    the frame-to-frame measurement difference features [Δx̃, Δỹ, Δz̃, sin Δθ, cos Δθ - 1].
    """

    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    feat_scale: tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0)

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": list(self.mean), "std": list(self.std), "feat_scale": list(self.feat_scale)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalisation:
        mean, std, fs = (tuple(float(v) for v in d[k]) for k in ("mean", "std", "feat_scale"))
        if len(mean) != 3 or len(std) != 3 or len(fs) != FEAT_DIM:
            raise ValueError(f"normalisation has wrong lengths: {d}")
        if not all(s > 0 and math.isfinite(s) for s in (*std, *fs)):
            raise ValueError(f"normalisation scales must be finite and positive: {d}")
        return cls(mean, std, fs)  # type: ignore[arg-type]

    @classmethod
    def fit(cls, meas: npt.ArrayLike, detected: npt.ArrayLike) -> Normalisation:
        """Statistics of measurements (N, T, 4) where ``detected`` (N, T)."""
        m, det = check_inputs(meas, detected)
        valid = m[det]
        if len(valid) < 2:
            raise ValueError("need at least two detected frames to fit the normalisation")
        mean = valid[:, TRANSLATION].mean(axis=0)
        std = np.maximum(valid[:, TRANSLATION].std(axis=0), 1e-3)
        pair = det[:, 1:] & det[:, :-1]
        d = m[:, 1:] - m[:, :-1]
        d = d[pair]
        if len(d) == 0:
            fs = np.ones(FEAT_DIM)
        else:
            feats = np.concatenate(
                [d[:, TRANSLATION] / std, np.sin(d[:, YAW : YAW + 1]), np.cos(d[:, YAW : YAW + 1]) - 1.0],
                axis=1,
            )
            med = np.median(feats, axis=0)
            fs = np.maximum(1.4826 * np.median(np.abs(feats - med), axis=0), 1e-3)
        return cls(
            tuple(float(v) for v in mean),  # type: ignore[arg-type]
            tuple(float(v) for v in std),  # type: ignore[arg-type]
            tuple(float(v) for v in fs),  # type: ignore[arg-type]
        )


def check_inputs(meas: npt.ArrayLike, detected: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Validate ``meas`` (N, T, 4) and ``detected`` (N, T); non-finite measurements count as missed.

    Returns float64 measurements with missed frames set to 0 and the cleaned boolean mask.
    """
    m = np.asarray(meas, dtype=np.float64)
    d = np.asarray(detected)
    if m.ndim != 3 or m.shape[-1] != POSE_DIM:
        raise ValueError(f"meas must have shape (N, T, {POSE_DIM}), got {m.shape}")
    if d.shape != m.shape[:2]:
        raise ValueError(f"detected must have shape {m.shape[:2]} (N, T), got {d.shape}")
    if m.shape[1] < 1:
        raise ValueError("windows must have at least one frame")
    det = d.astype(bool) & np.isfinite(m).all(axis=-1)
    m = np.where(det[..., None], m, 0.0)
    return m, det


def wrap(a: Tensor) -> Tensor:
    """Wrap angles to [-π, π)."""
    return torch.remainder(a + math.pi, TWO_PI) - math.pi


def pose_diff(a: Tensor, b: Tensor) -> Tensor:
    """``a ⊖ b`` (..., 4): plain difference with the yaw component wrapped."""
    d = a - b
    return torch.cat([d[..., :3], wrap(d[..., 3:])], dim=-1)


def encode_pose(x: Tensor) -> Tensor:
    """(..., 4) normalised pose → (..., 5) ``[x̃, ỹ, z̃, cos θ, sin θ]`` (continuous in θ)."""
    pos, yaw = x.split([3, 1], dim=-1)
    return torch.cat([pos, torch.cos(yaw), torch.sin(yaw)], dim=-1)


class Carry(NamedTuple):
    """Recurrent state between steps (all (B, ·) tensors, filter coordinates)."""

    x: Tensor  # x̂_{k-1} (B, 4); the yaw is left unwrapped inside the filter
    f34: Tensor  # [φ(F3_k), φ(F4_k)] (B, 10): computed at the end of the previous step
    h_a: Tensor  # GRU_a (B, H)
    h_b: Tensor  # GRU_b (B, H)


class Prepared(NamedTuple):
    """Per-window quantities computed once before the loop over T (all batched over (B, T))."""

    r: Tensor  # effective measurements (B, T, 4), filter coordinates
    x0: Tensor  # x̂_0 (B, 4)
    sem_p: Tensor | None  # the STFEM feature P projected by the SEM's first layer (B, T, 4·hs)
    gb_pre: Tensor  # GRU_b's input projection of [φ(F1), (mask)] (B, T, 3H)
    det: Tensor  # mask as float (B, T, 1)


class SplitGRUCell(nn.Module):
    """A GRU cell whose input is split into a part known before the loop and a dynamic part.

    ``h' = (1 - z) ⊙ n + z ⊙ h`` with ``[r, z] = σ(W_i u + b_i + W_h h + b_h)`` and
    ``n = tanh(W_i^n u + b_i^n + r ⊙ (W_h^n h + b_h^n))`` (PyTorch's GRU). ``W_i u`` is computed as
    ``W_pre u_pre`` (batched over T, once) + ``W_dyn u_dyn`` (per step): same function, fewer ops.
    """

    def __init__(self, d_pre: int, d_dyn: int, hidden: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.w_pre = nn.Linear(d_pre, 3 * hidden) if d_pre > 0 else None
        self.w_dyn = nn.Linear(d_dyn, 3 * hidden, bias=d_pre == 0)
        self.w_hh = nn.Linear(hidden, 3 * hidden)

    def precompute(self, u: Tensor) -> Tensor:
        """``W_pre u + b`` for u (B, T, d_pre) → (B, T, 3H)."""
        assert self.w_pre is not None
        return self.w_pre(u)

    def forward(self, v: Tensor, h: Tensor, pre: Tensor | None = None) -> Tensor:
        hd = self.hidden
        gi = self.w_dyn(v)
        if pre is not None:
            gi = gi + pre
        gh = self.w_hh(h)
        gi_rz, gi_n = gi.split([2 * hd, hd], dim=1)
        gh_rz, gh_n = gh.split([2 * hd, hd], dim=1)
        r, z = torch.sigmoid(gi_rz + gh_rz).split([hd, hd], dim=1)
        n = torch.tanh(gi_n + r * gh_n)
        return n + z * (h - n)


class STFEM(nn.Module):
    """Spatio-temporal feature extraction: a residual dilated TCN, (B, T, 6) → (B, T, C).

    Centred ("same") convolutions for ``causal=False``; left-padded causal convolutions for
    ``causal=True``, so output k depends on inputs 0 … k only.
    """

    def __init__(self, channels: int, dilations: tuple[int, ...], causal: bool) -> None:
        super().__init__()
        self.causal = causal
        self.dilations = tuple(int(d) for d in dilations)
        self.inp = nn.Conv1d(WINDOW_CHANNELS, channels, 1)
        self.convs = nn.ModuleList(nn.Conv1d(channels, channels, 3, dilation=d) for d in self.dilations)
        self.out = nn.Conv1d(channels, channels, 1)

    def forward(self, s: Tensor) -> Tensor:
        h = self.inp(s.transpose(1, 2))  # (B, C, T)
        for d, conv in zip(self.dilations, self.convs, strict=True):
            pad = (2 * d, 0) if self.causal else (d, d)
            h = h + F.relu(conv(F.pad(h, pad)))
        return torch.tanh(self.out(h)).transpose(1, 2)


class EDLKF(nn.Module):
    """The EDLKF network: Future State Predictor (SFEM + STFEM + 4 SEM heads) and gain GRUs.

    See the module docstring for the equations. Buffers ``norm_mean``/``norm_std`` (3,) and
    ``feat_gain`` (5,) = 1 / (4 · feat_scale) hold the :class:`Normalisation`.
    """

    norm_mean: Tensor
    norm_std: Tensor
    feat_gain: Tensor
    yaw_2pi: Tensor
    sem_mask: Tensor

    def __init__(self, config: EDLKFConfig | None = None, norm: Normalisation | None = None) -> None:
        super().__init__()
        self._trace: list[tuple[Tensor, Tensor, Tensor]] | None = None
        self.config = cfg = config or EDLKFConfig()
        self.norm = norm or Normalisation()
        self.register_buffer("norm_mean", torch.tensor(self.norm.mean, dtype=torch.float32))
        self.register_buffer("norm_std", torch.tensor(self.norm.std, dtype=torch.float32))
        gain = 1.0 / (FEAT_SOFTCLIP * torch.tensor(self.norm.feat_scale, dtype=torch.float32))
        self.register_buffer("feat_gain", gain)
        self.register_buffer("yaw_2pi", torch.tensor([0.0, 0.0, 0.0, TWO_PI]))
        self.causal = cfg.context == "causal"
        self.skip = cfg.missed == "skip"
        # Future State Predictor
        sfem_in = FEAT_DIM + (2 * FEAT_DIM if cfg.sfem_velocity else 0)
        self.sfem = nn.Sequential(
            nn.Linear(sfem_in, cfg.sfem_hidden),
            nn.ReLU(),
            nn.Linear(cfg.sfem_hidden, cfg.sfem_hidden),
            nn.ReLU(),
        )
        self.stfem = STFEM(cfg.stfem_channels, cfg.stfem_dilations, self.causal) if cfg.use_stfem else None
        # Four SEM heads over A = [N, P]: a dense first layer (the 4 heads stacked, split into its N
        # and P columns) and a block-diagonal second layer (head i → its own outputs).
        hs = cfg.sem_hidden
        self.sem1 = nn.Linear(cfg.sfem_hidden, 4 * hs)
        self.sem1_p = nn.Linear(cfg.stfem_channels, 4 * hs, bias=False) if cfg.use_stfem else None
        self.sem2 = nn.Linear(4 * hs, 5)  # Δx, Δy, Δz, c, s
        mask = torch.zeros(5, 4 * hs)
        for out, head in enumerate((0, 1, 2, 3, 3)):
            mask[out, head * hs : (head + 1) * hs] = 1.0
        self.register_buffer("sem_mask", mask)
        # Gain networks
        self.gru_a = SplitGRUCell(0, 2 * FEAT_DIM, cfg.hidden)
        self.gru_b = SplitGRUCell(FEAT_DIM + (1 if self.skip else 0), FEAT_DIM + cfg.hidden, cfg.hidden)
        self.gain = nn.Linear(2 * cfg.hidden, POSE_DIM * POSE_DIM)
        self.reset_parameters(torch.Generator().manual_seed(0))

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator) -> None:
        """Initialise every weight from ``generator`` (never the global RNG).

        PyTorch's default scale ``U(-1/√fan_in, 1/√fan_in)`` for weights and biases, then the SEM
        output and the gain start small: the prior ≈ x̂_{k-1} and ``K ≈ 0.5 I`` at step 0.
        """
        init_uniform(self, generator)
        self.sem2.weight.mul_(0.1)
        self.sem2.bias.zero_()
        self.gain.weight.mul_(0.1)
        self.gain.bias.copy_(0.5 * torch.eye(POSE_DIM).reshape(-1))

    # ------------------------------------------------------------------ normalisation
    def normalise(self, meas: Tensor) -> Tensor:
        """Physical (..., 4) → filter coordinates."""
        return torch.cat([(meas[..., :3] - self.norm_mean) / self.norm_std, meas[..., 3:]], dim=-1)

    def denormalise(self, x: Tensor) -> Tensor:
        """Filter coordinates (..., 4) → metres and radians (yaw wrapped)."""
        return torch.cat([x[..., :3] * self.norm_std + self.norm_mean, wrap(x[..., 3:])], dim=-1)

    def features(self, d: Tensor) -> Tensor:
        """φ: differences (..., 4) → normalised, soft-clipped features (..., 5) (periodic in θ)."""
        pos, yaw = d.split([3, 1], dim=-1)
        f = torch.cat([pos, torch.sin(yaw), torch.cos(yaw) - 1.0], dim=-1)
        return torch.tanh(f * self.feat_gain)

    # ------------------------------------------------------------------ window-level pieces
    def window_input(self, r: Tensor, det: Tensor) -> Tensor:
        """STFEM input S (B, T, 6) from normalised measurements (B, T, 4) and mask (B, T)."""
        m = det.to(r.dtype).unsqueeze(-1)
        return torch.cat([encode_pose(r) * m, m], dim=-1)

    def substitute(self, r: Tensor, det: Tensor) -> Tensor:
        """Effective measurements (B, T, 4): missed frames get the (running, if causal) mean.

        Means are over the valid frames (yaw: circular mean); no valid frame → 0 (the training
        mean pose). With ``missed="skip"`` the value is unused by the update but keeps inputs finite.
        """
        m = det.to(r.dtype).unsqueeze(-1)
        vals = torch.cat([r[..., :3], torch.sin(r[..., 3:]), torch.cos(r[..., 3:])], dim=-1) * m
        if self.causal:
            sums, cnt = vals.cumsum(dim=1), m.cumsum(dim=1)
        else:
            sums, cnt = vals.sum(dim=1, keepdim=True), m.sum(dim=1, keepdim=True)
        mean_xyz = sums[..., :3] / cnt.clamp_min(1.0)
        mean_yaw = torch.atan2(sums[..., 3:4], sums[..., 4:5])
        mean = torch.where(cnt > 0, torch.cat([mean_xyz, mean_yaw], dim=-1), torch.zeros_like(r[..., :1]))
        return torch.where(m > 0, r, mean)

    def initial_estimate(self, r: Tensor, det: Tensor) -> Tensor:
        """x̂_0 (B, 4): physical zero (``zero``) or the first valid measurement (``first``).

        Causal context can only look at frame 0: its measurement if detected, else the mean pose.
        """
        b = r.shape[0]
        if self.config.init == "zero":
            z = torch.cat([-self.norm_mean / self.norm_std, torch.zeros(1)]).to(r.dtype)
            return z.expand(b, POSE_DIM).clone()
        if self.causal:
            return torch.where(det[:, :1].unsqueeze(-1), r[:, 0:1], torch.zeros_like(r[:, 0:1]))[:, 0]
        idx = det.to(torch.int64).argmax(dim=1)
        first = r[torch.arange(b), idx]
        return torch.where(det.any(dim=1, keepdim=True), first, torch.zeros_like(first))

    def init_carry(self, x0: Tensor) -> Carry:
        b = x0.shape[0]
        h = torch.zeros(b, self.config.hidden, dtype=x0.dtype)
        return Carry(x0, torch.zeros(b, 2 * FEAT_DIM, dtype=x0.dtype), h, h)

    def prepare(self, meas: Tensor, det: Tensor) -> Prepared:
        """Everything that does not depend on the recursion, batched over (B, T).

        ``meas`` (B, T, 4) physical (missed frames may hold anything finite), ``det`` (B, T) bool.
        F1_k = r_k ⊖ r_{k-1} (F1_1 = 0; with ``skip`` only between two detected frames).
        """
        rn = self.normalise(torch.where(det.unsqueeze(-1), meas, torch.zeros_like(meas)))
        r = self.substitute(rn, det)
        detf = det.to(r.dtype).unsqueeze(-1)
        d1 = torch.cat([torch.zeros_like(r[:, :1]), r[:, 1:] - r[:, :-1]], dim=1)
        if self.skip:
            d1 = d1 * detf * torch.cat([torch.zeros_like(detf[:, :1]), detf[:, :-1]], dim=1)
        pre_in = self.features(d1)
        if self.skip:
            pre_in = torch.cat([pre_in, detf], dim=-1)
        sem_p = None
        if self.stfem is not None and self.sem1_p is not None:
            sem_p = self.sem1_p(self.stfem(self.window_input(rn, det)))
        return Prepared(r, self.initial_estimate(r, det), sem_p, self.gru_b.precompute(pre_in), detf)

    # ------------------------------------------------------------------ one step
    def step(
        self, c: Carry, r: Tensor, sem_p: Tensor | None, gb_pre: Tensor, det: Tensor, w2: Tensor
    ) -> tuple[Tensor, Carry]:
        """One EDLKF step in filter coordinates.

        Args: carry, effective measurement r_k (B, 4), the step-k rows of :class:`Prepared`
        (``sem_p`` (B, 4·hs) or None, ``gb_pre`` (B, 3H), ``det`` (B, 1)) and the masked SEM
        output weight ``w2``. Returns x̂_k (B, 4) and the new carry.
        """
        x_prev = c.x
        enc = encode_pose(x_prev)
        n = self.sfem(torch.cat([enc, c.f34], dim=-1) if self.config.sfem_velocity else enc)
        h = self.sem1(n)
        if sem_p is not None:
            h = h + sem_p
        o = F.linear(F.relu(h), w2, self.sem2.bias)
        d_pos, d_c, d_s = o.split([3, 1, 1], dim=1)
        prior = x_prev + torch.cat([d_pos, torch.atan2(d_s, 1.0 + d_c)], dim=1)
        innov = r - prior
        innov = innov - self.yaw_2pi * torch.round(innov * (1.0 / TWO_PI))
        if self.skip:
            innov = innov * det
        h_a = self.gru_a(c.f34, c.h_a)
        h_b = self.gru_b(torch.cat([self.features(innov), h_a], dim=-1), c.h_b, gb_pre)
        k = self.gain(torch.cat([h_a, h_b], dim=-1)).view(-1, POSE_DIM, POSE_DIM)
        x = prior + (k * innov.unsqueeze(1)).sum(dim=-1)
        if self._trace is not None:
            self._trace.append((prior, innov, k))
        f34 = self.features(torch.stack([x - x_prev, x - prior], dim=1)).flatten(1)
        return x, Carry(x, f34, h_a, h_b)

    @torch.no_grad()
    def forward_trace(self, meas: Tensor, detected: Tensor) -> dict[str, Tensor]:
        """:meth:`forward` plus its internals per step, in physical units.

        Returns ``posterior``, ``prior`` (B, T, 4) in metres / radians, ``innovation`` (B, T, 4)
        (r_k − x̂⁻_k, yaw wrapped, metres / radians) and ``gain`` (B, T, 4, 4): K_k expressed in
        physical units, D K_k D⁻¹ with D = diag(std_x, std_y, std_z, 1) the input normalisation.
        """
        self._trace = []
        try:
            post = self.forward(meas, detected)
            priors, innovs, gains = (torch.stack(v, dim=1) for v in zip(*self._trace, strict=True))
        finally:
            self._trace = None
        d = torch.cat([self.norm_std, torch.ones(1, dtype=self.norm_std.dtype)])
        return {
            "posterior": post,
            "prior": self.denormalise(priors),
            "innovation": innovs * d,
            "gain": gains * d.view(-1, 1) / d.view(1, -1),
        }

    def sem_weight(self) -> Tensor:
        """The block-diagonal SEM output weight (computed once per pass)."""
        return self.sem2.weight * self.sem_mask

    # ------------------------------------------------------------------ batched
    def forward(self, meas: Tensor, detected: Tensor) -> Tensor:
        """Estimates (B, T, 4) in metres / radians for physical measurements (B, T, 4), mask (B, T).

        Missed frames may hold any finite value (they are masked). A loop over T only.
        """
        det = detected.to(torch.bool)
        prep = self.prepare(meas, det)
        w2 = self.sem_weight()
        carry = self.init_carry(prep.x0)
        t = prep.r.shape[1]
        rs, gbs, ds = prep.r.unbind(1), prep.gb_pre.unbind(1), prep.det.unbind(1)
        ps: Sequence[Tensor | None] = prep.sem_p.unbind(1) if prep.sem_p is not None else [None] * t
        out = []
        for k in range(t):
            x, carry = self.step(carry, rs[k], ps[k], gbs[k], ds[k], w2)
            out.append(x)
        return self.denormalise(torch.stack(out, dim=1))

    # ------------------------------------------------------------------ stepping from observations
    def step_window(
        self, carry: Carry | None, window: Tensor, mask: Tensor, k: Tensor, reset: Tensor | None = None
    ) -> tuple[Tensor, Carry]:
        """One step from an observation's window: ``window`` (B, T, 4) physical, ``mask`` (B, T),
        ``k`` (B,) current step. Rows where ``reset`` (B,) (or all, if ``carry`` is None) restart
        from x̂_0. Returns x̂_k (B, 4) in metres / radians and the new carry.

        With context ``window`` the observation shows the whole window; with ``causal`` only frames
        ≤ k. Either way this equals row k of :meth:`forward` on the same (full) window.
        """
        det = mask.to(torch.bool)
        prep = self.prepare(window, det)
        rows = torch.arange(window.shape[0])
        if carry is None:
            carry = self.init_carry(prep.x0)
        elif reset is not None:
            fresh = self.init_carry(prep.x0)
            sel = reset.view(-1, 1)
            carry = Carry(*(torch.where(sel, f, c) for f, c in zip(fresh, carry, strict=True)))
        sem_p = prep.sem_p[rows, k] if prep.sem_p is not None else None
        x, carry = self.step(
            carry, prep.r[rows, k], sem_p, prep.gb_pre[rows, k], prep.det[rows, k], self.sem_weight()
        )
        return self.denormalise(x), carry


def init_uniform(module: nn.Module, generator: torch.Generator) -> None:
    """``U(-1/√fan_in, 1/√fan_in)`` for every Linear / Conv1d weight and bias, from ``generator``.

    (GRU cells are made of Linear layers, so their bound is 1/√fan_in of each input block.)
    """
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, nn.Linear | nn.Conv1d):
                w = m.weight
                fan_in = w[0].numel()
                bound = 1.0 / math.sqrt(max(fan_in, 1))
                w.copy_(torch.rand(w.shape, generator=generator) * (2 * bound) - bound)
                if m.bias is not None:
                    m.bias.copy_(torch.rand(m.bias.shape, generator=generator) * (2 * bound) - bound)


def paper_loss(est: Tensor, gt: Tensor) -> Tensor:
    """Mean over steps and batch of ``|Δx| + |Δy| + |Δz| + 1 - cos Δθ`` (est, gt (..., 4))."""
    trans = (est[..., :3] - gt[..., :3]).abs().sum(dim=-1)
    return (trans + 1.0 - torch.cos(est[..., 3] - gt[..., 3])).mean()


def n_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


# ---------------------------------------------------------------------- checkpoints and inference
EDLKF_KIND: Final[str] = "edlkf"


def save_edlkf(path: str | Path, model: EDLKF, **meta: Any) -> Path:
    """Write ``model`` as checkpoint ``path`` (``.safetensors`` + ``.json``, atomically)."""
    return save_tensors(
        path,
        dict(model.state_dict()),
        EDLKF_KIND,
        {"config": model.config.to_dict(), "normalisation": model.norm.to_dict(), **meta},
    )


def load_edlkf(path: str | Path) -> tuple[EDLKF, dict[str, Any]]:
    """Read an EDLKF checkpoint: ``(model in eval mode, meta)``; errors are :class:`CheckpointError`."""
    tensors, meta = load_tensors(path, kind=EDLKF_KIND)
    try:
        cfg = EDLKFConfig.from_dict(dict(meta["config"]))
        norm = Normalisation.from_dict(dict(meta["normalisation"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad config or normalisation in the JSON: {exc}") from exc
    model = EDLKF(cfg, norm)
    load_state_into(model, tensors, str(path))
    model.eval()
    return model, meta


@torch.no_grad()
def run_batched(model: EDLKF, meas: npt.ArrayLike, detected: npt.ArrayLike, chunk: int = 4096) -> np.ndarray:
    """Inference over windows (N, T, 4) / (N, T) in chunks: float64 estimates (N, T, 4).

    Non-finite measurements count as missed; wrong shapes raise ValueError.
    """
    m, det = check_inputs(meas, detected)
    out = np.empty_like(m)
    for i in range(0, len(m), chunk):
        mt = torch.as_tensor(m[i : i + chunk], dtype=torch.float32)
        dt = torch.as_tensor(det[i : i + chunk])
        out[i : i + chunk] = model(mt, dt).double().numpy()
    return out
