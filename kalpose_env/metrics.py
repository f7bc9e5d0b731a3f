"""Pose-estimation metrics: the one module used by rewards, training losses and evaluation.

Definitions (``t = [x, y, z]``, ``d = |wrap(yaw_hat - yaw)|``, wrapped *first*):

* ARED  = mean over frames of ``||t_hat - t|| / ||t||``, in percent.
* Acc(δ) = fraction of frames with ``d < δ`` (δ = π/6 and π/18), in percent.
* Mederr = median of ``d``, in degrees.
* MSE (dB) = ``10 log10(mean over frames and the 4 pose components of e²)`` with the yaw component
  of ``e`` wrapped: the figure used for optimality checks against the true-model Kalman filter.
* Paper loss per frame = ``|Δx| + |Δy| + |Δz| + 1 - cos Δyaw`` (the env's negative reward).

Hit-or-miss metrics (per-frame indicators, and their rates in percent; what AP-style benchmarks count
and what no gradient reaches — the ``iou3d`` and ``acc`` rewards of ``KalPose-v0``):

* ``iou3d_hit`` = 1 if the 3D IoU of the estimated box and the ground-truth box is > 0.7 (the
  AP_3D@0.7 criterion of the KITTI car benchmark), else 0. The estimated box is the estimated
  pose ``[x, y, z, yaw]`` with the frame's *ground-truth* size ``dims = [h, w, l]``, so the
  indicator scores the pose alone (:func:`kalpose_env.boxes.iou3d_pairs`). Rate: ``iou3d_hit_pct``.
* ``acc_hit`` = 1 if ``d < π/18`` *and* ``||t_hat - t|| / ||t|| <`` :data:`ACC_TRANSLATION_THRESHOLD`
  (5 %), else 0. A relative threshold because a monocular detector's depth error grows with depth
  (a metre is a good estimate at 60 m and a bad one at 5 m); 5 % because it sits at the ARED of the
  mono scenarios' detections and filters (about 4–5 %), so the rate separates agents instead of
  being near 0 or 100 %. Rate: ``acc_hit_pct``.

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
#: The hit-rate keys :func:`summarize` adds beside :data:`METRIC_KEYS` (percent of scored frames).
HIT_KEYS: Final[tuple[str, ...]] = ("iou3d_hit_pct", "acc_hit_pct")
#: 3D IoU above which an estimated box counts as a hit (the KITTI car AP_3D threshold).
IOU3D_THRESHOLD: Final[float] = 0.7
#: Yaw error below which a frame can count as an ``acc`` hit (radians).
ACC_YAW_THRESHOLD: Final[float] = np.pi / 18
#: Relative translation error below which a frame can count as an ``acc`` hit (5 %, see above).
ACC_TRANSLATION_THRESHOLD: Final[float] = 0.05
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


def iou3d_hit(est: FArr, gt: FArr, dims: FArr) -> npt.NDArray[np.bool_]:
    """Per-frame ``IoU3D(box(est, dims), box(gt, dims)) >`` :data:`IOU3D_THRESHOLD`, shape
    ``est.shape[:-1]``: the estimated pose with the frame's ground-truth size against the true box.

    ``est``, ``gt`` are (..., 4) ``[x, y, z, yaw]``, ``dims`` (..., 3) ``[h, w, l]`` in metres.
    """
    from kalpose_env.boxes import iou3d_pairs, make_boxes

    e = np.asarray(est, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    d = np.asarray(dims, dtype=np.float64)
    if e.shape != g.shape or e.shape[-1:] != (4,) or d.shape != (*e.shape[:-1], 3):
        raise ValueError(
            f"iou3d_hit needs est, gt (..., 4) and dims (..., 3); got {e.shape}, {g.shape}, {d.shape}"
        )
    lead = e.shape[:-1]
    dd = d.reshape(-1, 3)
    iou = iou3d_pairs(make_boxes(e.reshape(-1, 4), dd), make_boxes(g.reshape(-1, 4), dd))
    return np.asarray(iou > IOU3D_THRESHOLD).reshape(lead)


def acc_hit(est: FArr, gt: FArr) -> npt.NDArray[np.bool_]:
    """Per-frame ``d <`` :data:`ACC_YAW_THRESHOLD` and relative translation error ``<``
    :data:`ACC_TRANSLATION_THRESHOLD`, shape ``est.shape[:-1]``."""
    ok_yaw = yaw_error(est, gt) < ACC_YAW_THRESHOLD
    return np.asarray(ok_yaw & (relative_translation_error(est, gt) < ACC_TRANSLATION_THRESHOLD))


#: The per-frame rewards of ``KalPose-v0`` / ``KalPoseTuning-v0`` (``reward=``).
REWARDS: Final[tuple[str, ...]] = ("paper", "iou3d", "acc")


def check_reward(kind: str) -> str:
    """``kind`` if it is one of :data:`REWARDS`, else ValueError naming the valid ones."""
    if kind not in REWARDS:
        raise ValueError(f"unknown reward {kind!r}; valid: {', '.join(REWARDS)}")
    return kind


def frame_reward(kind: str, est: FArr, gt: FArr, dims: FArr | None = None) -> FArr:
    """Per-frame reward of kind ``kind``, shape ``est.shape[:-1]``:

    * ``paper``: ``-paper_loss`` = ``-(|Δx| + |Δy| + |Δz| + 1 - cos Δyaw)``;
    * ``iou3d``: 1.0 where :func:`iou3d_hit` (needs ``dims``), else 0.0;
    * ``acc``: 1.0 where :func:`acc_hit`, else 0.0.
    """
    check_reward(kind)
    if kind == "paper":
        return -paper_loss(est, gt)
    if kind == "iou3d":
        if dims is None:
            raise ValueError("the iou3d reward needs the frames' box sizes (dims)")
        return iou3d_hit(est, gt, dims).astype(np.float64)
    return acc_hit(est, gt).astype(np.float64)


def summarize(
    est: FArr,
    gt: FArr,
    mask: npt.NDArray[np.bool_] | None = None,
    dims: FArr | None = None,
    iou_hits: npt.NDArray[np.bool_] | None = None,
) -> dict[str, float]:
    """The headline metrics and the hit rates over the frames selected by ``mask`` (all if None).

    ``est`` and ``gt`` are (..., 4); ``mask`` has shape ``est.shape[:-1]``; ``dims`` (..., 3) the
    ground-truth box sizes, needed for ``iou3d_hit_pct`` (NaN without them), or ``iou_hits``, the
    per-frame :func:`iou3d_hit` already computed (same shape as ``mask``; :func:`evaluate` passes it
    so that the breakdowns do not recompute IoUs). With no frame selected every metric is NaN and
    ``n_frames`` is 0.
    """
    lead = np.shape(est)[:-1]
    est = np.asarray(est, dtype=np.float64).reshape(-1, 4)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 4)
    hits = None
    if iou_hits is not None:
        hits = np.asarray(iou_hits, dtype=bool).reshape(-1)
    elif dims is not None:
        hits = iou3d_hit(est, gt, np.asarray(dims, dtype=np.float64).reshape(-1, 3))
    if hits is not None and len(hits) != len(est):
        raise ValueError(f"iou hits / dims must have the frames' shape {lead}, got {len(hits)} frames")
    if mask is not None:
        sel = np.asarray(mask, dtype=bool).reshape(-1)
        est, gt = est[sel], gt[sel]
        hits = None if hits is None else hits[sel]
    n = len(est)
    if n == 0:
        out = dict.fromkeys(METRIC_KEYS, float("nan"))
        out["n_frames"] = 0
        out.update(dict.fromkeys(HIT_KEYS, float("nan")))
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
        "iou3d_hit_pct": float("nan") if hits is None else float(100.0 * hits.mean()),
        "acc_hit_pct": float(100.0 * acc_hit(est, gt).mean()),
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
    dims: FArr | None = None,
) -> dict[str, object]:
    """Headline metrics and hit rates plus breakdowns ``by_depth`` and ``by_occlusion`` for one agent.

    All inputs share the leading shape (N, T); ``depth`` is the ground-truth z used for binning;
    ``dims`` (N, T, 3) the ground-truth box sizes (``WindowsDataset.dims``) for ``iou3d_hit_pct``
    (NaN without them).
    """
    mask = protocol_mask(detected, protocol)
    hits = None if dims is None else iou3d_hit(est, gt, dims)
    result: dict[str, object] = dict(summarize(est, gt, mask, iou_hits=hits))
    depth = np.asarray(depth)
    by_depth: dict[str, Mapping[str, float]] = {}
    for name, (lo, hi) in DEPTH_BINS.items():
        by_depth[name] = summarize(est, gt, mask & (depth >= lo) & (depth < hi), iou_hits=hits)
    by_occ: dict[str, Mapping[str, float]] = {}
    for name, level in OCCLUSION_LEVELS.items():
        by_occ[name] = summarize(est, gt, mask & (np.asarray(occlusion) == level), iou_hits=hits)
    result["by_depth"] = by_depth
    result["by_occlusion"] = by_occ
    return result
