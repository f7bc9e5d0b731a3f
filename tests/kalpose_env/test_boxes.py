"""Box geometry: closed forms, π symmetry and a brute-force (Monte-Carlo) cross-check of the IoUs."""

from __future__ import annotations

import numpy as np
import pytest

from kalpose_env.boxes import (
    BOX_RY,
    bev_corners,
    bev_iou,
    bev_overlap_pairs,
    box3d_overlap_pairs,
    box_corners_3d,
    image_iou,
    image_overlap_pairs,
    iou3d,
    iou3d_pairs,
    make_boxes,
)


def box(x=0.0, y=1.5, z=10.0, h=1.5, w=2.0, l=4.0, ry=0.0):
    return np.array([[x, y, z, h, w, l, ry]])


def test_make_boxes_layout():
    b = make_boxes([[1, 2, 3, 0.5]], [[1.5, 1.6, 3.9]])
    np.testing.assert_array_equal(b, [[1, 2, 3, 1.5, 1.6, 3.9, 0.5]])
    with pytest.raises(ValueError, match="pose has 2 rows but dims has 1"):
        make_boxes(np.zeros((2, 4)), np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"shape \(N, 7\)"):
        bev_iou(np.zeros((2, 6)), box())


def test_corners_closed_form():
    c = box_corners_3d(box(x=1, y=2, z=10, h=1.5, w=2, l=4, ry=0))[0]
    # ry = 0: length along x, width along z; bottom at y, top at y - h
    np.testing.assert_allclose(c[:4], [[3, 2, 11], [3, 2, 9], [-1, 2, 9], [-1, 2, 11]], atol=1e-12)
    np.testing.assert_allclose(c[4:, 1], 0.5)
    np.testing.assert_allclose(c[4:, [0, 2]], c[:4, [0, 2]])
    # ry = π/2: the length axis (cos ry, −sin ry) points to −z
    g = bev_corners(box(x=0, z=0, w=2, l=4, ry=np.pi / 2))[0]
    np.testing.assert_allclose(g, [[1, -2], [-1, -2], [-1, 2], [1, 2]], atol=1e-12)


def test_identical_boxes_iou_one():
    b = box(ry=0.7)
    assert bev_iou(b, b)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert iou3d(b, b)[0, 0] == pytest.approx(1.0, abs=1e-12)
    r = np.array([[10.0, 20.0, 50.0, 80.0]])
    assert image_iou(r, r)[0, 0] == pytest.approx(1.0)


def test_axis_aligned_offsets():
    # l = 4 along x, w = 2 along z: a 1 m shift in x leaves 3 × 2 = 6 of 8 m²: IoU = 6 / 10
    a, b = box(), box(x=1.0)
    assert bev_iou(a, b)[0, 0] == pytest.approx(0.6)
    assert iou3d(a, b)[0, 0] == pytest.approx(0.6)
    # 0.5 m shift in z: 4 × 1.5 = 6 → 0.6 again
    assert bev_iou(a, box(z=10.5))[0, 0] == pytest.approx(0.6)
    # criterion "a": intersection over the first box's own area / volume
    assert bev_overlap_pairs(a, b, "a")[0] == pytest.approx(6 / 8)
    assert box3d_overlap_pairs(a, b, "a")[0] == pytest.approx(6 / 8)
    # disjoint and far apart
    assert bev_iou(a, box(x=10.0))[0, 0] == 0.0
    assert iou3d(a, box(z=50.0))[0, 0] == 0.0


def test_rotation_by_90_degrees():
    # 4 × 2 rectangle against itself turned by 90°: the overlap is the 2 × 2 square: 4 / (8 + 8 − 4)
    a, b = box(), box(ry=np.pi / 2)
    assert bev_iou(a, b)[0, 0] == pytest.approx(1 / 3)
    assert iou3d(a, b)[0, 0] == pytest.approx(1 / 3)
    # a 2 × 2 square and its 45° turn share the regular octagon of apothem 1: area 8·tan(π/8) = 8(√2 − 1)
    s = box(w=2, l=2)
    octagon = 8 * (np.sqrt(2) - 1)
    expected = octagon / (4 + 4 - octagon)
    assert bev_iou(s, box(w=2, l=2, ry=np.pi / 4))[0, 0] == pytest.approx(expected)


def test_height_only_offset():
    # same footprint; h = 1.5, bottoms 0.5 m apart → 1.0 m common height: V = 8, IoU = 8 / (12 + 12 − 8)
    a, b = box(y=1.5), box(y=2.0)
    assert bev_iou(a, b)[0, 0] == pytest.approx(1.0)
    assert iou3d(a, b)[0, 0] == pytest.approx(0.5)
    # boxes stacked on top of each other (y down, box spans [y − h, y]) do not overlap
    assert iou3d(box(y=1.5), box(y=0.0))[0, 0] == 0.0


def test_rotation_by_pi_is_symmetric():
    rng = np.random.default_rng(3)
    a = np.column_stack(
        [
            rng.uniform(-2, 2, 30),
            rng.uniform(1, 2, 30),
            rng.uniform(8, 12, 30),
            rng.uniform(1, 2, 30),
            rng.uniform(1, 2.5, 30),
            rng.uniform(3, 5, 30),
            rng.uniform(-np.pi, np.pi, 30),
        ]
    )
    b = a[rng.permutation(30)]
    flipped = a.copy()
    flipped[:, BOX_RY] += np.pi
    np.testing.assert_allclose(iou3d(flipped, b), iou3d(a, b), atol=1e-12)
    np.testing.assert_allclose(bev_iou(flipped, b), bev_iou(a, b), atol=1e-12)
    # the corner set is the same, only in another order
    ca, cf = box_corners_3d(a), box_corners_3d(flipped)
    np.testing.assert_allclose(np.sort(ca.reshape(30, -1), 1), np.sort(cf.reshape(30, -1), 1), atol=1e-12)


def test_image_iou_closed_form():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    assert image_iou(a, [[5.0, 0.0, 15.0, 10.0]])[0, 0] == pytest.approx(50 / 150)
    assert image_iou(a, [[10.0, 0.0, 20.0, 10.0]])[0, 0] == 0.0  # touching edges: no overlap
    assert image_iou(a, [[20.0, 20.0, 30.0, 30.0]])[0, 0] == 0.0
    # a region covering the box: intersection over the box's own area is 1
    assert image_overlap_pairs(a, [[-5.0, -5.0, 50.0, 50.0]], "a")[0] == pytest.approx(1.0)


def test_matrix_shapes_and_pairs():
    rng = np.random.default_rng(0)
    a = box(x=0.0).repeat(3, 0) + rng.normal(0, 0.5, (3, 7)) * [1, 0, 1, 0, 0, 0, 1]
    b = box(x=0.3).repeat(5, 0) + rng.normal(0, 0.5, (5, 7)) * [1, 0, 1, 0, 0, 0, 1]
    m = iou3d(a, b)
    assert m.shape == (3, 5)
    np.testing.assert_allclose(bev_iou(a, b), bev_iou(b, a).T, atol=1e-12)
    np.testing.assert_allclose(iou3d_pairs(a, b[:3]), np.diag(m[:, :3]), atol=1e-12)
    assert iou3d(np.zeros((0, 7)), b).shape == (0, 5)


def _inside(points, boxes):
    """Points (P, 3) inside each box (B boxes) → (B, P), by coordinates in the box's own frame."""
    d = points[None, :, :] - boxes[:, None, :3]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    # length axis (cos, −sin), width axis (sin, cos) in (x, z)
    u = d[..., 0] * c - d[..., 2] * s
    v = d[..., 0] * s + d[..., 2] * c
    h, w, l = boxes[:, 3:4], boxes[:, 4:5], boxes[:, 5:6]
    return (np.abs(u) <= l / 2) & (np.abs(v) <= w / 2) & (d[..., 1] <= 0) & (d[..., 1] >= -h)


def test_monte_carlo_cross_check():
    """IoUs of random, overlapping box pairs against a Monte-Carlo estimate (no polygons involved)."""
    rng = np.random.default_rng(42)
    n_pts = 200_000
    for _ in range(12):
        a = np.array(
            [[0, 1.6, 10, rng.uniform(1.2, 2), rng.uniform(1.4, 2), rng.uniform(3, 5), rng.uniform(-3, 3)]]
        )
        b = a.copy()
        b[0, [0, 1, 2]] += rng.normal(0, [0.8, 0.3, 0.8])
        b[0, 3:6] *= rng.uniform(0.8, 1.2, 3)
        b[0, 6] = rng.uniform(-3, 3)
        lo = np.array([-4.0, -1.0, 6.0])
        hi = np.array([4.0, 3.0, 14.0])
        pts = lo + (hi - lo) * rng.random((n_pts, 3))
        ins = _inside(pts, np.vstack([a, b]))
        inter, union = (ins[0] & ins[1]).sum(), (ins[0] | ins[1]).sum()
        mc3d = inter / union
        assert iou3d(a, b)[0, 0] == pytest.approx(mc3d, abs=0.01)
        # BEV: the same points with the heights made irrelevant
        flat = pts.copy()
        flat[:, 1] = 0.0
        tall = np.vstack([a, b])
        tall[:, 1], tall[:, 3] = 1.0, 2.0
        ins = _inside(flat, tall)
        mcbev = (ins[0] & ins[1]).sum() / (ins[0] | ins[1]).sum()
        assert bev_iou(a, b)[0, 0] == pytest.approx(mcbev, abs=0.01)
