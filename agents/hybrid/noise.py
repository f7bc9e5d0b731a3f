r"""``hybrid-rts-noise``: ``rts-robust-tuned`` with a learned per-frame error scale (a learned noise model).

``hybrid-rts`` corrects the smoother's *output*; this agent changes its *input*: a network predicts
how badly the detector measured each frame, and the robust smoother
(:func:`~agents.kalman.robust_model.estimate_robust`) weighs the frame accordingly::

    φ_k   = noise_features(m, b, cover, trunc)_k        (table below; no measurement residual)
    s_k   = clip(head(BiGRU(embed(φ)))_k + b, −1, 1.5)  the last layer and the level b zero at the start
    R_k   = (e^{s_k} σ(d_k))²                           every axis's fitted std σ(d) scaled by e^{s_k}

and the smoother runs as ``rts-robust-tuned`` does (AR(1) errors, heavy-tail EM on the errors
normalised by the scaled stds, depth bias, yaw clean-up, world frame). An untrained network
(``s = 0``) is ``rts-robust-tuned`` exactly.

Why it can know more than the smoother: a monocular detector errs more on occluded cars (the
mono detector's error scale ×1.3 / ×1.8 at KITTI occlusion 1 / 2), the smoother has no notion of
occlusion, and occlusion shows in the frame — in the nearer detections that cover the car's image
box (:func:`kalpose_env.scene_context.window_cover`) and in the detector missing the car nearby in
time. A smoother told the true occlusion scale reaches kitti-mono subval ARED 2.42 % against its
2.49 % (``benchmarks/noise_ablation.py``).

Why the features hold no residual ``z − b``: the scale must be the frame's *prior* error scale.
A network shown the residual learns the error's size after the fact, and a smoother given that as
R down-weights every frame whose measurement disagrees — counting the same evidence twice, on top
of the tail EM that already reads the residuals (an exploratory run, not shipped: kitti-mono
subval ARED 2.62 %).

Training (:mod:`train.hybrid_noise`) maximises the likelihood of the true errors under the robust
model's own tail mixture with the predicted core scale (``e = z − gt`` on x, y, z, the depth bias
removed, ``r = e / σ(d)``)::

    −log p(r_k) = −log[(1 − p) N(r_k; 0, e^{2s_k} I₃) + p N(r_k; 0, (c e^{s_k})² I₃)]

with the tail probability ``p`` and scale ``c`` of the fitted robust model, so the tail is left to
the EM and the network learns the core scale only. The level ``b`` (a constant added to every
``s``) is then chosen on held-out windows for the smoothed score: the likelihood's optimum is not
the smoother's (the base's stds are fitted low, and a constant ×1.1–1.2 alone moves its ARED).

Features per frame (missed frames: zeros and ``m = 0``):

=================== ===================================================================
base depth, bearing ``log(d) − 3``, ``b_x / d``, ``b_y / d`` of the base smoother's pose
mask, place         ``m``, ``k / (T − 1)``
scene               ``cover_k`` (covered fraction of the image box by nearer detections),
                    ``trunc_k`` (share of the box outside the image), both at the measured pose
score (``score``    the detector's confidence of the detection (``ds.score``), standardised by
config switch)      its training mean and std (:class:`NoiseConfig`)
=================== ===================================================================

Why the score: a detector's confidence is the one output that tells how sure the detector itself
was. A real detector's falls for occluded, truncated and distant cars, and detectors that predict
their own localisation quality (an IoU or depth-uncertainty branch) lower it for poorly localised
boxes. The simulated mono detector's score (:func:`kalpose_env.simulated_detections.track_scores`,
the one its result files carry) is built that way by assumption. Its logit falls by 0.7 per
occlusion level and by 10 per unit of relative position error, with logit noise of 1σ = 0.5. So
on the mono scenarios the score carries both occlusion, which the cover sees only partly, and the
frame's own error. That second part is an assumption of the simulator, not a measured property of
a monocular detector: ``benchmarks/score_sensitivity.py`` compares the score's correlations with
a real detector's and retrains the agent with weaker score models.

Scene features need the frame's other detections, so they come from a windows dataset
(``estimate(ds)``, ``kalpose compare``); bare measurements (``estimate_arrays``, env steps) have no
scene and get ``cover = 0``, and no score (its training mean).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import torch
from torch import nn

from agents.base import Agent, BoolArray, Direction, FloatArray, register_agent
from agents.checkpoint import CheckpointError, load_state_into, load_tensors
from agents.deepkalpose.shipped import role_path, shipped_seeds
from agents.hybrid.network import base_depth
from agents.inputs import check_windows
from agents.kalman.robust_agent import RobustAgent, make_robust
from agents.kalman.robust_model import estimate_robust
from kalpose_env.scene_context import MEAN_CAR_DIMS, window_cover
from kalpose_env.scenes.camera import project_boxes
from kalpose_env.serial import config_from_dict, config_to_dict
from kalpose_env.windows import WindowsDataset, scenario_windows

logger = logging.getLogger(__name__)

#: Checkpoint kind and weight-set role.
NOISE_KIND: Final[str] = "hybrid-rts-noise"
NOISE_ROLE: Final[str] = "hybrid-rts-noise"
#: Number of features per frame (the module docstring's table).
N_NOISE_FEATURES: Final[int] = 7
#: Bounds of the log error scale s (a frame weighed between e^-1 and e^1.5 of the fitted std).
LOG_SCALE_RANGE: Final[tuple[float, float]] = (-1.0, 1.5)
_CHUNK: Final[int] = 4096


@dataclass(frozen=True)
class NoiseConfig:
    """The network's shape (stored in every checkpoint)."""

    hidden: int = 64
    layers: int = 2
    #: read the detector's confidence (``ds.score``) as an eighth feature
    score: bool = False
    #: mean and std of the score over the training detections (the feature is standardised by them)
    score_mean: float = 0.0
    score_std: float = 1.0

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.layers < 1:
            raise ValueError(f"hidden and layers must be positive, got {self.hidden}, {self.layers}")
        if not (np.isfinite(self.score_mean) and np.isfinite(self.score_std) and self.score_std > 0):
            raise ValueError(
                f"score_mean must be finite and score_std finite and > 0: {self.score_mean}, {self.score_std}"
            )

    @property
    def n_features(self) -> int:
        """Features per frame: :data:`N_NOISE_FEATURES`, one more with the score."""
        return N_NOISE_FEATURES + int(self.score)

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: Any, source: str = "noise config") -> NoiseConfig:
        return config_from_dict(cls, d, source)


def measured_truncation(meas: FloatArray, detected: BoolArray) -> FloatArray:
    """(N, T) share of each detection's image box (mean car size at the measured pose) outside the
    image; 0 for missed frames or boxes at or behind the camera."""
    out = np.zeros(detected.shape, dtype=np.float64)
    ok = detected & (meas[..., 2] > 0.5)
    if ok.any():
        pose = meas[ok]
        dims = np.ascontiguousarray(np.broadcast_to(np.asarray(MEAN_CAR_DIMS), (len(pose), 3)))
        out[ok] = project_boxes(pose, dims)[2]
    return out


def scene_of(ds: WindowsDataset) -> tuple[FloatArray, FloatArray]:
    """``(cover, trunc)`` (N, T) of a windows dataset (module docstring)."""
    z, valid = check_windows(ds.meas, ds.detected)
    return window_cover(ds), measured_truncation(z, valid)


def noise_features(
    detected: BoolArray,
    base: FloatArray,
    cover: FloatArray,
    trunc: FloatArray,
    score: npt.ArrayLike | None = None,
    config: NoiseConfig | None = None,
) -> npt.NDArray[np.float32]:
    """(N, T, ``config.n_features``) network inputs (the module docstring's table); ``score``
    (N, T) is read when ``config.score`` (not given: the training mean, a standardised 0)."""
    cfg = config or NoiseConfig()
    n, t, _ = base.shape
    d = base_depth(base)
    m = detected.astype(np.float64)
    out = np.empty((n, t, cfg.n_features), dtype=np.float64)
    out[..., 0] = np.log(d) - 3.0
    out[..., 1] = base[..., 0] / d
    out[..., 2] = base[..., 1] / d
    out[..., 3] = m
    out[..., 4] = np.arange(t) / max(t - 1, 1)
    out[..., 5] = m * cover
    out[..., 6] = m * trunc
    if cfg.score:
        sc = (
            np.zeros((n, t))
            if score is None
            else (np.asarray(score, np.float64) - cfg.score_mean) / cfg.score_std
        )
        out[..., 7] = m * sc
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


class NoiseNet(nn.Module):
    """``s = clip(head(BiGRU(embed(φ))) + b, −1, 1.5)``, the output layer and the level ``b`` zero."""

    def __init__(self, config: NoiseConfig | None = None) -> None:
        super().__init__()
        self.config = config or NoiseConfig()
        h = self.config.hidden
        self.embed = nn.Sequential(nn.Linear(self.config.n_features, h), nn.GELU())
        self.gru = nn.GRU(h, h, num_layers=self.config.layers, batch_first=True, bidirectional=True)
        self.mid = nn.Sequential(nn.Linear(2 * h, h), nn.GELU())
        self.out = nn.Linear(h, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        #: the level b added to every log scale, chosen after training on held-out windows
        self.level: torch.Tensor
        self.register_buffer("level", torch.zeros(()))

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        """(N, T, F) features -> (N, T) log error scales s (the level included)."""
        y, _ = self.gru(self.embed(feats))
        s: torch.Tensor = self.out(self.mid(y))[..., 0] + self.level
        return s.clamp(*LOG_SCALE_RANGE)


def predict_log_scale(net: NoiseNet, feats: npt.NDArray[np.float32]) -> FloatArray:
    """(N, T) log scales of features (N, T, F), in chunks, without gradients."""
    out = np.zeros(feats.shape[:2], dtype=np.float64)
    net.eval()
    with torch.no_grad():
        for lo in range(0, len(feats), _CHUNK):
            out[lo : lo + _CHUNK] = net(torch.from_numpy(feats[lo : lo + _CHUNK])).numpy()
    return out


class NoiseAgent(Agent):
    """``rts-robust-tuned`` run with a :class:`NoiseNet`'s per-frame error scales (module docstring)."""

    def __init__(self, net: NoiseNet, base: RobustAgent, meta: dict[str, Any], source: str) -> None:
        self.net = net.eval()
        self.base = base
        self.meta = meta
        self.source = source
        self._warned_bare = False

    def _warn_bare(self) -> None:
        """Say once that bare arrays lack this agent's two signals (a silent loss otherwise)."""
        if not self._warned_bare:
            self._warned_bare = True
            score = " and no detector score (the training mean is used)" if self.net.config.score else ""
            logger.warning(
                "hybrid-rts-noise on bare measurement arrays: no scene (cover 0)%s, so it runs without "
                "the signals it was trained on; give it a windows dataset (estimate(ds), kalpose compare) "
                "for its full accuracy",
                score,
            )

    def smooth(
        self,
        meas: FloatArray,
        detected: BoolArray,
        cover: FloatArray,
        trunc: FloatArray,
        T_world_cam: FloatArray | None,
        score: npt.ArrayLike | None = None,
    ) -> FloatArray:
        """Two passes: the base smoother's poses give the features, the scales a second smoothing."""
        z, valid = check_windows(meas, detected)
        model = self.base.world_model if T_world_cam is not None else self.base.model
        base = estimate_robust(model, z, valid, T_world_cam=T_world_cam)
        feats = noise_features(valid, base, cover, trunc, score, self.net.config)
        s = predict_log_scale(self.net, feats)
        return estimate_robust(model, z, valid, T_world_cam=T_world_cam, scale=np.exp(s))

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        """Bare measurements: camera frame, no scene (``cover = 0``; truncation from the measured
        pose) and no score (its training mean); logs a warning once per agent."""
        self._warn_bare()
        z, valid = check_windows(meas, detected)
        zero = np.zeros(valid.shape)
        return self.smooth(z, valid, zero, measured_truncation(z, valid), None)

    def estimate_world_frame(
        self, meas: FloatArray, detected: BoolArray, T_world_cam: FloatArray
    ) -> FloatArray:
        """Bare measurements with ego poses: world frame, no covering detections (``cover = 0``) and
        no score; logs a warning once per agent."""
        self._warn_bare()
        z, valid = check_windows(meas, detected)
        zero = np.zeros(valid.shape)
        poses = np.asarray(T_world_cam, dtype=np.float64)
        return self.smooth(z, valid, zero, measured_truncation(z, valid), poses)

    def estimate(self, ds: WindowsDataset, direction: Direction = "forward") -> FloatArray:
        """Camera-frame smoothing of ``ds`` with its scene features."""
        return self._estimate(ds, direction, world=False)

    def estimate_world_dataset(self, ds: WindowsDataset, direction: Direction = "forward") -> FloatArray:
        """World-frame smoothing of ``ds`` with its scene features (how the default frame runs it)."""
        return self._estimate(ds, direction, world=True)

    def _estimate(self, ds: WindowsDataset, direction: Direction, world: bool) -> FloatArray:
        if direction == "backward":  # a smoother: the same estimate, whichever way time runs
            return np.ascontiguousarray(self._estimate(ds.reversed(), "forward", world)[:, ::-1])
        if direction != "forward":
            raise ValueError(f"unknown direction {direction!r}; valid: forward, backward")
        cover, trunc = scene_of(ds)
        poses = np.asarray(ds.T_world_cam, dtype=np.float64) if world else None
        return self.smooth(np.asarray(ds.meas), np.asarray(ds.detected), cover, trunc, poses, ds.score)

    def training_cost(self) -> dict[str, Any] | None:
        """Wall time and frames of the training (base fit and noise draws included)."""
        cost = self.meta.get("training", {}).get("cost")
        return dict(cost) if isinstance(cost, dict) else None


def load_noise_net(path: str | Path) -> tuple[NoiseNet, dict[str, Any]]:
    """The network and metadata of a ``hybrid-rts-noise`` checkpoint, verified."""
    tensors, meta = load_tensors(path, NOISE_KIND)
    try:
        cfg = NoiseConfig.from_dict(meta.get("config"), f"{path}: config")
    except (TypeError, ValueError) as exc:
        raise CheckpointError(str(exc)) from exc
    net = NoiseNet(cfg)
    load_state_into(net, tensors, str(path))
    return net, meta


def make_noise_agent(
    scenario: str | None = None,
    checkpoint: str | Path | None = None,
    train_seed: int = 0,
    **_: Any,
) -> NoiseAgent:
    """``hybrid-rts-noise`` from shipped weights (``scenario``, ``train_seed``) or ``checkpoint``; the
    base smoother is fitted on the subtrain windows of the scenario the network was trained on."""
    path = role_path(NOISE_ROLE, scenario, checkpoint, train_seed)
    net, meta = load_noise_net(path)
    trained_on = str(meta.get("scenario") or scenario)
    det = meta.get("detections")
    fit_on = scenario_windows(trained_on, "subtrain", detections=det) if det else None
    agent = NoiseAgent(net, make_robust(smoother=True, scenario=trained_on, train=fit_on), meta, str(path))
    agent.train_seed = int(meta.get("train_seed", train_seed))
    agent.train_seeds = [] if checkpoint is not None else shipped_seeds(scenario, [NOISE_ROLE])
    return agent


def zero_noise_agent(scenario: str, config: NoiseConfig | None = None) -> NoiseAgent:
    """An untrained agent (``s = 0``): exactly ``rts-robust-tuned``."""
    return NoiseAgent(NoiseNet(config), make_robust(smoother=True, scenario=scenario), {}, "untrained")


def _register() -> None:
    register_agent(NOISE_ROLE, make_noise_agent)


_register()
