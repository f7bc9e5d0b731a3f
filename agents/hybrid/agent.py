"""``hybrid-rts``: the robust model-based smoother plus a learned correction (:mod:`agents.hybrid.network`).

The agent runs ``rts-robust-tuned`` — fitted on the training scenario's subtrain windows exactly as
when it was trained, in the world frame by default (:data:`agents.frame.DEFAULT_FRAMES`) — and adds
the network's correction, computed from camera-frame measurements, the smoother's camera-frame
poses and the window's ego motion. Without ego poses (``estimate_arrays``) the base runs in the
camera frame and the ego features are zero.

Weights: ``agents/weights/SCENARIO_hybrid-rts.{json,safetensors}`` (training seed 0),
``agents/weights/seedK/…`` (seed K), or a training run (``checkpoint=RUN`` / ``--weights RUN``,
``kalpose train-hybrid --out RUN``). The checkpoint records a fingerprint of the base smoother's
fit; a base that fits to other numbers (changed code or data) gives a warning, because the network
learned to correct that smoother and no other.
"""

from __future__ import annotations

import hashlib
import warnings
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch

from agents.base import Agent, BoolArray, FloatArray, register_agent
from agents.checkpoint import CheckpointError, load_state_into, load_tensors
from agents.deepkalpose.shipped import role_path, shipped_seeds
from agents.hybrid.network import HybridConfig, HybridNet, apply_correction, hybrid_features
from agents.inputs import check_windows
from agents.kalman.robust_agent import RobustAgent, make_robust
from agents.kalman.robust_model import RobustModel
from kalpose_env.windows import scenario_windows

#: Checkpoint kind and weight-set role of the hybrid network.
HYBRID_KIND: Final[str] = "hybrid-rts"
HYBRID_ROLE: Final[str] = "hybrid-rts"
#: Windows per network call at inference (bounds memory on large datasets).
_CHUNK: Final[int] = 4096


def model_fingerprint(model: RobustModel) -> str:
    """SHA-256 (16 hex digits) of a robust fit's numbers, rounded to 6 significant digits."""
    parts = [model.centres, model.sigma, model.bias, model.rho, model.q, model.init_var]
    flat = np.concatenate([np.asarray(p, dtype=np.float64).ravel() for p in parts])
    text = ",".join(f"{v:.6g}" for v in flat)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class HybridAgent(Agent):
    """``rts-robust-tuned`` corrected by a :class:`HybridNet` (module docstring)."""

    def __init__(self, net: HybridNet, base: RobustAgent, meta: dict[str, Any], source: str) -> None:
        self.net = net.eval()
        self.base = base
        self.meta = meta
        self.source = source
        self._checked: set[bool] = set()

    @property
    def config(self) -> HybridConfig:
        return self.net.config

    def _check_base(self, world: bool) -> None:
        if world in self._checked:
            return
        self._checked.add(world)
        key = "fingerprint_world" if world else "fingerprint_camera"
        want = self.meta.get("base", {}).get(key)
        if want is None:
            return
        got = model_fingerprint(self.base.world_model if world else self.base.model)
        if got != want:
            warnings.warn(
                f"{self.source}: the base smoother fits to other numbers than when this network was "
                f"trained (fingerprint {got}, checkpoint {want}); its corrections may not fit",
                RuntimeWarning,
                stacklevel=3,
            )

    def correct(
        self, meas: FloatArray, detected: BoolArray, base: FloatArray, T_world_cam: FloatArray | None
    ) -> FloatArray:
        """The base poses (N, T, 4) with the network's correction added."""
        feats = hybrid_features(meas, detected, base, T_world_cam)
        delta = np.zeros((*feats.shape[:2], 4), dtype=np.float32)
        with torch.no_grad():
            for lo in range(0, len(feats), _CHUNK):
                delta[lo : lo + _CHUNK] = self.net(torch.from_numpy(feats[lo : lo + _CHUNK])).numpy()
        return apply_correction(base, delta, self.config)

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        """No ego poses: the camera-frame base smoother, corrected (ego features zero)."""
        z, valid = check_windows(meas, detected)
        self._check_base(False)
        return self.correct(z, valid, self.base.estimate_arrays(z, valid), None)

    def estimate_world_frame(
        self, meas: FloatArray, detected: BoolArray, T_world_cam: FloatArray
    ) -> FloatArray:
        """The world-frame base smoother (what it was trained on), corrected in the camera frame."""
        self._check_base(True)
        base = self.base.estimate_world_frame(meas, detected, T_world_cam)
        return self.correct(meas, detected, base, np.asarray(T_world_cam, dtype=np.float64))

    def training_cost(self) -> dict[str, Any] | None:
        """Wall time and frames of the training (base fit and noise draws included)."""
        cost = self.meta.get("training", {}).get("cost")
        return dict(cost) if isinstance(cost, dict) else None


def load_hybrid_net(path: str | Path) -> tuple[HybridNet, dict[str, Any]]:
    """The network and metadata of a hybrid checkpoint, verified."""
    tensors, meta = load_tensors(path, HYBRID_KIND)
    try:
        cfg = HybridConfig.from_dict(meta.get("config"), f"{path}: config")
    except (TypeError, ValueError) as exc:
        raise CheckpointError(str(exc)) from exc
    net = HybridNet(cfg)
    load_state_into(net, tensors, str(path))
    return net, meta


def make_hybrid(
    scenario: str | None = None,
    checkpoint: str | Path | None = None,
    train_seed: int = 0,
    role: str = HYBRID_ROLE,
    **_: Any,
) -> HybridAgent:
    """``hybrid-rts`` from shipped weights (``scenario``, ``train_seed``) or ``checkpoint``; ``role``
    names another weight set of the same network (``hybrid-rts-rl-iou3d``: :mod:`agents.hybrid.rl`).

    The base smoother is fitted on the subtrain windows of the scenario the network was trained on
    (its checkpoint's ``scenario``, and ``detections`` directory for a file-detector scenario),
    whatever scenario it is then scored on: base and network are one model, trained together.
    """
    path = role_path(role, scenario, checkpoint, train_seed)
    net, meta = load_hybrid_net(path)
    trained_on = str(meta.get("scenario") or scenario)
    det = meta.get("detections")
    fit_on = scenario_windows(trained_on, "subtrain", detections=det) if det else None
    agent = HybridAgent(net, make_robust(smoother=True, scenario=trained_on, train=fit_on), meta, str(path))
    agent.train_seed = int(meta.get("train_seed", train_seed))
    agent.train_seeds = [] if checkpoint is not None else shipped_seeds(scenario, [role])
    return agent


def zero_hybrid(scenario: str, config: HybridConfig | None = None) -> HybridAgent:
    """An untrained hybrid (zero correction): exactly ``rts-robust-tuned``."""
    return HybridAgent(HybridNet(config), make_robust(smoother=True, scenario=scenario), {}, "untrained")


def _register() -> None:
    register_agent("hybrid-rts", make_hybrid)


_register()
