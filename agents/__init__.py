"""Agents that turn KalPose measurements into pose estimates; make them with :func:`make_agent`."""

from agents import deepkalpose as _deepkalpose  # noqa: F401
from agents import frame as _frame  # noqa: F401  (make_agent's frame= : the world-frame wrapper)
from agents import fused as _fused  # noqa: F401  (registers "deepkalpose-fused")
from agents import hybrid as _hybrid  # noqa: F401  (registers "hybrid-rts")
from agents import kalman as _kalman  # noqa: F401
from agents import raw as _raw  # noqa: F401  (registers "raw")
from agents import rl_tuned as _rl_tuned  # noqa: F401
from agents.base import Agent, PolicyPredictor, agent_names, make_agent, register_agent

__all__ = ["Agent", "PolicyPredictor", "agent_names", "make_agent", "register_agent"]
