"""The camera model of the synthetic scenes: world → camera, box projection, truncation, occlusion.

A car at world ``(X, Y, ψ)`` is moved into the camera at ``(Xₑ, Yₑ, ψₑ)`` (:func:`world_to_camera`)::

    f = cos ψₑ ΔX + sin ψₑ ΔY,   l = -sin ψₑ ΔX + cos ψₑ ΔY,   x = -l,   z = f
    rotation_y = wrap(-π/2 - (ψ - ψₑ))

(KITTI's ``rotation_y = 0`` faces the camera's +x; the heading vector is ``(cos ry, 0, -sin ry)``,
so a car driving straight ahead has ``ry = -π/2``). ``(x, y, z)`` is the *bottom centre* of the box
``[h, w, l]``. The 8 corners are projected with the KITTI P2 intrinsics (``fx = fy = 721.5377``,
principal point ``(609.56, 172.85)``, image 1242×375; corners closer than 0.3 m are clamped to the
near plane) by :func:`project_boxes`.

* ``truncation`` = fraction of the projected 2D box area outside the image, in [0, 1].
* covered fraction (:func:`occluded_fraction`) = share of 5×5 sample points of the in-image box
  that lie in the (slightly shrunk) boxes of nearer vehicles; :func:`occlusion_level` maps it to
  the KITTI level (< 15 % → 0, < 50 % → 1, < 85 % → 2, else 3).

:func:`ego_world_pose` gives the camera's own pose in a KITTI-style world frame (the camera frame
at frame 0) and :func:`ego_world_transform` the matching ``T_world_cam`` (4×4) that maps the
camera-frame ground truth into that world frame exactly.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import (
    KITTI_CX,
    KITTI_CY,
    KITTI_FX,
    KITTI_IMAGE_H,
    KITTI_IMAGE_W,
    YAW,
    Z,
    wrap_angle,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def world_to_camera(
    wx: FloatArray,
    wy: FloatArray,
    wpsi: FloatArray,
    cam_x: FloatArray,
    cam_y: FloatArray,
    cam_psi: FloatArray,
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.floating]]:
    """Forward distance ``f``, left offset ``l`` and KITTI ``rotation_y`` of world poses
    ``(wx, wy, wpsi)`` seen from cameras at ``(cam_x, cam_y)`` heading ``cam_psi`` (module
    docstring); the camera-frame position is ``x = -l``, ``z = f``. All arrays of one shape."""
    dx, dy = wx - cam_x, wy - cam_y
    fwd = np.cos(cam_psi) * dx + np.sin(cam_psi) * dy
    left = -np.sin(cam_psi) * dx + np.cos(cam_psi) * dy
    return fwd, left, wrap_angle(-0.5 * np.pi - (wpsi - cam_psi))


def _box_corners(gt: FloatArray, dims: FloatArray) -> FloatArray:
    """(n, 8, 3) corners of KITTI boxes: ``gt`` (n, 4) bottom-centre pose, ``dims`` (n, 3) h w l."""
    h, w, length = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
    xc = 0.5 * length * np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64)
    zc = 0.5 * w * np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64)
    yc = -h * np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=np.float64)
    c, s = np.cos(gt[:, YAW : YAW + 1]), np.sin(gt[:, YAW : YAW + 1])
    x = c * xc + s * zc + gt[:, 0:1]
    z = -s * xc + c * zc + gt[:, Z : Z + 1]
    y = yc + gt[:, 1:2]
    return np.stack([x, y, z], axis=-1)


def project_boxes(gt: FloatArray, dims: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Project 3D boxes into the KITTI image.

    Args:
        gt: (n, 4) poses [x, y, z, yaw] (bottom centre, camera frame).
        dims: (n, 3) sizes [h, w, l].

    Returns:
        ``box`` (n, 4) the full 2D box [u1, v1, u2, v2] of the 8 projected corners (depths clamped
        to ≥ 0.3 m), ``clipped`` (n, 4) the same box clipped to the image, and ``truncation`` (n,)
        the fraction of the full box's area outside the image (1 when it misses the image).
    """
    corners = _box_corners(gt, dims)
    depth = np.maximum(corners[..., 2], 0.3)
    u = KITTI_FX * corners[..., 0] / depth + KITTI_CX
    v = KITTI_FX * corners[..., 1] / depth + KITTI_CY
    box = np.stack([u.min(1), v.min(1), u.max(1), v.max(1)], axis=1)
    lim = np.array([0.0, 0.0, KITTI_IMAGE_W, KITTI_IMAGE_H])
    clipped = np.concatenate([np.maximum(box[:, :2], lim[:2]), np.minimum(box[:, 2:], lim[2:])], 1)
    area = np.maximum((box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1]), 1e-9)
    inside = np.clip(clipped[:, 2] - clipped[:, 0], 0, None) * np.clip(clipped[:, 3] - clipped[:, 1], 0, None)
    return box, clipped, np.clip(1.0 - inside / area, 0.0, 1.0)


def occluded_fraction(
    frame: IntArray, clipped: FloatArray, distance: FloatArray, grid: int = 5, shrink: float = 0.1
) -> FloatArray:
    """Fraction of each 2D box covered by the boxes of nearer objects in the same frame.

    All frames at once: every ordered pair (i, j) of boxes of one frame with ``distance[j] <
    distance[i]`` and overlapping boxes is formed, ``grid × grid`` sample points of box ``i`` are
    tested against box ``j``, and a point counts as covered if any nearer box contains it (so
    overlapping occluders are not double counted). An occluder's box is shrunk by ``shrink`` of
    its width and height on each side: a car's silhouette does not fill the corners of its box.
    """
    n = len(frame)
    if n == 0:
        return np.zeros(0)
    order = np.argsort(frame, kind="stable")
    f = frame[order]
    box = clipped[order]
    dist = distance[order]
    uniq, start, counts = np.unique(f, return_index=True, return_counts=True)
    grp = np.searchsorted(uniq, f)
    reps = counts[grp]
    i_rep = np.repeat(np.arange(n), reps)
    ptr = np.concatenate([[0], np.cumsum(reps)[:-1]])
    within = np.arange(len(i_rep)) - np.repeat(ptr, reps)
    j_rep = start[grp][i_rep] + within
    bw = (box[:, 2] - box[:, 0]) * shrink
    bh = (box[:, 3] - box[:, 1]) * shrink
    occ_box = box + np.stack([bw, bh, -bw, -bh], axis=1)
    bi, bj = box[i_rep], occ_box[j_rep]
    keep = (
        (dist[j_rep] < dist[i_rep])
        & (bj[:, 0] < bi[:, 2])
        & (bj[:, 2] > bi[:, 0])
        & (bj[:, 1] < bi[:, 3])
        & (bj[:, 3] > bi[:, 1])
    )
    i_k, bi, bj = i_rep[keep], bi[keep], bj[keep]
    g = (np.arange(grid) + 0.5) / grid
    gu, gv = np.meshgrid(g, g, indexing="ij")
    pu = bi[:, 0:1] + gu.ravel() * (bi[:, 2:3] - bi[:, 0:1])
    pv = bi[:, 1:2] + gv.ravel() * (bi[:, 3:4] - bi[:, 1:2])
    inside = (pu >= bj[:, 0:1]) & (pu <= bj[:, 2:3]) & (pv >= bj[:, 1:2]) & (pv <= bj[:, 3:4])
    cell = (i_k[:, None] * grid * grid + np.arange(grid * grid))[inside]
    covered = np.bincount(cell, minlength=n * grid * grid).reshape(n, grid * grid) > 0
    out = np.empty(n)
    out[order] = covered.mean(axis=1)
    return out


def occlusion_level(fraction: FloatArray) -> IntArray:
    """KITTI-like occlusion level of a covered fraction: < .15 → 0, < .5 → 1, < .85 → 2, else 3."""
    return np.digitize(fraction, [0.15, 0.5, 0.85]).astype(np.int64)


def ego_world_pose(ego: FloatArray, wobble: FloatArray) -> FloatArray:
    """Camera pose ``[x, z, rotation_y]`` in the camera frame of frame 0 (KITTI-style world).

    A camera-frame point ``(x, z)`` maps to ``world = (xₑ, zₑ) + R(a) (x, z)`` with
    ``R(a) = [[cos a, sin a], [-sin a, cos a]]``; a yaw becomes ``ry + a``.
    """
    psi = ego[:, 2] + wobble
    dx, dy = ego[:, 0] - ego[0, 0], ego[:, 1] - ego[0, 1]
    f0 = np.cos(psi[0]) * dx + np.sin(psi[0]) * dy
    l0 = -np.sin(psi[0]) * dx + np.cos(psi[0]) * dy
    return np.stack([-l0, f0, wrap_angle(-(psi - psi[0]))], axis=1)


def ego_world_transform(
    ego: FloatArray,
    wobble: FloatArray,
    ground: FloatArray,
    slope_fwd: FloatArray,
    slope_left: FloatArray,
    pitch: FloatArray,
) -> FloatArray:
    """``T_world_cam`` (n, 4, 4) of the camera at each frame, consistent with the ground truth.

    The world frame is the frame-0 camera's x-z axes (horizontal, as the simulated camera's x and
    z always are) with y pointing down from the frame-0 camera's height. The observer puts a car
    whose ground elevation is ``E`` at camera height
    ``y = h - E + e + (g_f + p) z - g_l x`` (``e`` the ground elevation under the ego, ``g_f``,
    ``g_l`` the road slope forward and left, ``p`` the braking pitch: a linearised tilt), so the
    world height ``y_w = h + e₀ - E`` is ``y + g_l x - (g_f + p) z + e₀ - e`` and, with
    :func:`ego_world_pose` ``(xₑ, zₑ, a)``::

        T_world_cam = [[ cos a, 0, sin a,        xₑ    ],
                       [ g_l,   1, -(g_f + p),   e₀ - e],
                       [-sin a, 0, cos a,        zₑ    ],
                       [ 0,     0, 0,            1     ]]

    — affine (a turn about the vertical and a shear of y), exact for the simulator: a parked car
    maps to one world pose in every frame. ``ego`` (n, ≥3) ``[X, Y, ψ]``, the others (n,).
    """
    xza = ego_world_pose(ego, wobble)
    n = len(xza)
    c, s = np.cos(xza[:, 2]), np.sin(xza[:, 2])
    out = np.zeros((n, 4, 4))
    out[:, 0, 0], out[:, 0, 2], out[:, 0, 3] = c, s, xza[:, 0]
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = slope_left, 1.0, -(slope_fwd + pitch)
    out[:, 1, 3] = ground[0] - ground
    out[:, 2, 0], out[:, 2, 2], out[:, 2, 3] = -s, c, xza[:, 1]
    out[:, 3, 3] = 1.0
    return out
