"""Pose estimates of a model-based KF or RTS smoother over whole windows: :func:`estimate_poses`.

The one path from a :class:`~agents.kalman.spec.KFSpec` and windows to the (N, T, 4) output that
the agents return and the noise fit scores (so fitting needs no agent):

* the KF outputs the filtered pose ``H x_k``; frames before a track's first valid measurement
  (no estimate yet) output that first valid measurement;
* the RTS smoother outputs the smoothed pose ``H x^s_k`` at every frame of a window with at
  least one valid measurement (before the first one: the smoother's backward prediction);
* a window without any valid measurement outputs ``H m0`` (spec with a prior) or zeros.

:func:`estimate_poses_world` runs the same in the world frame: the measurements are moved into the
camera frame of each window's first frame (:func:`kalpose_env.ego.relative_to_first`), filtered
there with the detector noise moved along (:class:`~agents.kalman.filter.MeasurementFrame`), and
the estimates moved back into each frame's camera.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from agents.inputs import check_windows
from agents.kalman.filter import kf_filter
from agents.kalman.smoother import rts_smooth
from agents.kalman.spec import KFSpec
from kalpose_env.ego import poses_to_camera, poses_to_world, relative_to_first

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def estimate_poses(
    spec: KFSpec,
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    *,
    smoother: bool = False,
    T_filter_cam: npt.ArrayLike | None = None,
) -> FloatArray:
    """Poses (N, T, m) of the filter (``smoother=False``) or the RTS smoother over windows
    ``meas`` (N, T, m), ``detected`` (N, T) (module docstring), in the frame of ``meas``
    (``T_filter_cam``: the camera poses in that frame, :func:`~agents.kalman.filter.kf_filter`)."""
    r = kf_filter(meas, detected, spec, T_filter_cam=T_filter_cam)
    fb = pose_fallback(spec)
    if smoother:
        x = rts_smooth(r, spec).x
        have = np.repeat(np.any(r.started, axis=1, keepdims=True), r.started.shape[1], axis=1)
        return backfill_poses(x, have, spec, fb)
    return backfill_poses(r.x, r.started, spec, fb)


def estimate_poses_world(
    spec: KFSpec,
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    T_world_cam: npt.ArrayLike,
    *,
    smoother: bool = False,
) -> FloatArray:
    """Camera-frame poses (N, T, 4) of the filter / smoother run in the world frame (module
    docstring): ``meas`` (N, T, 4) camera-frame, ``T_world_cam`` (N, T, 4, 4) in stream order."""
    z, valid = check_windows(meas, detected)
    T_ref = relative_to_first(T_world_cam)
    if T_ref.shape[:2] != z.shape[:2]:
        raise ValueError(f"T_world_cam must have shape {(*z.shape[:2], 4, 4)}, got {T_ref.shape}")
    zw = np.where(valid[..., None], poses_to_world(z, T_ref), 0.0)
    est = poses_to_camera(estimate_poses(spec, zw, valid, smoother=smoother, T_filter_cam=T_ref), T_ref)
    est[~valid.any(axis=1)] = pose_fallback(spec)  # nothing seen: the same output as in the camera frame
    return est


def backfill_poses(x: FloatArray, started: BoolArray, spec: KFSpec, fallback: FloatArray) -> FloatArray:
    """Poses (N, T, m) from filtered states, frames before a track starts given the pose at its
    first estimated frame (= the first valid measurement for a measurement-initialised track);
    windows with no valid measurement at all get ``fallback`` (m,)."""
    pose = spec.pose(np.where(started[..., None], x, 0.0))
    n, t = started.shape
    any_st = started.any(axis=1)
    first = np.argmax(started, axis=1)
    first_pose = pose[np.arange(n), first]  # (N, m)
    pre = np.arange(t)[None, :] < first[:, None]
    out = np.where(pre[..., None], first_pose[:, None, :], pose)
    out[~any_st] = fallback
    return np.asarray(out)


def pose_fallback(spec: KFSpec) -> FloatArray:
    """The pose output for a window without any valid measurement: ``H m0`` or zeros."""
    if spec.m0 is not None:
        return spec.pose(spec.m0)
    return np.zeros(spec.meas_dim)
