"""Ego motion: poses ``[x, y, z, yaw]`` moved between the camera frame and a world frame.

The camera that sees the cars rides on a moving, turning car. ``T_world_cam`` (..., 4, 4) is the
camera's pose in a fixed world frame (KITTI: the camera-2 frame of the sequence's first frame,
ORB-SLAM3; synthetic: the simulator's ego): a camera-frame point ``p`` is at ``A p + b`` in the
world, ``A = T[:3, :3]``, ``b = T[:3, 3]``. Every function here is vectorised over any leading
shape, (N, T) for windows; ``T_world_cam`` broadcasts against the poses' leading shape.

Position: ``p_w = A p + b`` and back ``p = A⁻¹ (p_w - b)`` (``A`` is a rotation for KITTI; the
simulator's camera tilt is a linearised shear of ``y``, so ``A`` is only required to be invertible).

Yaw. KITTI's ``rotation_y`` ``θ`` is a turn about the camera's y axis (down); the heading of the car
is ``d = (cos θ, 0, -sin θ)``. Its world yaw is the angle of ``A d`` in the world x-z plane::

    u = (d_x, -d_z) = (cos θ, sin θ),   w = ((A d)_x, -(A d)_z)
    θ_w = θ + φ,   φ = atan2(u × w, u · w)

Back: the camera heading ``d`` is the direction in the camera x-z plane that ``A`` maps into the
vertical plane of the world heading ``d_w = (cos θ_w, 0, -sin θ_w)``, on its side: with
``m = (sin θ_w, 0, cos θ_w)`` (horizontal, ⟂ ``d_w``), ``u = Aᵀ m`` and ``v = Aᵀ d_w``,
``d ∝ s (u_z, 0, -u_x)``, ``s = sign(u_z v_x - u_x v_z)``; ``θ = θ_w + ψ`` with ψ the turn
from ``d_w`` to ``d`` as above. This is the exact inverse of the forward map (a round trip is
exact to round-off), a heading flip ``θ + π`` stays a flip (``φ`` and ``ψ`` are even in ``d``),
and for ``A = I`` the turns are exactly 0, so the yaw comes back bit for bit. Yaws are not
re-wrapped: the map adds a turn, nothing else.

Anchoring: :func:`relative_to_first` re-expresses a window's poses in the camera frame of its first
frame (``T_ref_cam = T_world_cam[0]⁻¹ T_world_cam[k]``): the world frame in which the agents filter
(:mod:`agents.frame`), so that the numbers stay near the camera-frame ones the filters were tuned on.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import POSE_DIM, TRANSLATION, YAW

FloatArray = npt.NDArray[np.float64]

#: The frames a filter can run in: the camera frame (the paper) or the ego-motion-free world frame.
FRAMES: Final[tuple[str, ...]] = ("camera", "world")
_LAST_ROW: Final = np.array([0.0, 0.0, 0.0, 1.0])


def check_frame(frame: str) -> str:
    """``frame`` if it is one of :data:`FRAMES`, else ValueError naming the valid ones."""
    if frame not in FRAMES:
        raise ValueError(f"unknown frame {frame!r}; valid frames: {', '.join(FRAMES)}")
    return frame


def identity_poses(*shape: int) -> FloatArray:
    """``shape + (4, 4)`` identity poses (the ``T_world_cam`` of a camera that never moves)."""
    return np.broadcast_to(np.eye(4), (*shape, 4, 4)).copy()


def check_poses(T: npt.ArrayLike, name: str = "T_world_cam") -> FloatArray:
    """``T`` as float64 (..., 4, 4) after checking it is a finite affine pose with an invertible
    3×3 block; ValueError naming ``name`` otherwise."""
    a = np.asarray(T, dtype=np.float64)
    if a.ndim < 2 or a.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    if a.size and np.max(np.abs(a[..., 3, :] - _LAST_ROW)) > 1e-9:
        raise ValueError(f"{name} must have the last row [0, 0, 0, 1]")
    if a.size and np.min(np.abs(np.linalg.det(a[..., :3, :3]))) < 1e-9:
        raise ValueError(f"{name} has a singular 3x3 block")
    return a


def invert_poses(T: npt.ArrayLike) -> FloatArray:
    """The inverse affine poses (``T_cam_world`` from ``T_world_cam``), (..., 4, 4)."""
    a = np.asarray(T, dtype=np.float64)
    ainv = np.linalg.inv(a[..., :3, :3])
    out = np.zeros_like(a)
    out[..., :3, :3] = ainv
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", ainv, a[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def relative_to_first(T_world_cam: npt.ArrayLike) -> FloatArray:
    """``T_ref_cam`` (N, T, 4, 4): each window's poses in the camera frame of its frame 0
    (frame 0 itself is exactly the identity)."""
    a = np.asarray(T_world_cam, dtype=np.float64)
    if a.ndim != 4 or a.shape[-2:] != (4, 4):
        raise ValueError(f"T_world_cam must have shape (N, T, 4, 4), got {a.shape}")
    rel = np.einsum("nij,ntjk->ntik", invert_poses(a[:, 0]), a)
    rel[:, 0] = np.eye(4)
    return rel


def _turn(u1: FloatArray, u2: FloatArray, w1: FloatArray, w2: FloatArray) -> FloatArray:
    """Signed angle from 2-D direction ``u`` to ``w`` (0 exactly when ``w == u``)."""
    return np.asarray(np.arctan2(u1 * w2 - u2 * w1, u1 * w1 + u2 * w2))


def yaw_to_world(yaw: npt.ArrayLike, T_world_cam: npt.ArrayLike) -> FloatArray:
    """World yaw of camera-frame ``rotation_y`` values (module docstring), shape of the broadcast."""
    th = np.asarray(yaw, dtype=np.float64)
    a = np.asarray(T_world_cam, dtype=np.float64)
    c, s = np.cos(th), np.sin(th)
    w1 = a[..., 0, 0] * c - a[..., 0, 2] * s  # (A d)_x
    w2 = a[..., 2, 2] * s - a[..., 2, 0] * c  # -(A d)_z
    return th + _turn(c, s, w1, w2)


def yaw_to_camera(yaw_world: npt.ArrayLike, T_world_cam: npt.ArrayLike) -> FloatArray:
    """Camera-frame ``rotation_y`` of world yaws: the exact inverse of :func:`yaw_to_world`."""
    th = np.asarray(yaw_world, dtype=np.float64)
    a = np.asarray(T_world_cam, dtype=np.float64)
    c, s = np.cos(th), np.sin(th)
    ux = a[..., 0, 0] * s + a[..., 2, 0] * c  # (Aᵀ m)_x, m = (sin θ, 0, cos θ)
    uz = a[..., 0, 2] * s + a[..., 2, 2] * c  # (Aᵀ m)_z
    vx = a[..., 0, 0] * c - a[..., 2, 0] * s  # (Aᵀ d_w)_x, d_w = (cos θ, 0, -sin θ)
    vz = a[..., 0, 2] * c - a[..., 2, 2] * s  # (Aᵀ d_w)_z
    sign = np.where(uz * vx - ux * vz < 0.0, -1.0, 1.0)
    return th + _turn(c, s, sign * uz, sign * ux)


def poses_to_world(pose: npt.ArrayLike, T_world_cam: npt.ArrayLike) -> FloatArray:
    """Camera-frame poses (..., 4) → world-frame poses (..., 4)."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape[-1:] != (POSE_DIM,):
        raise ValueError(f"poses must have shape (..., {POSE_DIM}), got {p.shape}")
    a = np.asarray(T_world_cam, dtype=np.float64)
    out = np.empty(np.broadcast_shapes(p.shape, (*a.shape[:-2], POSE_DIM)))
    out[..., TRANSLATION] = np.einsum("...ij,...j->...i", a[..., :3, :3], p[..., TRANSLATION]) + a[..., :3, 3]
    out[..., YAW] = yaw_to_world(p[..., YAW], a)
    return out


def poses_to_camera(pose_world: npt.ArrayLike, T_world_cam: npt.ArrayLike) -> FloatArray:
    """World-frame poses (..., 4) → camera-frame poses (..., 4): the inverse of :func:`poses_to_world`."""
    p = np.asarray(pose_world, dtype=np.float64)
    if p.shape[-1:] != (POSE_DIM,):
        raise ValueError(f"poses must have shape (..., {POSE_DIM}), got {p.shape}")
    a = np.asarray(T_world_cam, dtype=np.float64)
    inv = invert_poses(a)
    out = np.empty(np.broadcast_shapes(p.shape, (*a.shape[:-2], POSE_DIM)))
    out[..., TRANSLATION] = (
        np.einsum("...ij,...j->...i", inv[..., :3, :3], p[..., TRANSLATION]) + inv[..., :3, 3]
    )
    out[..., YAW] = yaw_to_camera(p[..., YAW], a)
    return out


def pose_jacobian(T_world_cam: npt.ArrayLike) -> FloatArray:
    """``J`` (..., 4, 4) of :func:`poses_to_world`: ``A`` on the position, 1 on the yaw.

    A camera-frame pose covariance ``R`` becomes ``J R Jᵀ`` in the world (how the Kalman filters
    move a detector's noise, which is a camera-frame property). The yaw entry is exact for a turn
    about the vertical and first-order otherwise (the camera tilts by a few degrees at most).
    """
    a = np.asarray(T_world_cam, dtype=np.float64)
    j = np.zeros((*a.shape[:-2], POSE_DIM, POSE_DIM))
    j[..., TRANSLATION, TRANSLATION] = a[..., :3, :3]
    j[..., YAW, YAW] = 1.0
    return j
