"""``hybrid-rts-rl-REWARD``: ``hybrid-rts`` fine-tuned by RL on a hit-or-miss reward (registration only).

The network, base smoother and loader are :mod:`agents.hybrid.agent`'s; only the weight set differs:
``agents/weights/[seedK/]SCENARIO_hybrid-rts-rl-iou3d.{json,safetensors}`` (trained by
:mod:`train.rl_hybrid`, ``kalpose finetune-rl-hybrid``: PPO on the 3D-IoU > 0.7 hit of each frame,
starting from the supervised ``hybrid-rts`` weights of the same training seed), or a run directory
(``checkpoint=RUN`` / ``--weights RUN``, holding ``hybrid-rts-rl-iou3d.json``).
"""

from __future__ import annotations

from typing import Any, Final

from agents.base import register_agent
from agents.hybrid.agent import HYBRID_ROLE, HybridAgent, make_hybrid

#: Rewards with an RL-tuned hybrid agent (KalPose-v0's hit-or-miss rewards).
RL_REWARDS: Final[tuple[str, ...]] = ("iou3d", "acc")


def rl_role(reward: str) -> str:
    """Weight-set role and agent name of the hybrid fine-tuned on ``reward``: ``hybrid-rts-rl-REWARD``."""
    if reward not in RL_REWARDS:
        raise ValueError(f"reward must be one of {RL_REWARDS}, got {reward!r}")
    return f"{HYBRID_ROLE}-rl-{reward}"


def _factory(role: str) -> Any:
    def make(**kw: Any) -> HybridAgent:
        return make_hybrid(role=role, **kw)

    return make


def _register() -> None:
    for reward in RL_REWARDS:
        register_agent(rl_role(reward), _factory(rl_role(reward)))


_register()
