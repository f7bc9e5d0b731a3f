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

import weakref
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from agents.inputs import check_windows
from agents.kalman.filter import MeasurementFrame, kf_filter
from agents.kalman.peraxis import AxisBlocks, axis_blocks, axis_estimate
from agents.kalman.rotated import rotated_estimate
from agents.kalman.smoother import rts_smooth
from agents.kalman.spec import KFSpec
from kalpose_env.ego import poses_to_camera, poses_to_world, relative_to_first

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Engine = Literal["auto", "dense"]
ENGINES: Final[tuple[str, ...]] = ("auto", "dense")
_BLOCKS: weakref.WeakKeyDictionary[KFSpec, AxisBlocks | None] = weakref.WeakKeyDictionary()


def estimate_poses(
    spec: KFSpec,
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    *,
    smoother: bool = False,
    T_filter_cam: npt.ArrayLike | None = None,
    engine: Engine = "auto",
) -> FloatArray:
    """Poses (N, T, m) of the filter (``smoother=False``) or the RTS smoother over windows
    ``meas`` (N, T, m), ``detected`` (N, T) (module docstring), in the frame of ``meas``
    (``T_filter_cam``: the camera poses in that frame, :func:`~agents.kalman.filter.kf_filter`).

    ``engine="auto"`` runs the exact per-axis filter (:mod:`agents.kalman.peraxis`) whenever the
    spec splits per axis (with ``T_filter_cam``: when the camera only translates; a turning camera
    couples x, y and z, and the translation / yaw groups of :mod:`agents.kalman.rotated` run), the
    dense (d, d) one for a spec that does not split; ``"dense"`` always runs the dense one (the
    reference the per-axis path is tested against, to 1e-10)."""
    if engine not in ENGINES:
        raise ValueError(f"unknown engine {engine!r}; valid: {', '.join(ENGINES)}")
    blocks = spec_blocks(spec) if engine == "auto" else None
    offset = None
    if blocks is not None and T_filter_cam is not None:
        offset = translation_only_offset(T_filter_cam, np.shape(meas)[:2])
        if offset is None:  # a turning camera: R_f = J R Jᵀ couples x, y and z
            frames = MeasurementFrame.from_poses(T_filter_cam)
            z, valid = check_windows(meas, detected, spec.meas_dim)
            if frames.J.shape != (*z.shape, z.shape[-1]):
                raise ValueError(f"T_filter_cam must have shape {(*z.shape[:2], 4, 4)} for pose measurements")
            pose, started = rotated_estimate(spec, blocks, z, valid, frames, smoother=smoother)
            if smoother:
                started = np.repeat(np.any(started, axis=1, keepdims=True), started.shape[1], axis=1)
            return backfill(pose, started, pose_fallback(spec))
    if blocks is not None:
        z, valid = check_windows(meas, detected, spec.meas_dim)
        pose, started = axis_estimate(spec, blocks, z, valid, smoother=smoother, depth_offset=offset)
        if smoother:
            started = np.repeat(np.any(started, axis=1, keepdims=True), started.shape[1], axis=1)
        return backfill(pose, started, pose_fallback(spec))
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


def translation_only_offset(T_filter_cam: npt.ArrayLike, shape: tuple[int, ...]) -> FloatArray | None:
    """The camera depth offset (N, T) of a filter frame that is the camera's translated, or None.

    When every camera pose in the filter's frame has the identity rotation, ``J = I`` (R is not
    rotated) and the camera depth of a filter-frame position is ``z − t_z``: the per-axis filter
    applies exactly with that offset. Any rotation (or a shape that is not (N, T, 4, 4)) → None.
    """
    T = np.asarray(T_filter_cam, dtype=np.float64)
    if T.shape != (*shape, 4, 4) or not np.all(np.isfinite(T)):
        return None
    if not np.array_equal(T[..., :3, :3], np.broadcast_to(np.eye(3), (*shape, 3, 3))):
        return None
    return np.asarray(-T[..., 2, 3])


def spec_blocks(spec: KFSpec) -> AxisBlocks | None:
    """The per-axis blocks of ``spec`` (:func:`agents.kalman.peraxis.axis_blocks`), computed once
    per spec object (a spec is immutable) and forgotten with it."""
    try:
        return _BLOCKS[spec]
    except KeyError:
        blocks = axis_blocks(spec)
        _BLOCKS[spec] = blocks
        return blocks


def backfill_poses(x: FloatArray, started: BoolArray, spec: KFSpec, fallback: FloatArray) -> FloatArray:
    """Poses (N, T, m) from filtered states, frames before a track starts given the pose at its
    first estimated frame (= the first valid measurement for a measurement-initialised track);
    windows with no valid measurement at all get ``fallback`` (m,)."""
    return backfill(spec.pose(np.where(started[..., None], x, 0.0)), started, fallback)


def backfill(pose: FloatArray, started: BoolArray, fallback: FloatArray) -> FloatArray:
    """:func:`backfill_poses` on poses (N, T, m) already taken from the states."""
    pose = np.where(started[..., None], pose, 0.0)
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
