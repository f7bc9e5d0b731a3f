"""``deepkalpose-fused``: the learned bi-directional smoother of :mod:`agents.fused.network`.

It filters each window forward with learned Kalman gains and smooths it backward with a learned
RTS gain applied to the forward posteriors and priors (RTSNet), so every frame fuses both
directions — unlike ``deepkalpose``, whose COB keeps one branch per window.

Shipped for ``linear-gaussian`` and ``kitti-mono``, training seeds 0, 1, 2.
Weights: ``agents/weights/SCENARIO_fused.{json,safetensors}`` (training seed 0),
``agents/weights/seedK/…`` (seed K), or a training run (``checkpoint=RUN`` / ``--weights RUN``,
``kalpose train-fused --out RUN``). The checkpoint records the motion model (Δt and which axes have
a velocity); a ``model=`` passed to the factory (``kalpose compare`` passes the scenario's true model
on linear-gaussian) must have that motion, else the factory refuses it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Final

import numpy as np
import torch

from agents.base import Agent, BoolArray, FloatArray, register_agent
from agents.checkpoint import CheckpointError, load_state_into, load_tensors
from agents.deepkalpose.shipped import role_path, shipped_seeds
from agents.fused.network import FusedConfig, FusedNet, motion_from_model, relative_to_first
from agents.inputs import check_windows
from kalpose_env.geometry import YAW, wrap_angle

#: Checkpoint kind and weight-set role of the fused network.
FUSED_KIND: Final[str] = "deepkalpose-fused"
FUSED_ROLE: Final[str] = "fused"
#: Windows per network call at inference (bounds memory on large datasets).
_CHUNK: Final[int] = 4096


class FusedAgent(Agent):
    """A :class:`FusedNet` as an agent: smoothed poses of whole windows (module docstring)."""

    def __init__(self, net: FusedNet, meta: dict[str, Any] | None = None, source: str = "untrained") -> None:
        self.net = net.eval()
        self.meta = meta or {}
        self.source = source

    @property
    def config(self) -> FusedConfig:
        return self.net.config

    def passes(self, meas: FloatArray, detected: BoolArray) -> tuple[FloatArray, FloatArray]:
        """Filtered (forward pass) and smoothed positions, each (N, T, 4), float64."""
        z, valid = check_windows(meas, detected)
        rel64, first = relative_to_first(z, valid)
        rel = rel64.astype(np.float32)
        depth = torch.from_numpy(first[:, 2].astype(np.float32))
        filt = np.empty_like(z)
        smooth = np.empty_like(z)
        with torch.no_grad():
            for lo in range(0, len(z), _CHUNK):
                zc, mc = torch.from_numpy(rel[lo : lo + _CHUNK]), torch.from_numpy(valid[lo : lo + _CHUNK])
                out = self.net(zc, mc, depth[lo : lo + _CHUNK])
                filt[lo : lo + _CHUNK] = out.p_filt.numpy()
                smooth[lo : lo + _CHUNK] = out.p_smooth.numpy()
        filt += first[:, None]
        smooth += first[:, None]
        if self.config.wrap_output:
            filt[..., YAW] = wrap_angle(filt[..., YAW])
            smooth[..., YAW] = wrap_angle(smooth[..., YAW])
        return filt, smooth

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        """Smoothed poses (N, T, 4): both passes fused per frame."""
        return self.passes(meas, detected)[1]

    def training_cost(self) -> dict[str, Any] | None:
        """Wall time and frames of the training (noise draws included)."""
        cost = self.meta.get("training", {}).get("cost")
        return dict(cost) if isinstance(cost, dict) else None


def load_fused_net(path: str | Path) -> tuple[FusedNet, dict[str, Any]]:
    """The network and metadata of a fused checkpoint, verified."""
    tensors, meta = load_tensors(path, FUSED_KIND)
    raw = meta.get("config")
    if not isinstance(raw, dict):
        raise CheckpointError(f"{path}: the checkpoint has no network config")
    try:
        cfg = FusedConfig.from_dict(raw, f"{path}: config")
    except (TypeError, ValueError) as exc:
        raise CheckpointError(str(exc)) from exc
    net = FusedNet(cfg)
    load_state_into(net, tensors, str(path))
    return net, meta


def check_model(config: FusedConfig, model: Any, source: str) -> None:
    """Refuse a ``model`` whose motion (Δt, velocity axes) is not the one the network was trained with."""
    if model is None or not hasattr(model, "F"):
        return
    dt, cv = motion_from_model(model)
    if not np.isclose(dt, config.dt) or tuple(cv) != tuple(config.cv_axes):
        raise ValueError(
            f"{source} was trained with dt {config.dt} s and velocity axes {list(config.cv_axes)}, "
            f"the given model has dt {dt} s and {list(cv)}"
        )


def make_fused(
    scenario: str | None = None,
    checkpoint: str | Path | None = None,
    train_seed: int = 0,
    model: Any = None,
    **_: Any,
) -> FusedAgent:
    """``deepkalpose-fused`` from shipped weights (``scenario``, ``train_seed``) or ``checkpoint``."""
    path = role_path(FUSED_ROLE, scenario, checkpoint, train_seed)
    net, meta = load_fused_net(path)
    check_model(net.config, model, str(path))
    agent = FusedAgent(net, meta, str(path))
    agent.train_seed = int(meta.get("train_seed", train_seed))
    agent.train_seeds = [] if checkpoint is not None else shipped_seeds(scenario, [FUSED_ROLE])
    return agent


def _register() -> None:
    register_agent("deepkalpose-fused", make_fused)


_register()
