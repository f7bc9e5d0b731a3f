"""What an EDLKF is made of, as data: its :class:`EDLKFConfig` and its input :class:`Normalisation`.

Both are stored in every EDLKF checkpoint (JSON beside the weights) and checked when read, so a
checkpoint rebuilds the network it was trained as. The network itself is
:class:`agents.edlkf.network.EDLKF`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt

from agents.inputs import check_windows
from kalpose_env.geometry import TRANSLATION, YAW
from kalpose_env.serial import config_from_dict, config_to_dict

Context = Literal["window", "causal"]
Missed = Literal["mean", "skip"]
Init = Literal["zero", "first"]
Gain = Literal["full", "diagonal"]
CONTEXTS: Final[tuple[str, ...]] = ("window", "causal")
MISSED: Final[tuple[str, ...]] = ("mean", "skip")
INITS: Final[tuple[str, ...]] = ("zero", "first")
GAINS: Final[tuple[str, ...]] = ("full", "diagonal")
#: Features per pose difference: [Δx, Δy, Δz, sin Δθ, cos Δθ - 1].
FEAT_DIM: Final[int] = 5
#: Channels of the STFEM input: [x̃, ỹ, z̃, cos θ, sin θ] · mask, mask.
WINDOW_CHANNELS: Final[int] = 6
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
    gain: str = "full"
    """``full`` (paper: a 4×4 gain, every innovation reaches every axis) or ``diagonal`` (per-axis:
    axis i is updated from its own innovation only, so position innovations cannot leak into yaw)."""
    gain_bound: float = 0.0
    """0 (paper: the gain head's output is the gain, unbounded) or b > 0.5: bounded gains,
    ``K_ii = b·σ(z_ii)`` ∈ (0, b) on the diagonal and ``K_ij = b·tanh(z_ij)`` ∈ (−b, b) off it."""

    def __post_init__(self) -> None:
        for name, value, valid in (
            ("context", self.context, CONTEXTS),
            ("missed", self.missed, MISSED),
            ("init", self.init, INITS),
            ("gain", self.gain, GAINS),
        ):
            if value not in valid:
                raise ValueError(f"unknown EDLKF {name} {value!r}; valid: {', '.join(valid)}")
        if min(self.hidden, self.sfem_hidden, self.stfem_channels, self.sem_hidden) < 1:
            raise ValueError("EDLKF widths must be positive")
        if not (self.gain_bound == 0.0 or self.gain_bound > 0.5):
            raise ValueError(
                f"EDLKF gain_bound must be 0 (unbounded) or > 0.5 (the initial gain is 0.5), "
                f"got {self.gain_bound}"
            )

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "EDLKF config") -> EDLKFConfig:
        return config_from_dict(cls, d, source)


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
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "EDLKF normalisation") -> Normalisation:
        norm = config_from_dict(cls, d, source)
        if not all(s > 0 for s in (*norm.std, *norm.feat_scale)):
            raise ValueError(f"{source}: normalisation scales must be finite and positive: {d}")
        return norm

    @classmethod
    def fit(cls, meas: npt.ArrayLike, detected: npt.ArrayLike) -> Normalisation:
        """Statistics of measurements (N, T, 4) where ``detected`` (N, T)."""
        m, det = check_windows(meas, detected)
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
