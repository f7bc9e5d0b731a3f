r"""The fused smoother's network: a KalmanNet-style learned filter and an RTSNet-style learned smoother.

State per pose axis ``a`` of ``[x, y, z, θ]``: position ``p_a`` and, on a constant-velocity axis,
the displacement per frame ``u_a = v_a Δt`` (a random-walk axis has ``u_a ≡ 0``). In these units
the motion model of every axis is ``F = [[1, 1], [0, 1]]`` (``[1]`` on a random-walk axis) and
``H`` picks ``p``: the F and H of :class:`~kalpose_env.linear_gaussian.LinearGaussianModel`
exactly, and the constant-velocity model of the KITTI scenarios. F and H are known; the gains are
learned (KalmanNet and RTSNet, Revach et al. 2022, learn the gains instead of Q and R).

Forward pass (k = 0 … T − 1), with ``m_k`` the detection mask::

    x⁻_0     = [z_first, v₀ Δt]                  the first detected measurement, a learned velocity
    x⁻_k     = F x_{k−1}                          prior (k ≥ 1)
    e_k      = m_k · wrap(z_k − H x⁻_k)           innovation (yaw wrapped; 0 on a missed frame)
    x_k      = x⁻_k + K_k e_k,  K_k = [κ_p, κ_u] per axis,  κ_p ∈ (0, 1),  κ_u ∈ (−b, b)

Backward pass (k = T − 2 … 0), RTS with a learned gain (RTSNet)::

    x^s_{T−1} = x_{T−1}
    d_k       = x^s_{k+1} − x⁻_{k+1}                (yaw wrapped)
    x^s_k     = x_k + G_k d_k,   G_k = F⁻¹ (I − B_k),  B_k ∈ (−b, b)^{2×2} per axis

``G = F⁻¹ (I − B)`` is the RTS gain's own form: ``P_f Fᵀ P⁻¹_pred = F⁻¹ (I − Q P⁻¹_pred)``, so
``B`` plays ``Q P⁻¹_pred`` and ``B = 0`` is the smoother of a noiseless motion; the gains are
per axis (block diagonal), the shape of the true gains when the axes' noises are independent,
and no position innovation can leak into yaw.

Gains: ``κ`` from a GRU fed, per step, with KalmanNet's differences (observation difference
``z_k − z_{k−1}``, innovation ``e_k``, forward evolution ``p_{k−1} − p_{k−2}``, forward update
``p_{k−1} − p⁻_{k−1}``), the mask, the frames since the last detection and ``k / (T − 1)``;
``B`` from a second GRU run backward, fed with ``d_k``, the forward update ``x_k − x⁻_k`` at k,
both masks, ``k / (T − 1)`` and the forward GRU's state at k (it carries what the forward
covariance would). Differences are divided by per-axis scales (:attr:`FusedConfig.scales`) and
squashed with ``3 tanh(·/3)``. A missed frame gets no update (``e_k = 0``).

With ``depth_context`` (the mono scenarios, whose detector errors grow with depth) the position
scales are multiplied by ``d / ref_depth``, d the depth of the window's first detection, and both
GRUs also get ``log(d / ref_depth)``.

Everything runs relative to the window's first detected measurement (translation-equivariant
and float32-safe). :func:`fused_recursion` is the bare recursion with any :class:`GainSource`:
given the true Kalman / RTS gains it is the Kalman filter and the RTS smoother.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final, Protocol

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from agents.inputs import first_valid
from kalpose_env.geometry import DT, POSE_DIM, YAW
from kalpose_env.serial import config_from_dict, config_to_dict

#: Forward-GRU inputs per step: 4 differences × 4 axes, mask, frames since a detection, k / (T − 1).
N_FWD_IN: Final[int] = 4 * POSE_DIM + 3
#: Backward-GRU inputs per step (besides the forward GRU's state): d (p, u), forward update (p, u),
#: m_k, m_{k+1}, k / (T − 1).
N_BWD_IN: Final[int] = 4 * POSE_DIM + 3


@dataclass(frozen=True)
class FusedConfig:
    """Motion model, feature scales, network width and gain bounds (stored in every checkpoint)."""

    dt: float = DT
    #: Which of ``[x, y, z, θ]`` have a velocity (constant velocity) or none (random walk).
    cv_axes: tuple[bool, bool, bool, bool] = (True, True, True, True)
    #: Per-axis scale (m, rad) that differences are divided by before the GRUs.
    scales: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    hidden: int = 64
    #: Bound b of the velocity gains κ_u and of the backward terms B.
    gain_bound: float = 1.0
    #: Wrap the output yaw to [−π, π) (the linear-gaussian source keeps its yaw unwrapped).
    wrap_output: bool = True
    #: Monocular detectors: position scales grow with the window's depth d (its first detected z,
    #: at least 1 m) as ``scales · d / ref_depth``, and both GRUs also get ``log(d / ref_depth)``.
    depth_context: bool = False
    ref_depth: float = 20.0

    def __post_init__(self) -> None:
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt}")
        if len(self.cv_axes) != POSE_DIM or len(self.scales) != POSE_DIM:
            raise ValueError(f"cv_axes and scales need {POSE_DIM} entries, got {self.cv_axes}, {self.scales}")
        if not all(s > 0 and math.isfinite(s) for s in self.scales):
            raise ValueError(f"scales must be positive, got {self.scales}")
        if self.hidden < 1:
            raise ValueError(f"hidden must be positive, got {self.hidden}")
        if not self.gain_bound > 0:
            raise ValueError(f"gain_bound must be > 0, got {self.gain_bound}")
        if not (self.ref_depth > 0 and math.isfinite(self.ref_depth)):
            raise ValueError(f"ref_depth must be a positive number of metres, got {self.ref_depth}")

    @property
    def n_context(self) -> int:
        """Per-window inputs both GRUs get besides the per-step features (1 with depth_context)."""
        return 1 if self.depth_context else 0

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "fused config") -> FusedConfig:
        return config_from_dict(cls, d, source)


def motion_from_model(model: Any) -> tuple[float, tuple[bool, bool, bool, bool]]:
    """``(dt, cv_axes)`` of a linear model whose state is ``[p (4), velocities of some axes]``,
    ``F = [[I, Δt E], [0, I]]`` and ``H = [I_4 | 0]`` (the linear-gaussian source's).

    Raises:
        ValueError: F or H has another form (this network's motion model could not express it).
    """
    F = np.asarray(model.F, dtype=np.float64)
    H = np.asarray(model.H, dtype=np.float64)
    n = F.shape[0]
    if F.shape != (n, n) or H.shape != (POSE_DIM, n) or not np.array_equal(H[:, :POSE_DIM], np.eye(POSE_DIM)):
        raise ValueError(f"the model's H must be [I_4 | 0] with a square F, got F {F.shape}, H {H.shape}")
    E = F[:POSE_DIM, POSE_DIM:]
    cv = np.asarray(E.any(axis=1))
    dts = E[E != 0]
    if dts.size == 0 or not np.allclose(dts, dts[0]):
        raise ValueError("the model's F must be constant velocity with one dt on the velocity axes")
    dt = float(dts[0])
    want = np.eye(n)
    want[:POSE_DIM, POSE_DIM:] = E
    if (
        not np.allclose(F, want)
        or not np.array_equal(np.count_nonzero(E, axis=0), np.ones(n - POSE_DIM))
        or (int(cv.sum()) != n - POSE_DIM)
    ):
        raise ValueError("the model's F must be [[I, dt E], [0, I]] with one velocity per moving axis")
    order = np.argmax(E != 0, axis=0)
    if not np.all(np.diff(order) > 0):
        raise ValueError("the model's velocities must follow the order of their axes")
    return dt, (bool(cv[0]), bool(cv[1]), bool(cv[2]), bool(cv[3]))


def wrap_yaw_diff(d: torch.Tensor) -> torch.Tensor:
    """Differences (…, 4) with the yaw entry wrapped to [−π, π)."""
    yaw = torch.remainder(d[..., YAW] + math.pi, 2 * math.pi) - math.pi
    return torch.cat([d[..., :YAW], yaw.unsqueeze(-1), d[..., YAW + 1 :]], dim=-1)


@dataclass
class Passes:
    """Both passes of :func:`fused_recursion`, each (N, T, 4): filtered, prior and smoothed
    positions, filtered and smoothed displacements per frame (``u``)."""

    p_filt: torch.Tensor
    p_prior: torch.Tensor
    p_smooth: torch.Tensor
    u_filt: torch.Tensor
    u_smooth: torch.Tensor


class GainSource(Protocol):
    """Where :func:`fused_recursion` gets its gains: the GRUs of :class:`FusedNet`, or a table."""

    def start(self, n: int, t: int, like: torch.Tensor) -> None:
        """A new batch of ``n`` windows of ``t`` frames (reset any recurrent state)."""

    def forward_gain(self, k: int, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(κ_p, κ_u)``, each (N, 4), from the forward features (N, :data:`N_FWD_IN`)."""
        ...

    def backward_gain(self, k: int, feats: torch.Tensor) -> torch.Tensor:
        """``B_k`` (N, 4, 2, 2) from the backward features (N, :data:`N_BWD_IN`)."""
        ...


def _squash(x: torch.Tensor) -> torch.Tensor:
    return 3.0 * torch.tanh(x / 3.0)


def fused_recursion(
    z: torch.Tensor,
    m: torch.Tensor,
    p_init: torch.Tensor,
    u_init: torch.Tensor,
    cv: torch.Tensor,
    scales: torch.Tensor,
    gains: GainSource,
) -> Passes:
    """Run the forward and the backward pass of the module docstring.

    Args:
        z: measurements (N, T, 4), anything on missed frames (they are masked).
        m: detection mask (N, T), float or bool.
        p_init, u_init: the prior ``x⁻_0`` (N, 4) each; ``u_init`` is zeroed on random-walk axes.
        cv: (4,) 1 on constant-velocity axes, 0 on random-walk ones.
        scales: (4,) or (N, 4) the feature scales.
        gains: the gain source.
    """
    n, t, _ = z.shape
    mf = m.to(z.dtype)
    cvf = cv.to(z.dtype)
    s = scales.to(z.dtype)
    gains.start(n, t, z)
    last = max(t - 1, 1)
    p, u = p_init, u_init * cvf
    zero = torch.zeros_like(p_init)
    p_prev, pm_prev, p_prev2, z_prev = zero, zero, zero, zero
    since = torch.zeros(n, dtype=z.dtype, device=z.device)
    p_f, u_f, p_p, u_p = [], [], [], []
    for k in range(t):
        if k > 0:
            p, u = p + u * cvf, u
        mk = mf[:, k : k + 1]
        e = mk * wrap_yaw_diff(z[:, k] - p)
        mprev = mf[:, k - 1 : k] if k > 0 else torch.zeros_like(mk)
        f1 = mk * mprev * wrap_yaw_diff(z[:, k] - z_prev)
        f3 = wrap_yaw_diff(p_prev - p_prev2) if k > 1 else zero
        f4 = wrap_yaw_diff(p_prev - pm_prev) if k > 0 else zero
        place = torch.full((n, 1), k / last, dtype=z.dtype, device=z.device)
        feats = torch.cat(
            [
                _squash(f1 / s),
                _squash(e / s),
                _squash(f3 / s),
                _squash(f4 / s),
                mk,
                since[:, None] / t,
                place,
            ],
            dim=-1,
        )
        kp, ku = gains.forward_gain(k, feats)
        p_p.append(p)
        u_p.append(u)
        p_new = p + kp * e
        u_new = u + ku * e * cvf
        p_prev2, p_prev, pm_prev = p_prev, p_new, p
        p, u = p_new, u_new
        p_f.append(p)
        u_f.append(u)
        z_prev = torch.where(mk > 0, z[:, k], z_prev)
        since = torch.where(mk[:, 0] > 0, torch.zeros_like(since), since + 1)
    ps, us = p_f[-1], u_f[-1]
    p_s, u_s = [ps], [us]
    for k in range(t - 2, -1, -1):
        dp = wrap_yaw_diff(ps - p_p[k + 1])
        du = (us - u_p[k + 1]) * cvf
        upd_p = wrap_yaw_diff(p_f[k] - p_p[k])
        upd_u = (u_f[k] - u_p[k]) * cvf
        place = torch.full((n, 1), k / last, dtype=z.dtype, device=z.device)
        feats = torch.cat(
            [_squash(dp / s), _squash(du / s), _squash(upd_p / s), _squash(upd_u / s),
             mf[:, k : k + 1], mf[:, k + 1 : k + 2], place],
            dim=-1,
        )  # fmt: skip
        b = gains.backward_gain(k, feats)
        d = torch.stack([dp, du], dim=-1)  # (N, 4, 2)
        w = d - torch.einsum("naij,naj->nai", b, d)
        ps = p_f[k] + w[..., 0] - w[..., 1] * cvf
        us = u_f[k] + w[..., 1] * cvf
        p_s.append(ps)
        u_s.append(us)
    return Passes(
        p_filt=torch.stack(p_f, dim=1),
        p_prior=torch.stack(p_p, dim=1),
        p_smooth=torch.stack(p_s[::-1], dim=1),
        u_filt=torch.stack(u_f, dim=1),
        u_smooth=torch.stack(u_s[::-1], dim=1),
    )


def relative_to_first(
    z: npt.NDArray[np.float64], valid: npt.NDArray[np.bool_]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(z − first, first)``: windows (N, T, 4) relative to their first valid measurement (N, 4), in
    float64 (zeros on missed frames and for windows without one), so float32 loses nothing at 40 m."""
    first, _ = first_valid(z, valid)
    return (z - first[:, None]) * valid[..., None], first


def first_detected(z: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """(N, 4) the first detected measurement of each window (zeros where none is)."""
    mb = m > 0
    idx = torch.argmax(mb.to(torch.int64), dim=1)
    first = z[torch.arange(z.shape[0]), idx]
    return torch.where(mb.any(dim=1, keepdim=True), first, torch.zeros_like(first))


class FusedNet(nn.Module):
    """The learned gains of :func:`fused_recursion` (module docstring) and the learned ``v₀``."""

    cv: torch.Tensor
    scales: torch.Tensor

    def __init__(self, config: FusedConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or FusedConfig()
        h = cfg.hidden
        self.v0 = nn.Parameter(torch.zeros(POSE_DIM))
        c = cfg.n_context
        self.fwd_gru = nn.GRUCell(N_FWD_IN + c, h)
        self.fwd_head = nn.Linear(h, 2 * POSE_DIM)
        self.bwd_gru = nn.GRUCell(N_BWD_IN + c + h, h)
        self.bwd_head = nn.Linear(h, 4 * POSE_DIM)
        with torch.no_grad():  # start at κ_p = 0.5, κ_u = 0.1 b, B = 0: a plausible filter and smoother
            for head in (self.fwd_head, self.bwd_head):
                head.weight.mul_(0.1)
                head.bias.zero_()
            self.fwd_head.bias[POSE_DIM:] = math.atanh(0.1)
        self.register_buffer("cv", torch.tensor([float(c) for c in cfg.cv_axes]))
        self.register_buffer("scales", torch.tensor(cfg.scales))
        self._hf: torch.Tensor | None = None
        self._hb: torch.Tensor | None = None
        self._hf_seq: list[torch.Tensor] = []
        self._ctx: torch.Tensor | None = None

    # GainSource -----------------------------------------------------------------------------
    def start(self, n: int, t: int, like: torch.Tensor) -> None:
        self._hf = like.new_zeros(n, self.config.hidden)
        self._hb = like.new_zeros(n, self.config.hidden)
        self._hf_seq = []

    def _with_context(self, feats: torch.Tensor) -> torch.Tensor:
        return feats if self._ctx is None else torch.cat([feats, self._ctx], dim=-1)

    def forward_gain(self, k: int, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self._hf = self.fwd_gru(self._with_context(feats), self._hf)
        self._hf_seq.append(self._hf)
        out = self.fwd_head(self._hf)
        return torch.sigmoid(out[:, :POSE_DIM]), self.config.gain_bound * torch.tanh(out[:, POSE_DIM:])

    def backward_gain(self, k: int, feats: torch.Tensor) -> torch.Tensor:
        self._hb = self.bwd_gru(torch.cat([self._with_context(feats), self._hf_seq[k]], dim=-1), self._hb)
        b = self.config.gain_bound * torch.tanh(self.bwd_head(self._hb)).view(-1, POSE_DIM, 2, 2)
        keep = torch.ones(POSE_DIM, 2, 2, dtype=b.dtype, device=b.device)
        keep[:, 0, 1] = self.cv
        keep[:, 1, 0] = self.cv
        keep[:, 1, 1] = self.cv
        return b * keep

    # ----------------------------------------------------------------------------------------
    def forward(self, z: torch.Tensor, m: torch.Tensor, depth: torch.Tensor | None = None) -> Passes:
        """Both passes over windows ``z`` (N, T, 4) with mask ``m`` (N, T).

        ``depth`` (N,): the depth of each window's first detection when ``z`` is given relative to
        it (as the agent and the trainer do); None: ``z`` is absolute and the depth is read from it.
        """
        mf = m.to(z.dtype)
        origin = first_detected(z, mf)
        rel = (z - origin[:, None]) * mf[..., None]
        p0 = torch.zeros_like(origin)
        u0 = (self.v0 * self.config.dt).to(z.dtype).expand_as(origin)
        scales: torch.Tensor = self.scales
        self._ctx = None
        if self.config.depth_context:
            # the absolute depth: the agent and the trainer pass windows relative to their first
            # detection, so the origin's depth comes in ``depth`` (see :meth:`forward`'s argument)
            d = (depth if depth is not None else origin[:, 2]).clamp_min(1.0).to(z.dtype)
            ratio = (d / self.config.ref_depth)[:, None]
            grow = torch.cat([ratio.expand(-1, 3), torch.ones_like(ratio)], dim=-1)
            scales = self.scales.to(z.dtype) * grow
            self._ctx = torch.log(ratio)
        out = fused_recursion(rel, mf, p0, u0, self.cv, scales, self)
        shift = origin[:, None]
        return Passes(
            p_filt=out.p_filt + shift,
            p_prior=out.p_prior + shift,
            p_smooth=out.p_smooth + shift,
            u_filt=out.u_filt,
            u_smooth=out.u_smooth,
        )
