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
    z_k   = Linear([h^a_k, h^b_k])                (B, 16), or (B, 4) with gain="diagonal"
    K_k   = z_k as (4, 4) (paper), or diag(z_k) (per-axis gain); with gain_bound b > 0 the
            diagonal is b·σ(z_ii) ∈ (0, b) and the off-diagonal b·tanh(z_ij) ∈ (−b, b)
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

Where the pieces live: the configuration and input normalisation in :mod:`agents.edlkf.config`,
the GRU cell and the STFEM in :mod:`agents.edlkf.modules`, the tensor ops (⊖, encoding, loss) in
:mod:`agents.edlkf.ops`, checkpoints in :mod:`agents.edlkf.checkpoints`; this module holds the
network that wires them into the filter loop above, and :func:`run_batched` (numpy inference).

Two APIs that give identical outputs (a test checks it): :meth:`EDLKF.forward` over whole windows
``(B, T, 4)``, a Python loop over T only, and :meth:`EDLKF.step_window` for one step with a
recurrent :class:`Carry`, from the (possibly partially revealed) window of an observation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agents.edlkf.config import FEAT_DIM, FEAT_SOFTCLIP, EDLKFConfig, Normalisation
from agents.edlkf.modules import STFEM, SplitGRUCell
from agents.edlkf.ops import TWO_PI, encode_pose, init_uniform, wrap
from agents.inputs import check_windows
from kalpose_env.geometry import POSE_DIM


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
    gain_diag: Tensor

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
        self.diagonal = cfg.gain == "diagonal"
        self.gain = nn.Linear(2 * cfg.hidden, POSE_DIM if self.diagonal else POSE_DIM * POSE_DIM)
        self.register_buffer("gain_diag", torch.eye(POSE_DIM).reshape(-1), persistent=False)
        self.reset_parameters(torch.Generator().manual_seed(0))

    @torch.no_grad()
    def reset_parameters(self, generator: torch.Generator) -> None:
        """Initialise every weight from ``generator`` (never the global RNG).

        PyTorch's default scale ``U(-1/√fan_in, 1/√fan_in)`` for weights and biases, then the SEM
        output and the gain start small: the prior ≈ x̂_{k-1} and ``K ≈ 0.5 I`` at step 0 (with a
        bounded gain the bias is the pre-activation of 0.5: ``logit(0.5 / b)`` on the diagonal).
        """
        init_uniform(self, generator)
        self.sem2.weight.mul_(0.1)
        self.sem2.bias.zero_()
        self.gain.weight.mul_(0.1)
        b = self.config.gain_bound
        diag = 0.5 if b == 0.0 else math.log(0.5 / (b - 0.5))  # σ(diag) · b = 0.5
        eye = torch.ones(POSE_DIM) if self.diagonal else torch.eye(POSE_DIM).reshape(-1)
        self.gain.bias.copy_(diag * eye)

    def gain_matrix(self, z: Tensor) -> Tensor:
        """The gain from the gain head's output ``z``: (B, 4, 4), or its diagonal (B, 4) when
        ``gain="diagonal"``; bounded by ``gain_bound`` when it is > 0 (see the module docstring)."""
        b = self.config.gain_bound
        if self.diagonal:
            return z if b == 0.0 else b * torch.sigmoid(z)
        if b > 0.0:
            z = b * torch.where(self.gain_diag > 0, torch.sigmoid(z), torch.tanh(z))
        return z.view(-1, POSE_DIM, POSE_DIM)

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
        k = self.gain_matrix(self.gain(torch.cat([h_a, h_b], dim=-1)))
        if self.diagonal:
            x = prior + k * innov
        else:
            x = prior + (k * innov.unsqueeze(1)).sum(dim=-1)
        if self._trace is not None:
            self._trace.append((prior, innov, torch.diag_embed(k) if self.diagonal else k))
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


@torch.no_grad()
def run_batched(model: EDLKF, meas: npt.ArrayLike, detected: npt.ArrayLike, chunk: int = 4096) -> np.ndarray:
    """Inference over windows (N, T, 4) / (N, T) in chunks: float64 estimates (N, T, 4).

    Non-finite measurements count as missed; wrong shapes raise ValueError.
    """
    m, det = check_windows(meas, detected)
    out = np.empty_like(m)
    for i in range(0, len(m), chunk):
        mt = torch.as_tensor(m[i : i + chunk], dtype=torch.float32)
        dt = torch.as_tensor(det[i : i + chunk])
        out[i : i + chunk] = model(mt, dt).double().numpy()
    return out
