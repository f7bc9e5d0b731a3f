"""Building blocks of the EDLKF network: the split-input GRU cell of the gain and the STFEM.

* :class:`SplitGRUCell` — PyTorch's GRU cell with its input split into a part known before the
  loop over T (projected once, batched) and a part computed per step.
* :class:`STFEM` — the spatio-temporal feature extraction module: a residual dilated temporal
  conv net over the whole window (centred, or causal for the online mode).

How they are wired into the filter is :class:`agents.edlkf.network.EDLKF`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from agents.edlkf.config import WINDOW_CHANNELS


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
