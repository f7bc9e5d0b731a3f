"""Tensor functions the EDLKF and the learned COB share: angle-aware pose ops, the paper loss,
initialisation from a generator and the parameter count.

``⊖`` (:func:`pose_diff`) is the pose difference with the yaw wrapped to [-π, π); the paper loss
is ``|Δx| + |Δy| + |Δz| + 1 - cos Δθ`` averaged over steps and batch.
"""

from __future__ import annotations

import math
from typing import Final

import torch
from torch import Tensor, nn

TWO_PI: Final[float] = 2.0 * math.pi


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
