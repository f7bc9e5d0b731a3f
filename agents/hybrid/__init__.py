"""``hybrid-rts``: a learned correction on top of the tuned robust smoother ``rts-robust-tuned``.

:mod:`agents.hybrid.network` is the network and its features (the equations are there),
:mod:`agents.hybrid.agent` the agent, its checkpoints and its registration; the trainer is
:mod:`train.hybrid` (``kalpose train-hybrid``).
"""

from agents.hybrid.agent import (
    HYBRID_KIND,
    HYBRID_ROLE,
    HybridAgent,
    load_hybrid_net,
    make_hybrid,
    zero_hybrid,
)
from agents.hybrid.network import HybridConfig, HybridNet, apply_correction, hybrid_features

__all__ = [
    "HYBRID_KIND",
    "HYBRID_ROLE",
    "HybridAgent",
    "HybridConfig",
    "HybridNet",
    "apply_correction",
    "hybrid_features",
    "load_hybrid_net",
    "make_hybrid",
    "zero_hybrid",
]
