"""``deepkalpose-fused``: a learned bi-directional smoother (KalmanNet forward, RTSNet backward).

:mod:`agents.fused.network` holds the recursion and the network (the equations are there),
:mod:`agents.fused.agent` the agent, its checkpoints and its registration; the trainer is
:mod:`train.fused` (``kalpose train-fused``).
"""

from agents.fused.agent import FUSED_KIND, FUSED_ROLE, FusedAgent, load_fused_net, make_fused
from agents.fused.network import FusedConfig, FusedNet, Passes, fused_recursion, motion_from_model

__all__ = [
    "FUSED_KIND",
    "FUSED_ROLE",
    "FusedAgent",
    "FusedConfig",
    "FusedNet",
    "Passes",
    "fused_recursion",
    "load_fused_net",
    "make_fused",
    "motion_from_model",
]
