"""Box geometry in the KITTI camera frame: 3D corners and the overlaps (IoU) of the KITTI benchmark.

Frame: rectified camera 2, x right, y down, z forward, metres. A 3D box is the row
``[x, y, z, h, w, l, ry]`` (:data:`BOX_DIM` columns, indices ``BOX_*``): ``(x, y, z)`` is the centre of
the box's *bottom* face, ``h w l`` its height, width and length, ``ry`` the yaw around the y axis. The
box spans ``[y − h, y]`` vertically (y points down), and in the ground plane (x, z) its corners are

    (x, z) + R(ry) · (±l/2, ±w/2),     R(ry) = [[cos ry, sin ry], [−sin ry, cos ry]]

so the length axis points along (cos ry, −sin ry), as in the devkit's ``toPolygon``
(``evaluate_object.cpp``). A 2D image box is ``[x1, y1, x2, y2]`` in pixels.

Overlaps, as the devkit computes them (``criterion`` ``"union"`` is the IoU; ``"a"`` divides by the
first box's own area or volume, which the devkit uses for detections inside DontCare regions):

- image: I = max(0, min(x2) − max(x1)) · max(0, min(y2) − max(y1)); IoU = I / (A_a + A_b − I).
- bird's-eye view: I = area(P_a ∩ P_b) of the rotated rectangles in the (x, z) plane;
  IoU = I / (A_a + A_b − I).
- 3D: V = area(P_a ∩ P_b) · max(0, min(y_a, y_b) − max(y_a − h_a, y_b − h_b));
  IoU = V / (h_a w_a l_a + h_b w_b l_b − V).

Pair functions (``*_pairs``) take aligned arrays (row i of ``a`` against row i of ``b``); the matrix
functions (``bev_iou``, ``iou3d``, ``image_iou``) give all N×M pairs. Polygon intersections are
computed by shapely 2's vectorised functions, only for pairs whose circumscribed circles meet (the
others have zero overlap). A zero denominator (degenerate boxes) gives overlap 0.
:func:`same_size_iou3d` is the pair 3D IoU of two boxes of one size (an estimated pose against the
true pose with the true size), vectorised in numpy without shapely for the millions of frames an RL
reward scores.
"""

from __future__ import annotations

from typing import Final, Literal

import numpy as np
import numpy.typing as npt
import shapely

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
Criterion = Literal["union", "a"]

BOX_X, BOX_Y, BOX_Z, BOX_H, BOX_W, BOX_L, BOX_RY = range(7)
#: Columns of a 3D box row: x, y, z (bottom centre), h, w, l, rotation_y.
BOX_DIM: Final[int] = 7


def make_boxes(pose: npt.ArrayLike, dims: npt.ArrayLike) -> FloatArray:
    """Boxes ``(N, 7)`` from poses ``(N, 4)`` ``[x, y, z, ry]`` and sizes ``(N, 3)`` ``[h, w, l]``
    (the layout of :class:`kalpose_env.kitti.KittiObjects`)."""
    p = np.asarray(pose, dtype=np.float64).reshape(-1, 4)
    d = np.asarray(dims, dtype=np.float64).reshape(-1, 3)
    if len(p) != len(d):
        raise ValueError(f"pose has {len(p)} rows but dims has {len(d)}")
    return np.concatenate([p[:, :3], d, p[:, 3:4]], axis=1)


def _as_boxes(boxes: npt.ArrayLike, name: str = "boxes") -> FloatArray:
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim == 1 and b.shape[0] == BOX_DIM:
        b = b[None]
    if b.ndim != 2 or b.shape[1] != BOX_DIM:
        raise ValueError(f"{name} must have shape (N, {BOX_DIM}) [x y z h w l ry], got {b.shape}")
    return b


def _as_rects(rects: npt.ArrayLike, name: str = "boxes") -> FloatArray:
    r = np.asarray(rects, dtype=np.float64)
    if r.ndim == 1 and r.shape[0] == 4:
        r = r[None]
    if r.ndim != 2 or r.shape[1] != 4:
        raise ValueError(f"{name} must have shape (N, 4) [x1 y1 x2 y2], got {r.shape}")
    return r


def bev_corners(boxes: npt.ArrayLike) -> FloatArray:
    """Ground-plane corners ``(N, 4, 2)`` as (x, z), in the devkit's order: local (l/2, w/2),
    (l/2, −w/2), (−l/2, −w/2), (−l/2, w/2) turned by R(ry) and moved to (x, z)."""
    b = _as_boxes(boxes)
    half_l, half_w = b[:, BOX_L] / 2, b[:, BOX_W] / 2
    lx = np.stack([half_l, half_l, -half_l, -half_l], axis=1)
    lz = np.stack([half_w, -half_w, -half_w, half_w], axis=1)
    c, s = np.cos(b[:, BOX_RY])[:, None], np.sin(b[:, BOX_RY])[:, None]
    x = c * lx + s * lz + b[:, BOX_X, None]
    z = -s * lx + c * lz + b[:, BOX_Z, None]
    return np.stack([x, z], axis=-1)


def box_corners_3d(boxes: npt.ArrayLike) -> FloatArray:
    """Corners ``(N, 8, 3)`` (x, y, z): the four bottom corners (at y) in :func:`bev_corners` order,
    then the four top corners (at y − h) in the same order."""
    b = _as_boxes(boxes)
    g = bev_corners(b)
    y_bottom = np.repeat(b[:, BOX_Y, None], 4, axis=1)
    y_top = y_bottom - b[:, BOX_H, None]
    bottom = np.stack([g[..., 0], y_bottom, g[..., 1]], axis=-1)
    top = np.stack([g[..., 0], y_top, g[..., 1]], axis=-1)
    return np.concatenate([bottom, top], axis=1)


def bev_area(boxes: npt.ArrayLike) -> FloatArray:
    """Ground-plane area |w · l| of each box."""
    b = _as_boxes(boxes)
    return np.abs(b[:, BOX_W] * b[:, BOX_L])


def bev_intersection_pairs(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Area of P_a[i] ∩ P_b[i] in the (x, z) plane for aligned pairs (shapely, vectorised)."""
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    if len(a) != len(b):
        raise ValueError(f"aligned pairs need equal lengths, got {len(a)} and {len(b)}")
    out = np.zeros(len(a))
    if len(a) == 0:
        return out
    ra = 0.5 * np.hypot(a[:, BOX_L], a[:, BOX_W])
    rb = 0.5 * np.hypot(b[:, BOX_L], b[:, BOX_W])
    dist = np.hypot(a[:, BOX_X] - b[:, BOX_X], a[:, BOX_Z] - b[:, BOX_Z])
    near = np.flatnonzero(dist < ra + rb)
    if len(near):
        pa = shapely.polygons(bev_corners(a[near]))
        pb = shapely.polygons(bev_corners(b[near]))
        out[near] = shapely.area(shapely.intersection(pa, pb))
    return out


def _ratio(num: FloatArray, den: FloatArray) -> FloatArray:
    with np.errstate(divide="ignore", invalid="ignore"):
        r = num / den
    return np.where(den > 0, r, 0.0)


def bev_overlap_pairs(
    a: npt.ArrayLike, b: npt.ArrayLike, criterion: Criterion = "union", bev_inter: FloatArray | None = None
) -> FloatArray:
    """Bird's-eye-view overlap of aligned pairs: I / (A_a + A_b − I), or I / A_a for ``"a"``
    (``bev_inter``: I when already computed by :func:`bev_intersection_pairs`)."""
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    inter = bev_intersection_pairs(a, b) if bev_inter is None else bev_inter
    area_a = bev_area(a)
    den = area_a if criterion == "a" else area_a + bev_area(b) - inter
    return _ratio(inter, den)


def height_overlap_pairs(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Vertical overlap max(0, min(y_a, y_b) − max(y_a − h_a, y_b − h_b)) of aligned pairs (y down,
    bottom at y)."""
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    top = np.maximum(a[:, BOX_Y] - a[:, BOX_H], b[:, BOX_Y] - b[:, BOX_H])
    bottom = np.minimum(a[:, BOX_Y], b[:, BOX_Y])
    return np.maximum(0.0, bottom - top)


def box3d_overlap_pairs(
    a: npt.ArrayLike, b: npt.ArrayLike, criterion: Criterion = "union", bev_inter: FloatArray | None = None
) -> FloatArray:
    """3D overlap of aligned pairs: V / (V_a + V_b − V), or V / V_a for ``"a"``, with
    V = BEV intersection × height overlap and V_a = h_a w_a l_a (``bev_inter`` as in
    :func:`bev_overlap_pairs`)."""
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    bev = bev_intersection_pairs(a, b) if bev_inter is None else bev_inter
    inter = bev * height_overlap_pairs(a, b)
    vol_a = a[:, BOX_H] * a[:, BOX_W] * a[:, BOX_L]
    den = vol_a if criterion == "a" else vol_a + b[:, BOX_H] * b[:, BOX_W] * b[:, BOX_L] - inter
    return _ratio(inter, den)


def image_overlap_pairs(a: npt.ArrayLike, b: npt.ArrayLike, criterion: Criterion = "union") -> FloatArray:
    """Image-box overlap of aligned pairs ``[x1, y1, x2, y2]`` (no +1 pixel): I / (A_a + A_b − I), or
    I / A_a for ``"a"``; 0 where the boxes do not overlap."""
    a, b = _as_rects(a, "a"), _as_rects(b, "b")
    if len(a) != len(b):
        raise ValueError(f"aligned pairs need equal lengths, got {len(a)} and {len(b)}")
    w = np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0])
    h = np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1])
    hit = (w > 0) & (h > 0)
    inter = np.where(hit, w * h, 0.0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    den = area_a if criterion == "a" else area_a + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
    return np.where(hit, _ratio(inter, den), 0.0)


def _all_pairs(n: int, m: int) -> tuple[IntArray, IntArray]:
    return np.repeat(np.arange(n), m), np.tile(np.arange(m), n)


def bev_iou(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Bird's-eye-view IoU of every pair, ``(N, M)``."""
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    i, j = _all_pairs(len(a), len(b))
    return bev_overlap_pairs(a[i], b[j]).reshape(len(a), len(b))


def iou3d(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """3D IoU of every pair, ``(N, M)``."""
    a, b = _as_boxes(a, "a"), _as_boxes(b, "b")
    i, j = _all_pairs(len(a), len(b))
    return box3d_overlap_pairs(a[i], b[j]).reshape(len(a), len(b))


def image_iou(a: npt.ArrayLike, b: npt.ArrayLike) -> FloatArray:
    """Image-box IoU of every pair, ``(N, M)``."""
    a, b = _as_rects(a, "a"), _as_rects(b, "b")
    i, j = _all_pairs(len(a), len(b))
    return image_overlap_pairs(a[i], b[j]).reshape(len(a), len(b))


def iou3d_pairs(est: npt.ArrayLike, gt: npt.ArrayLike) -> FloatArray:
    """3D IoU of each estimated box with its own ground-truth box (aligned rows), ``(N,)``."""
    return box3d_overlap_pairs(est, gt)


# ---------------------------------------------------------------------- same-size pairs, vectorised
#: Pairs per vectorised block of :func:`same_size_iou3d` (bounds the (N, 24) temporaries).
_SAME_SIZE_CHUNK: Final[int] = 1 << 16


def _rect_corners(
    x: np.ndarray, z: np.ndarray, ry: np.ndarray, l: np.ndarray, w: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) x and z of the bird's-eye corners, in order around the rectangle, as kalpose_env.boxes:
    the length axis along (cos ry, −sin ry), the width axis along (sin ry, cos ry)."""
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    hu = (l / 2)[:, None] * np.array([1.0, 1.0, -1.0, -1.0])
    hv = (w / 2)[:, None] * np.array([1.0, -1.0, -1.0, 1.0])
    return x[:, None] + c * hu + s * hv, z[:, None] - s * hu + c * hv


def _inside(
    px: np.ndarray, pz: np.ndarray, x: np.ndarray, z: np.ndarray, ry: np.ndarray, l: np.ndarray, w: np.ndarray
) -> np.ndarray:
    """(N, M) whether the points ``(px, pz)`` (N, M) lie in the rectangles (boundary included)."""
    c, s = np.cos(ry)[:, None], np.sin(ry)[:, None]
    dx, dz = px - x[:, None], pz - z[:, None]
    tol = 1e-9 * (1.0 + l)[:, None]
    inside: np.ndarray = (np.abs(dx * c - dz * s) <= (l / 2)[:, None] + tol) & (
        np.abs(dx * s + dz * c) <= (w / 2)[:, None] + tol
    )
    return inside


def _bev_intersection(a: np.ndarray, b: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """(N,) area of the intersection of the bird's-eye rectangles of poses ``a``, ``b`` (N, 4), both of
    size ``dims`` (N, 3) ``[h, w, l]``: the convex polygon whose vertices are the corners of each
    rectangle inside the other and the crossings of their edges, ordered by angle around their
    centroid, shoelace area (unused candidate slots repeat the first vertex and add nothing)."""
    n = len(a)
    w, l = dims[:, 1], dims[:, 2]
    ax, az = _rect_corners(a[:, 0], a[:, 2], a[:, 3], l, w)
    bx, bz = _rect_corners(b[:, 0], b[:, 2], b[:, 3], l, w)
    in_b = _inside(ax, az, b[:, 0], b[:, 2], b[:, 3], l, w)
    in_a = _inside(bx, bz, a[:, 0], a[:, 2], a[:, 3], l, w)
    # edge i of a: p + t r, edge j of b: q + u s, as (N, 4, 1) against (N, 1, 4)
    px, pz = ax[:, :, None], az[:, :, None]
    rx, rz = (np.roll(ax, -1, axis=1) - ax)[:, :, None], (np.roll(az, -1, axis=1) - az)[:, :, None]
    qx, qz = bx[:, None, :], bz[:, None, :]
    sx, sz = (np.roll(bx, -1, axis=1) - bx)[:, None, :], (np.roll(bz, -1, axis=1) - bz)[:, None, :]
    cross = rx * sz - rz * sx
    dx, dz = qx - px, qz - pz
    ok = np.abs(cross) > 1e-12
    safe = np.where(ok, cross, 1.0)
    t = (dx * sz - dz * sx) / safe
    u = (dx * rz - dz * rx) / safe
    eps = 1e-12
    hit = ok & (t >= -eps) & (t <= 1 + eps) & (u >= -eps) & (u <= 1 + eps)
    cx, cz = (px + t * rx).reshape(n, 16), (pz + t * rz).reshape(n, 16)
    xs = np.concatenate([ax, bx, cx], axis=1)  # (N, 24) candidate vertices
    zs = np.concatenate([az, bz, cz], axis=1)
    valid = np.concatenate([in_b, in_a, hit.reshape(n, 16)], axis=1)
    cnt = valid.sum(axis=1)
    den = np.maximum(cnt, 1)
    mx = np.where(valid, xs, 0.0).sum(axis=1) / den
    mz = np.where(valid, zs, 0.0).sum(axis=1) / den
    ang = np.where(valid, np.arctan2(zs - mz[:, None], xs - mx[:, None]), np.inf)
    order = np.argsort(ang, axis=1)
    vs = np.take_along_axis(valid, order, axis=1)
    xs = np.take_along_axis(xs, order, axis=1)
    zs = np.take_along_axis(zs, order, axis=1)
    xs = np.where(vs, xs, xs[:, :1])
    zs = np.where(vs, zs, zs[:, :1])
    nx, nz = np.roll(xs, -1, axis=1), np.roll(zs, -1, axis=1)
    area = 0.5 * np.abs((xs * nz - nx * zs).sum(axis=1))
    res: np.ndarray = np.where(cnt >= 3, area, 0.0)
    return res


def same_size_iou3d(est: npt.ArrayLike, gt: npt.ArrayLike, dims: npt.ArrayLike) -> np.ndarray:
    """3D IoU of ``box(est, dims)`` and ``box(gt, dims)``, shape ``est.shape[:-1]``, exactly as
    :func:`kalpose_env.boxes.iou3d_pairs` (the devkit's boxes) for two boxes of one size:
    ``V = A∩ · max(0, h − |y_e − y_g|)``, ``IoU = V / (2 h w l − V)``."""
    e = np.asarray(est, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    d = np.asarray(dims, dtype=np.float64)
    if e.shape != g.shape or e.shape[-1:] != (4,) or d.shape != (*e.shape[:-1], 3):
        raise ValueError(
            f"same_size_iou3d needs est, gt (..., 4), dims (..., 3); got {e.shape}, {g.shape}, {d.shape}"
        )
    lead = e.shape[:-1]
    e, g, d = e.reshape(-1, 4), g.reshape(-1, 4), d.reshape(-1, 3)
    out = np.empty(len(e))
    for lo in range(0, len(e), _SAME_SIZE_CHUNK):
        sl = slice(lo, lo + _SAME_SIZE_CHUNK)
        h, w, l = d[sl, 0], d[sl, 1], d[sl, 2]
        inter = _bev_intersection(e[sl], g[sl], d[sl]) * np.maximum(0.0, h - np.abs(e[sl, 1] - g[sl, 1]))
        den = 2.0 * h * w * l - inter
        out[sl] = np.where(den > 0, inter / np.where(den > 0, den, 1.0), 0.0)
    return out.reshape(lead)
