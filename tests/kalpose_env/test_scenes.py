"""Tests of the synthetic scene simulator (kalpose_env.scenes)."""

from __future__ import annotations

import numpy as np
import pytest

from kalpose_env.geometry import KITTI_IMAGE_H, KITTI_IMAGE_W, YAW, Z, angle_diff
from kalpose_env.scenes import (
    KIND_CROSSING,
    KIND_ONCOMING,
    KIND_PARKED,
    KIND_SAME,
    KIND_TURNING,
    occluded_fraction,
    occlusion_level,
    project_boxes,
    scene_stats,
    synthetic_tracks,
)
from kalpose_env.tracks import Track


@pytest.fixture(scope="module")
def all_tracks() -> list[Track]:
    return synthetic_tracks(range(21), seed=0)


def _key(tr: Track) -> tuple[int, int, int]:
    return (tr.sequence, tr.track_id, int(tr.frames[0]))


def _same(a: list[Track], b: list[Track]) -> bool:
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        if _key(x) != _key(y) or not np.array_equal(x.gt, y.gt):
            return False
        if not (np.array_equal(x.occlusion, y.occlusion) and np.array_equal(x.truncation, y.truncation)):
            return False
    return True


def test_deterministic_and_seed_dependent() -> None:
    a = synthetic_tracks([0, 5], seed=3)
    b = synthetic_tracks([0, 5], seed=3)
    c = synthetic_tracks([0, 5], seed=4)
    assert _same(a, b)
    assert not _same(a, c)


def test_sequence_independent_of_batch() -> None:
    alone = synthetic_tracks([3], seed=1)
    batch = synthetic_tracks([1, 2, 3], seed=1)
    assert alone and _same(alone, [t for t in batch if t.sequence == 3])
    assert {t.sequence for t in batch} == {1, 2, 3}


def test_unknown_option_rejected() -> None:
    with pytest.raises(TypeError):
        synthetic_tracks([0], seed=0, no_such_option=1)


def test_track_structure(all_tracks: list[Track]) -> None:
    keys = set()
    for tr in all_tracks:
        assert np.all(np.diff(tr.frames) == 1)
        assert tr.frames[0] >= 0
        assert np.all(tr.gt[:, YAW] >= -np.pi) and np.all(tr.gt[:, YAW] < np.pi)
        assert np.all(tr.gt[:, Z] > 2.0) and np.all(tr.gt[:, Z] < 90.0)
        assert np.all(np.abs(tr.gt[:, 1] - 1.65) < 1.0)  # bottom centre near the road
        assert np.all(tr.dims == tr.dims[0])  # constant box per car
        for k, v in tr.extra.items():
            assert len(v) == len(tr), k
        keys.add(_key(tr))
    assert len(keys) == len(all_tracks)


def test_kitti_like_statistics(all_tracks: list[Track]) -> None:
    st = scene_stats(all_tracks)
    assert 18.0 <= st["depth_median"] <= 32.0
    assert st["depth_max"] > 60.0
    z = np.concatenate([t.gt[:, Z] for t in all_tracks])
    assert np.mean(z > 60.0) > 0.01
    assert 400 <= st["tracks"] <= 900
    assert 20_000 <= st["boxes"] <= 35_000
    assert 30.0 <= st["length_mean"] <= 75.0
    assert 20.0 <= st["length_median"] <= 50.0
    assert st["length_p10"] <= 20.0
    assert 60.0 <= st["length_p90"] <= 150.0
    dims = np.array([t.dims[0] for t in all_tracks])
    assert np.allclose(dims.mean(0), [1.53, 1.63, 3.88], atol=0.1)


def test_heading_matches_motion(all_tracks: list[Track]) -> None:
    """Ego-motion compensated displacement points along the heading for moving cars."""
    errs = []
    for tr in all_tracks:
        if len(tr) < 2:
            continue
        ex, ez, ea = (tr.extra["ego_pose"][:, k] for k in range(3))
        x, z = tr.gt[:, 0], tr.gt[:, Z]
        wx = ex + np.cos(ea) * x + np.sin(ea) * z
        wz = ez - np.sin(ea) * x + np.cos(ea) * z
        wyaw = tr.gt[:, YAW] + ea
        dx, dz = np.diff(wx), np.diff(wz)
        moving = (tr.extra["speed"][1:] > 2.0) & (tr.extra["speed"][:-1] > 2.0)
        if not moving.any():
            continue
        # KITTI heading vector (cos ry, -sin ry): motion angle in ry convention is atan2(-dz, dx)
        motion = np.arctan2(-dz, dx)
        mid = wyaw[:-1] + 0.5 * angle_diff(wyaw[1:], wyaw[:-1])
        errs.append(np.abs(angle_diff(motion, mid))[moving])
    e = np.concatenate(errs)
    assert len(e) > 5000
    assert np.median(e) < np.deg2rad(0.5)
    assert np.mean(e < np.deg2rad(3.0)) > 0.99


def test_speed_matches_displacement(all_tracks: list[Track]) -> None:
    """World displacement per frame equals the car's speed times DT (≈, incl. parked = 0)."""
    ratios = []
    for tr in all_tracks:
        if len(tr) < 2:
            continue
        ex, ez, ea = (tr.extra["ego_pose"][:, k] for k in range(3))
        x, z = tr.gt[:, 0], tr.gt[:, Z]
        wx = ex + np.cos(ea) * x + np.sin(ea) * z
        wz = ez - np.sin(ea) * x + np.cos(ea) * z
        step = np.hypot(np.diff(wx), np.diff(wz))
        if tr.extra["kind"][0] == KIND_PARKED:
            assert np.all(step < 1e-6)
            assert np.all(tr.extra["speed"] == 0.0)
            continue
        v = tr.extra["speed"][1:]
        ok = v > 2.0
        ratios.append(step[ok] / (v[ok] * 0.1))
    r = np.concatenate(ratios)
    assert np.median(np.abs(r - 1.0)) < 0.05


def test_truncation_and_image_overlap(all_tracks: list[Track]) -> None:
    trunc = np.concatenate([t.truncation for t in all_tracks])
    assert np.all((trunc >= 0.0) & (trunc <= 1.0))
    assert 0.02 < np.mean(trunc > 0.0) < 0.5
    box = np.concatenate([t.extra["bbox"] for t in all_tracks])
    assert np.all(box[:, 2] - box[:, 0] >= 2.0) and np.all(box[:, 3] - box[:, 1] >= 2.0)
    assert np.all((box[:, 0] >= 0) & (box[:, 2] <= KITTI_IMAGE_W))
    assert np.all((box[:, 1] >= 0) & (box[:, 3] <= KITTI_IMAGE_H))
    # truncated boxes touch the image border
    t_box = box[trunc > 0.05]
    border = (
        (t_box[:, 0] <= 0.5) | (t_box[:, 2] >= KITTI_IMAGE_W - 0.5) | (t_box[:, 3] >= KITTI_IMAGE_H - 0.5)
    )
    border |= t_box[:, 1] <= 0.5
    assert np.all(border)


def test_occlusion_levels(all_tracks: list[Track]) -> None:
    occ = np.concatenate([t.occlusion for t in all_tracks])
    frac = np.concatenate([t.extra["occluded_fraction"] for t in all_tracks])
    share = np.bincount(occ, minlength=4) / len(occ)
    assert set(np.unique(occ)) == {0, 1, 2, 3}
    assert share[0] > 0.3 and share[3] < 0.2
    # events only raise the level computed from boxes
    assert np.all(occ >= occlusion_level(frac))


def test_scenario_kinds_present(all_tracks: list[Track]) -> None:
    kinds = {int(t.extra["kind"][0]) for t in all_tracks}
    assert {KIND_SAME, KIND_ONCOMING, KIND_CROSSING, KIND_TURNING, KIND_PARKED} <= kinds
    onc = [t for t in all_tracks if t.extra["kind"][0] == KIND_ONCOMING]
    # oncoming cars face the camera: heading about +pi/2 (towards -z) when seen ahead
    yaw = np.concatenate([t.gt[:, YAW] for t in onc])
    assert np.median(np.abs(angle_diff(yaw, np.full_like(yaw, np.pi / 2)))) < 0.3
    same = [t for t in all_tracks if t.extra["kind"][0] == KIND_SAME]
    yaw = np.concatenate([t.gt[:, YAW] for t in same])
    assert np.median(np.abs(angle_diff(yaw, np.full_like(yaw, -np.pi / 2)))) < 0.3
    # crossing cars drive across the view: heading about 0 or pi
    cross = [t for t in all_tracks if t.extra["kind"][0] == KIND_CROSSING]
    yaw = np.concatenate([t.gt[:, YAW] for t in cross])
    assert np.median(np.abs(np.cos(yaw))) > 0.9
    # turning cars change heading by a lot; some cars change lanes; cars stop at lights
    turned = [
        np.ptp(np.unwrap(t.gt[:, YAW] + t.extra["ego_pose"][:, 2]))
        for t in all_tracks
        if t.extra["kind"][0] == KIND_TURNING
    ]
    assert max(turned) > 1.2
    assert any(t.extra["lane_change"].any() for t in all_tracks)
    moving = [t for t in all_tracks if t.extra["kind"][0] in (KIND_SAME, KIND_ONCOMING)]
    assert any((t.extra["speed"] < 0.1).any() and (t.extra["speed"] > 5).any() for t in moving)
    ego = np.concatenate([t.extra["ego_speed"] for t in all_tracks])
    assert ego.max() <= 15.5 and (ego < 0.1).any()


def test_project_boxes_geometry() -> None:
    gt = np.array([[0.0, 1.65, 20.0, -np.pi / 2], [0.0, 1.65, 20.0, 0.0], [-40.0, 1.65, 10.0, 0.0]])
    dims = np.array([[1.5, 1.6, 4.0]] * 3)
    box, clipped, trunc = project_boxes(gt, dims)
    # seen from behind: width ~ fx * w / z_near
    assert box[0, 2] - box[0, 0] == pytest.approx(721.5377 * 1.6 / 18.0, rel=1e-6)
    # seen from the side it is wider
    assert box[1, 2] - box[1, 0] > box[0, 2] - box[0, 0]
    assert trunc[0] == 0.0 and trunc[2] == 1.0
    assert np.all(clipped[:2] == box[:2])


def test_occluded_fraction_union() -> None:
    frame = np.array([0, 0, 0, 1])
    boxes = np.array([[0, 0, 100, 100], [0, 0, 50, 100], [50, 0, 100, 100], [0, 0, 100, 100]], float)
    dist = np.array([30.0, 10.0, 10.0, 5.0])
    f = occluded_fraction(frame, boxes, dist, shrink=0.0)
    assert f[0] == pytest.approx(1.0)  # two half-covers make a full cover
    assert f[1] == 0.0 and f[3] == 0.0  # nearest ones / other frames are not covered
    assert list(occlusion_level(np.array([0.1, 0.3, 0.6, 0.9]))) == [0, 1, 2, 3]
