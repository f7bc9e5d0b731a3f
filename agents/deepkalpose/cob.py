"""The learned Conditional Output Block: a confidence network that weights the forward and the
backward EDLKF branch per frame, and its checkpoints.

The paper's empirical COB (keep the branch that starts nearer to the camera) is
:func:`kalpose_env.cob.empirical_cob`; :class:`LearnedCOB` is this project's learned alternative
(the paper's future work), trained with both branches frozen (``train/supervised.py``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agents.checkpoint import CheckpointError, load_state_into, load_tensors, save_tensors
from agents.edlkf.config import Normalisation
from agents.edlkf.ops import init_uniform, wrap
from agents.inputs import BoolArray, FloatArray, check_windows
from kalpose_env.cob import CobFn, end_depths

COB_KIND: Final[str] = "learned-cob"
COB_FEATURES: Final[int] = 22


@dataclass(frozen=True)
class CobConfig:
    """The learned COB network."""

    channels: int = 16
    """Width of its two conv layers."""
    per: str = "frame"
    """``frame`` (a weight per frame) or ``window`` (one weight per window, mean of the logits)."""

    def __post_init__(self) -> None:
        if self.per not in ("frame", "window"):
            raise ValueError(f"unknown COB granularity {self.per!r}; valid: frame, window")


class LearnedCOB(nn.Module):
    r"""A confidence network that weights the two branches, trained with the branches frozen.

    Per frame k, features (B, T, 22) from the two branches and the measurements, in the forward
    branch's normalised coordinates: x̂^f, x̂^b (x, y, z), x̂^b ⊖ x̂^f (x, y, z, sin, cos - 1),
    (x̂^f - r) and (x̂^b - r) on detected frames, the mask, k / (T - 1), the measured depth at the
    two window ends and the empirical COB's choice. Two kernel-3 convs (non-causal: the COB is
    offline) give a logit per frame; ``w = σ(logit)`` is the weight of the backward branch::

        x̂_k = x̂^f_k + w_k (x̂^b_k - x̂^f_k)            for x, y, z
        θ̂_k = θ^f_k + w_k wrap(θ^b_k - θ^f_k)         (interpolation along the short arc)

    With ``per="window"`` the logits are averaged over the window first (one weight per window).
    """

    norm_mean: Tensor
    norm_std: Tensor

    def __init__(self, config: CobConfig | None = None, norm: Normalisation | None = None) -> None:
        super().__init__()
        self.config = cfg = config or CobConfig()
        self.norm = norm or Normalisation()
        self.register_buffer("norm_mean", torch.tensor(self.norm.mean, dtype=torch.float32))
        self.register_buffer("norm_std", torch.tensor(self.norm.std, dtype=torch.float32))
        self.conv1 = nn.Conv1d(COB_FEATURES, cfg.channels, 3, padding=1)
        self.conv2 = nn.Conv1d(cfg.channels, cfg.channels, 3, padding=1)
        self.head = nn.Conv1d(cfg.channels, 1, 1)
        init_uniform(self, torch.Generator().manual_seed(0))

    def reset_parameters(self, generator: torch.Generator) -> None:
        init_uniform(self, generator)

    def features(self, fwd: Tensor, bwd: Tensor, meas: Tensor, det: Tensor) -> Tensor:
        """The (B, T, 22) input described in the class docstring (inputs physical)."""
        b, t, _ = fwd.shape
        m = det.to(fwd.dtype).unsqueeze(-1)
        fn = (fwd[..., :3] - self.norm_mean) / self.norm_std
        bn = (bwd[..., :3] - self.norm_mean) / self.norm_std
        rn = (meas[..., :3] - self.norm_mean) / self.norm_std
        dyaw = wrap(bwd[..., 3:] - fwd[..., 3:])
        z_first, z_last = (torch.as_tensor(a, dtype=fwd.dtype) for a in end_depths(meas.numpy(), det.numpy()))
        zf = torch.where(torch.isfinite(z_first), z_first, torch.zeros_like(z_first))
        zl = torch.where(torch.isfinite(z_last), z_last, torch.zeros_like(z_last))
        zs = torch.stack([zf, zl], dim=-1).sub(self.norm_mean[2]).div(self.norm_std[2])
        emp = (z_last < z_first).to(fwd.dtype)
        pos = torch.linspace(0.0, 1.0, t, dtype=fwd.dtype).view(1, t, 1).expand(b, t, 1)
        return torch.cat(
            [
                fn,
                bn,
                bn - fn,
                torch.sin(dyaw),
                torch.cos(dyaw) - 1.0,
                (fn - rn) * m,
                (bn - rn) * m,
                m,
                pos,
                zs.unsqueeze(1).expand(b, t, 2),
                emp.view(b, 1, 1).expand(b, t, 1),
            ],
            dim=-1,
        )

    def weights(self, fwd: Tensor, bwd: Tensor, meas: Tensor, det: Tensor) -> Tensor:
        """Backward-branch weights w (B, T) in [0, 1]."""
        h = self.features(fwd, bwd, meas, det).transpose(1, 2)
        h = F.relu(self.conv1(h))
        h = F.relu(self.conv2(h))
        logit = self.head(h)[:, 0]
        if self.config.per == "window":
            logit = logit.mean(dim=1, keepdim=True).expand_as(logit)
        return torch.sigmoid(logit)

    def forward(self, fwd: Tensor, bwd: Tensor, meas: Tensor, det: Tensor) -> tuple[Tensor, Tensor]:
        """``(combined (B, T, 4), w (B, T))`` for physical branch outputs and measurements."""
        w = self.weights(fwd, bwd, meas, det)
        wu = w.unsqueeze(-1)
        xyz = fwd[..., :3] + wu * (bwd[..., :3] - fwd[..., :3])
        yaw = wrap(fwd[..., 3:] + wu * wrap(bwd[..., 3:] - fwd[..., 3:]))
        return torch.cat([xyz, yaw], dim=-1), w

    def as_cob(self) -> CobFn:
        """This network as a numpy :data:`~kalpose_env.cob.CobFn` (``choice`` = mean weight)."""

        @torch.no_grad()
        def cob(
            forward: FloatArray, backward: FloatArray, meas: FloatArray, detected: BoolArray
        ) -> tuple[FloatArray, FloatArray]:
            m, det = check_windows(meas, detected)
            f = torch.as_tensor(np.asarray(forward), dtype=torch.float32)
            b = torch.as_tensor(np.asarray(backward), dtype=torch.float32)
            comb, w = self(f, b, torch.as_tensor(m, dtype=torch.float32), torch.as_tensor(det))
            return comb.double().numpy(), w.double().mean(dim=1).numpy()

        return cob


def save_cob(path: str | Path, model: LearnedCOB, **meta: Any) -> Path:
    """Write a learned COB checkpoint."""
    return save_tensors(
        path,
        dict(model.state_dict()),
        COB_KIND,
        {"config": asdict(model.config), "normalisation": model.norm.to_dict(), **meta},
    )


def load_cob(path: str | Path) -> tuple[LearnedCOB, dict[str, Any]]:
    """Read a learned COB checkpoint (eval mode)."""
    tensors, meta = load_tensors(path, kind=COB_KIND)
    try:
        cfg = CobConfig(**dict(meta["config"]))
        norm = Normalisation.from_dict(dict(meta["normalisation"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad COB config in the JSON: {exc}") from exc
    model = LearnedCOB(cfg, norm)
    load_state_into(model, tensors, str(path))
    model.eval()
    return model, meta
