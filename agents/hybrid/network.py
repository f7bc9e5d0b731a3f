r"""The hybrid smoother's network: a learned correction of a model-based smoother's output.

Given a window's measurements ``z`` (N, T, 4), detection mask ``m`` (N, T), the base smoother's
poses ``b`` (N, T, 4) (``rts-robust-tuned``) and, when known, the ego poses ``T_world_cam``, it
outputs::

    d_k      = max(b_z,k, 1 m)                                   depth of the base estimate
    φ_k      = features(z, m, b, T_world_cam)_k                  (:func:`hybrid_features`)
    δ        = head(BiGRU(embed(φ)))                             (N, T, 4), the last layer zero
    x̂_k      = b_k + [s_p d_k δ_x, s_p d_k δ_y, s_p d_k δ_z, s_ψ δ_ψ]   yaw wrapped to [-π, π)

The position correction is relative to depth (a monocular detector's errors, and the ARED metric,
scale with depth) with scale ``s_p``; the yaw correction has scale ``s_ψ`` (radians). The output
layer starts at exactly zero, so an untrained network returns the base smoother's poses bit for
bit: training can only start from the smoother and has to learn what it cannot model — depth
bias at range, the frames its Gaussian-mixture tails misjudge, the first and last frames of a
window where a smoother has one side only, ego turns.

Features per frame (all of them finite; missed frames carry zeros and ``m = 0``):

=================== ===================================================================
base pose           ``b_x / d``, ``b_y / d``, ``log(d) - 3``, ``sin b_ψ``, ``cos b_ψ``
measurement − base  ``m (z - b)_{x,y,z} / d`` clipped to ±1, ``m sin(z_ψ - b_ψ)``,
                    ``m (1 - cos(z_ψ - b_ψ))``
mask, place         ``m``, ``k / (T - 1)``
ego motion          camera yaw and position of frame k in frame 0's camera
                    (``T_world_cam[0]⁻¹ T_world_cam[k]``: yaw, x / 10, z / 10); zeros when the
                    ego poses are not given
=================== ===================================================================
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from kalpose_env.ego import relative_to_first
from kalpose_env.geometry import YAW, Z, wrap_angle
from kalpose_env.serial import config_from_dict, config_to_dict

FloatArray = npt.NDArray[np.float64]
#: Number of features per frame (the table of the module docstring).
N_FEATURES: Final[int] = 15


@dataclass(frozen=True)
class HybridConfig:
    """The network's shape and output scales (stored in every checkpoint)."""

    hidden: int = 64
    layers: int = 2
    pos_scale: float = 0.05
    yaw_scale: float = 0.2

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.layers < 1:
            raise ValueError(f"hidden and layers must be positive, got {self.hidden}, {self.layers}")
        if not (self.pos_scale > 0 and self.yaw_scale > 0):
            raise ValueError(f"pos_scale and yaw_scale must be > 0, got {self.pos_scale}, {self.yaw_scale}")

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: Any, source: str = "hybrid config") -> HybridConfig:
        return config_from_dict(cls, d, source)


def base_depth(base: FloatArray) -> FloatArray:
    """(N, T) depth the corrections are relative to: the base estimate's z, at least 1 m."""
    return np.clip(np.nan_to_num(base[..., Z], nan=20.0), 1.0, None)


def hybrid_features(
    meas: FloatArray,
    detected: npt.NDArray[np.bool_],
    base: FloatArray,
    T_world_cam: FloatArray | None = None,
) -> npt.NDArray[np.float32]:
    """(N, T, :data:`N_FEATURES`) network inputs (the module docstring's table)."""
    n, t, _ = base.shape
    d = base_depth(base)
    m = detected.astype(np.float64)
    res = np.where(detected[..., None], meas - base, 0.0)
    dyaw = wrap_angle(res[..., YAW])
    out = np.empty((n, t, N_FEATURES), dtype=np.float64)
    out[..., 0] = base[..., 0] / d
    out[..., 1] = base[..., 1] / d
    out[..., 2] = np.log(d) - 3.0
    out[..., 3] = np.sin(base[..., YAW])
    out[..., 4] = np.cos(base[..., YAW])
    out[..., 5:8] = np.clip(res[..., :3] / d[..., None], -1.0, 1.0)
    out[..., 8] = m * np.sin(dyaw)
    out[..., 9] = m * (1.0 - np.cos(dyaw))
    out[..., 10] = m
    out[..., 11] = np.arange(t) / max(t - 1, 1)
    if T_world_cam is None:
        out[..., 12:15] = 0.0
    else:
        rel = relative_to_first(T_world_cam)
        # camera k's optical axis (its z) seen in camera 0: the ego yaw since the window began
        out[..., 12] = np.arctan2(rel[..., 0, 2], rel[..., 2, 2])
        out[..., 13] = rel[..., 0, 3] / 10.0
        out[..., 14] = rel[..., 2, 3] / 10.0
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


class HybridNet(nn.Module):
    """``δ = head(BiGRU(embed(φ)))`` with the output layer initialised to zero (module docstring)."""

    def __init__(self, config: HybridConfig | None = None) -> None:
        super().__init__()
        self.config = config or HybridConfig()
        h = self.config.hidden
        self.embed = nn.Sequential(nn.Linear(N_FEATURES, h), nn.GELU())
        self.gru = nn.GRU(h, h, num_layers=self.config.layers, batch_first=True, bidirectional=True)
        self.mid = nn.Sequential(nn.Linear(2 * h, h), nn.GELU())
        self.out = nn.Linear(h, 4)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """(N, T, F) features -> (N, T, 4) raw corrections δ (before the scales)."""
        y, _ = self.gru(self.embed(feats))
        out: torch.Tensor = self.out(self.mid(y))
        return out


def correction_scales(config: HybridConfig, depth: torch.Tensor) -> torch.Tensor:
    """(N, T, 4) factors turning δ into pose corrections: ``s_p d`` for x, y, z and ``s_ψ`` for yaw."""
    pos = config.pos_scale * depth.unsqueeze(-1).expand(*depth.shape, 3)
    yaw = torch.full((*depth.shape, 1), config.yaw_scale, dtype=depth.dtype, device=depth.device)
    return torch.cat([pos, yaw], dim=-1)


def apply_correction(base: FloatArray, delta: npt.NDArray[np.float32], config: HybridConfig) -> FloatArray:
    """``x̂ = b + scales · δ`` in float64, yaw wrapped; δ = 0 returns ``base`` exactly."""
    depth = base_depth(base)
    out = np.array(base, dtype=np.float64, copy=True)
    dl = delta.astype(np.float64)
    out[..., :3] += config.pos_scale * depth[..., None] * dl[..., :3]
    moved = dl[..., YAW] != 0.0
    out[..., YAW] = np.where(
        moved, wrap_angle(out[..., YAW] + config.yaw_scale * dl[..., YAW]), out[..., YAW]
    )
    return out
