"""Train an RL noise tuner with the algorithm its :class:`~train.rl_common.Args` names (``kalpose tune-rl``).

``ppo`` and ``recurrent-ppo`` train with stable-baselines3 (:mod:`train.rl_sb3`), ``torchrl-ppo``
with torchrl and a recurrent actor (:mod:`train.rl_torchrl`); both write the same outputs (model,
JSON sidecar, learning curve) and return the same training summary.
"""

from __future__ import annotations

from typing import Any

from train.rl_common import Args, check_args


def run(args: Args) -> dict[str, Any]:
    """Train with the algorithm of ``args``; returns the training summary (also in the JSON sidecar)."""
    check_args(args)
    if args.algo == "torchrl-ppo":
        from train.rl_torchrl import train_torchrl

        return train_torchrl(args)
    from train.rl_sb3 import train_sb3

    return train_sb3(args)
