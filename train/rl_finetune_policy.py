"""The actor and the critic of the RL fine-tuning (``kalpose finetune-rl``), as torchrl modules.

Actor — a Gaussian around the EDLKF estimate::

    a_k ~ N(μ_θ(o_0:k), diag σ²),   μ_θ = EDLKF estimate x̂_k,   σ = exp(log σ) (learned)

The filter's own recursion carries x̂_k (never the sampled a_k), so an action changes only its
own reward: the problem is a contextual bandit per frame and the right discount is γ = 0
(A_k = r_k − V(s_k)). During collection the actor steps the EDLKF one frame from the carry that the
env's primer declares; in the PPO update it replays each collected episode as a whole window
(:meth:`~agents.edlkf.EDLKF.forward`), which is exact back-propagation through the recursion.

Critic — an MLP on what the env shows at the frame (normalised measurement, cos/sin yaw, detected,
step fraction) predicting the frame's reward, V(s_k) = E[r_k].

``import torchrl`` switches multiprocessing to spawn: torchrl is imported inside the functions.
"""

from __future__ import annotations

from typing import Any, Final

import torch
from torch import Tensor, nn

from agents.edlkf import EDLKF

LOC_KEY: Final[str] = "loc"
SCALE_KEY: Final[str] = "scale"
VALUE_KEY: Final[str] = "state_value"


class GaussianEDLKF(nn.Module):
    """μ = the EDLKF estimate, σ = exp(log σ): ``(loc, scale)`` for a step or a whole episode.

    ``step`` mode (collection, tensordict batch ``[n_envs]``): one
    :meth:`~agents.edlkf.EDLKF.step_window` from the carry in the tensordict.
    ``episode`` mode (PPO update, batch ``[episodes, T]`` aligned so that column 0 is each
    episode's first step): :meth:`~agents.edlkf.EDLKF.forward` on the full window shown at the
    last step (the whole window in both contexts), i.e. exact BPTT through the recursion.
    """

    def __init__(self, edlkf: EDLKF, init_std: tuple[float, ...]) -> None:
        super().__init__()
        self.edlkf = edlkf
        self.log_std = nn.Parameter(torch.log(torch.tensor(init_std, dtype=torch.float32)))
        self.episode_mode = False

    def scale(self, like: Tensor) -> Tensor:
        return self.log_std.exp().expand_as(like)


def build_actor(net: GaussianEDLKF, action_spec: Any = None) -> Any:
    """A torchrl ``ProbabilisticActor`` (IndependentNormal) around :class:`GaussianEDLKF`."""
    from tensordict import TensorDictBase
    from tensordict.nn import TensorDictModuleBase
    from torchrl.modules import IndependentNormal, ProbabilisticActor

    from agents.torchrl_policy import CARRY_KEYS, IS_INIT_KEY, MASK_KEY, STEP_KEY, WINDOW_KEY, EDLKFModule

    step_module = EDLKFModule(net.edlkf)

    class LocScale(TensorDictModuleBase):
        def __init__(self) -> None:
            super().__init__()
            self.net = net
            self.in_keys = [WINDOW_KEY, MASK_KEY, STEP_KEY, IS_INIT_KEY, *CARRY_KEYS]
            nexts: list[Any] = [("next", k) for k in CARRY_KEYS]
            self.out_keys = [LOC_KEY, SCALE_KEY, *nexts]

        def forward(self, td: TensorDictBase) -> TensorDictBase:
            if net.episode_mode:
                init = td.get(IS_INIT_KEY).squeeze(-1).to(torch.bool)
                if td.batch_dims != 2 or not bool(init[:, 0].all()) or bool(init[:, 1:].any()):
                    raise ValueError("episode mode needs [episodes, T] batches that start at is_init")
                window = td.get(WINDOW_KEY)[:, -1].to(torch.float32)
                mask = td.get(MASK_KEY)[:, -1] > 0.5
                loc = net.edlkf(window, mask)
            else:
                with torch.no_grad():
                    step_module(td)
                loc = td.get("action").clone()
            td.set(LOC_KEY, loc)
            td.set(SCALE_KEY, net.scale(loc))
            return td

    return ProbabilisticActor(
        LocScale(),
        in_keys=[LOC_KEY, SCALE_KEY],
        out_keys=["action"],
        spec=action_spec,
        distribution_class=IndependentNormal,
        return_log_prob=True,
    )


class CriticNet(nn.Module):
    """V(s_k) from the frame's measurement, detection flag and step fraction (γ = 0: E[r_k])."""

    def __init__(self, edlkf: EDLKF, window: int, hidden: int = 64) -> None:
        super().__init__()
        self.mean: Tensor
        self.std: Tensor
        self.register_buffer("mean", torch.as_tensor(edlkf.norm.mean, dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(edlkf.norm.std, dtype=torch.float32).clone())
        self.window = window
        self.mlp = nn.Sequential(
            nn.Linear(7, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 1)
        )

    def forward(self, meas: Tensor, detected: Tensor, step: Tensor) -> Tensor:
        m = meas.to(torch.float32)
        d = detected.to(torch.float32)
        xyz = (m[..., :3] - self.mean) / self.std * d
        yaw = m[..., 3:4]
        feats = [xyz, torch.cos(yaw) * d, torch.sin(yaw) * d, d, step.to(torch.float32) / self.window]
        out: Tensor = self.mlp(torch.cat(feats, dim=-1))
        return out


def build_critic(critic: CriticNet) -> Any:
    from torchrl.modules import ValueOperator

    return ValueOperator(critic, in_keys=["measurement", "detected", "step"], out_keys=[VALUE_KEY])
