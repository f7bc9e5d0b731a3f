"""Pose-estimation metrics: the one module used by rewards, training losses and evaluation.

Definitions (``t = [x, y, z]``, ``d = |wrap(yaw_hat - yaw)|``, wrapped *first*):

* ARED  = mean over frames of ``||t_hat - t|| / ||t||``, in percent.
* Acc(δ) = fraction of frames with ``d < δ`` (δ = π/6 and π/18), in percent.
* Mederr = median of ``d``, in degrees.
* MSE (dB) = ``10 log10(mean over frames and the 4 pose components of e²)`` with the yaw component
  of ``e`` wrapped: the figure used for optimality checks against the true-model Kalman filter.
* Paper loss per frame = ``|Δx| + |Δy| + |Δz| + 1 - cos Δyaw`` (the env's negative reward).

Protocols: ``detected`` (the paper's: score only frames where the detector saw the car) and ``all``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import TRANSLATION, YAW, angle_diff

Protocol = Literal["detected", "all"]
PROTOCOLS: Final[tuple[str, ...]] = ("detected", "all")
METRIC_KEYS: Final[tuple[str, ...]] = (
    "ared_pct",
    "acc_pi6_pct",
    "acc_pi18_pct",
    "mederr_deg",
    "mse_db",
    "n_frames",
)
#: Depth bins (metres, on ground-truth z): the paper's split plus 10 m bins.
DEPTH_BINS: Final[dict[str, tuple[float, float]]] = {
    "0-40m": (0.0, 40.0),
    "40m+": (40.0, np.inf),
    "0-10m": (0.0, 10.0),
    "10-20m": (10.0, 20.0),
    "20-30m": (20.0, 30.0),
    "30-40m": (30.0, 40.0),
    "40-50m": (40.0, 50.0),
    "50-60m": (50.0, 60.0),
    "60m+": (60.0, np.inf),
}
OCCLUSION_LEVELS: Final[dict[str, int]] = {"0": 0, "1": 1, "2": 2, "3": 3}

FArr = npt.NDArray[np.floating]


def pose_errors(est: FArr, gt: FArr) -> FArr:
    """Per-component error ``est - gt`` (..., 4) with the yaw component wrapped to [-π, π)."""
    err = np.asarray(est, dtype=np.float64) - np.asarray(gt, dtype=np.float64)
    err[..., YAW] = angle_diff(np.asarray(est)[..., YAW], np.asarray(gt)[..., YAW])
    return err


def relative_translation_error(est: FArr, gt: FArr) -> FArr:
    """``||t_hat - t|| / ||t||`` per frame, shape ``est.shape[:-1]``."""
    est = np.asarray(est, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    num = np.linalg.norm(est[..., TRANSLATION] - gt[..., TRANSLATION], axis=-1)
    den = np.maximum(np.linalg.norm(gt[..., TRANSLATION], axis=-1), 1e-6)
    return np.asarray(num / den)


def yaw_error(est: FArr, gt: FArr) -> FArr:
    """Absolute yaw error ``|wrap(yaw_hat - yaw)|`` in [0, π], radians."""
    return np.abs(angle_diff(np.asarray(est)[..., YAW], np.asarray(gt)[..., YAW]))


def paper_loss(est: FArr, gt: FArr) -> FArr:
    """Per-frame loss ``|Δx| + |Δy| + |Δz| + 1 - cos Δyaw`` (the env reward is its negative)."""
    est = np.asarray(est, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    trans = np.abs(est[..., TRANSLATION] - gt[..., TRANSLATION]).sum(axis=-1)
    return np.asarray(trans + 1.0 - np.cos(est[..., YAW] - gt[..., YAW]))


def summarize(est: FArr, gt: FArr, mask: npt.NDArray[np.bool_] | None = None) -> dict[str, float]:
    """The headline metrics over the frames selected by ``mask`` (all frames if None).

    ``est`` and ``gt`` are (..., 4); ``mask`` has shape ``est.shape[:-1]``. With no frame
    selected every metric is NaN and ``n_frames`` is 0.
    """
    est = np.asarray(est, dtype=np.float64).reshape(-1, 4)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 4)
    if mask is not None:
        sel = np.asarray(mask, dtype=bool).reshape(-1)
        est, gt = est[sel], gt[sel]
    n = len(est)
    if n == 0:
        out = dict.fromkeys(METRIC_KEYS, float("nan"))
        out["n_frames"] = 0
        return out
    d = yaw_error(est, gt)
    err = pose_errors(est, gt)
    return {
        "ared_pct": float(100.0 * relative_translation_error(est, gt).mean()),
        "acc_pi6_pct": float(100.0 * (d < np.pi / 6).mean()),
        "acc_pi18_pct": float(100.0 * (d < np.pi / 18).mean()),
        "mederr_deg": float(np.degrees(np.median(d))),
        "mse_db": float(10.0 * np.log10(max(float(np.mean(err**2)), 1e-300))),
        "n_frames": int(n),
    }


def protocol_mask(detected: npt.NDArray[np.bool_], protocol: str) -> npt.NDArray[np.bool_]:
    """Frames scored under ``protocol`` (``detected`` or ``all``)."""
    if protocol == "detected":
        return np.asarray(detected, dtype=bool)
    if protocol == "all":
        return np.ones_like(detected, dtype=bool)
    raise ValueError(f"unknown protocol {protocol!r}; valid: {', '.join(PROTOCOLS)}")


def evaluate(
    est: FArr,
    gt: FArr,
    detected: npt.NDArray[np.bool_],
    depth: FArr,
    occlusion: npt.NDArray[np.integer],
    protocol: str = "detected",
) -> dict[str, object]:
    """Headline metrics plus breakdowns ``by_depth`` and ``by_occlusion`` for one agent.

    All inputs share the leading shape (N, T); ``depth`` is the ground-truth z used for binning.
    """
    mask = protocol_mask(detected, protocol)
    result: dict[str, object] = dict(summarize(est, gt, mask))
    depth = np.asarray(depth)
    by_depth: dict[str, Mapping[str, float]] = {}
    for name, (lo, hi) in DEPTH_BINS.items():
        by_depth[name] = summarize(est, gt, mask & (depth >= lo) & (depth < hi))
    by_occ: dict[str, Mapping[str, float]] = {}
    for name, level in OCCLUSION_LEVELS.items():
        by_occ[name] = summarize(est, gt, mask & (np.asarray(occlusion) == level))
    result["by_depth"] = by_depth
    result["by_occlusion"] = by_occ
    return result
