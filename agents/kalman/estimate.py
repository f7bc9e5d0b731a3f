"""Pose estimates of a model-based KF or RTS smoother over whole windows: :func:`estimate_poses`.

The one path from a :class:`~agents.kalman.spec.KFSpec` and windows to the (N, T, 4) output that
the agents return and the noise fit scores (so fitting needs no agent):

* the KF outputs the filtered pose ``H x_k``; frames before a track's first valid measurement
  (no estimate yet) output that first valid measurement;
* the RTS smoother outputs the smoothed pose ``H x^s_k`` at every frame of a window with at
  least one valid measurement (before the first one: the smoother's backward prediction);
* a window without any valid measurement outputs ``H m0`` (spec with a prior) or zeros.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from agents.kalman.filter import kf_filter
from agents.kalman.smoother import rts_smooth
from agents.kalman.spec import KFSpec

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def estimate_poses(
    spec: KFSpec, meas: npt.ArrayLike, detected: npt.ArrayLike, *, smoother: bool = False
) -> FloatArray:
    """Poses (N, T, m) of the filter (``smoother=False``) or the RTS smoother over windows
    ``meas`` (N, T, m), ``detected`` (N, T) (module docstring)."""
    r = kf_filter(meas, detected, spec)
    fb = pose_fallback(spec)
    if smoother:
        x = rts_smooth(r, spec).x
        have = np.repeat(np.any(r.started, axis=1, keepdims=True), r.started.shape[1], axis=1)
        return backfill_poses(x, have, spec, fb)
    return backfill_poses(r.x, r.started, spec, fb)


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
