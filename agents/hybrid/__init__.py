"""``hybrid-rts``: a learned correction on top of the tuned robust smoother ``rts-robust-tuned``.

:mod:`agents.hybrid.network` is the network and its features (the equations are there),
:mod:`agents.hybrid.agent` the agent, its checkpoints and its registration; the trainer is
:mod:`train.hybrid` (``kalpose train-hybrid``). :mod:`agents.hybrid.rl` registers the RL fine-tuned
weight sets (``hybrid-rts-rl-iou3d``, trained by :mod:`train.rl_hybrid`). :mod:`agents.hybrid.noise` is
``hybrid-rts-noise``: the same smoother given a learned per-frame error scale instead of corrected
(trainer :mod:`train.hybrid_noise`, ``kalpose train-hybrid-noise``).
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
from agents.hybrid.noise import NOISE_ROLE, NoiseAgent, NoiseNet, make_noise_agent
from agents.hybrid.rl import RL_REWARDS, rl_role

__all__ = [
    "HYBRID_KIND",
    "HYBRID_ROLE",
    "NOISE_ROLE",
    "RL_REWARDS",
    "HybridAgent",
    "HybridConfig",
    "HybridNet",
    "NoiseAgent",
    "NoiseNet",
    "apply_correction",
    "hybrid_features",
    "load_hybrid_net",
    "make_hybrid",
    "make_noise_agent",
    "rl_role",
    "zero_hybrid",
]
