"""Agents that turn KalPose measurements into pose estimates; make them with :func:`make_agent`.

The torch-free agents (``raw``, the Kalman filters and RTS smoothers, the robust smoothers, the
world-frame wrapper) register on import; the learned and RL agents (DeepKalPose / EDLKF, the fused
and hybrid networks, the RL tuners: torch, SB3, torchrl) register when an agent not registered yet
is first asked for (:func:`agents.base.register_lazy_module`): a model-based agent never imports torch.
"""

from agents import frame as _frame  # noqa: F401  (make_agent's frame= : the world-frame wrapper)
from agents import kalman as _kalman  # noqa: F401
from agents import raw as _raw  # noqa: F401  (registers "raw")
from agents.base import (
    Agent,
    PolicyPredictor,
    agent_names,
    load_lazy_agents,
    make_agent,
    register_agent,
    register_lazy_module,
)

for _module in ("agents.deepkalpose", "agents.fused", "agents.hybrid", "agents.rl_tuned"):
    register_lazy_module(_module)

__all__ = ["Agent", "PolicyPredictor", "agent_names", "load_lazy_agents", "make_agent", "register_agent"]
