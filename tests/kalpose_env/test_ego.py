"""Ego motion: camera ↔ world pose transforms, and the ego poses every source puts in the windows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kalpose_env.ego import (
    check_poses,
    identity_poses,
    invert_poses,
    pose_jacobian,
    poses_to_camera,
    poses_to_world,
    relative_to_first,
    yaw_to_world,
)
from kalpose_env.geometry import wrap_angle
from kalpose_env.kitti import KittiFormatError, load_kitti_tracks, parse_ego_poses
from kalpose_env.scenes import KIND_PARKED, synthetic_tracks
from kalpose_env.windows import _CACHE, build_windows

FLIP = np.array([0.0, 0.0, 0.0, np.pi])


def _rot(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return ry @ rx @ rz


def _random_poses(rng: np.random.Generator, n: int, t: int, tilt: float = 0.05) -> np.ndarray:
    T = identity_poses(n, t)
    for i in range(n):
        for k in range(t):
            T[i, k, :3, :3] = _rot(rng.uniform(-np.pi, np.pi), rng.normal(0, tilt), rng.normal(0, tilt))
    T[..., :3, 3] = rng.normal(0, 200.0, (n, t, 3))
    return T


def _random_pose_values(rng: np.random.Generator, n: int, t: int) -> np.ndarray:
    return np.concatenate([rng.normal(0, 30, (n, t, 3)), rng.uniform(-np.pi, np.pi, (n, t, 1))], -1)


def test_round_trip_is_exact_and_a_flip_stays_a_flip() -> None:
    rng = np.random.default_rng(0)
    T = _random_poses(rng, 40, 20)
    # the simulator's affine (shear of y) poses too
    T[:5, :, 1, 0] = rng.normal(0, 0.05, (5, 20))
    T[:5, :, 1, 2] = rng.normal(0, 0.05, (5, 20))
    p = _random_pose_values(rng, 40, 20)
    w = poses_to_world(p, T)
    np.testing.assert_allclose(poses_to_camera(w, T), p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(poses_to_world(poses_to_camera(p, T), T), p, rtol=0, atol=1e-12)
    flipped = poses_to_world(p + FLIP, T)
    np.testing.assert_allclose(flipped[..., 3] - w[..., 3], np.pi, rtol=0, atol=1e-12)
    back = poses_to_camera(w + FLIP, T)
    np.testing.assert_allclose(back[..., 3] - p[..., 3], np.pi, rtol=0, atol=1e-12)


def test_identity_is_bit_exact() -> None:
    p = _random_pose_values(np.random.default_rng(1), 7, 5) * 3.0  # yaws beyond ±π too
    eye = identity_poses(7, 5)
    assert np.array_equal(poses_to_world(p, eye), p)
    assert np.array_equal(poses_to_camera(p, eye), p)


def test_known_rotation_about_the_vertical() -> None:
    """Ego turned by a about its y axis, at b: position R_y(a) p + b, yaw θ + a (KITTI heading
    (cos θ, 0, -sin θ) turns with the camera)."""
    a, b = 0.7, np.array([3.0, -0.5, 12.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = _rot(a), b
    p = np.array([2.0, 1.5, 20.0, -1.2])
    w = poses_to_world(p, T)
    c, s = np.cos(a), np.sin(a)
    np.testing.assert_allclose(w[:3], [c * 2.0 + s * 20.0 + 3.0, 1.0, -s * 2.0 + c * 20.0 + 12.0], atol=1e-12)
    assert w[3] == pytest.approx(-1.2 + a, abs=1e-12)
    # a car ahead heading along the camera's +x (θ = 0), ego turned left by 90°: world -z, θ_w = π/2
    T[:3, :3] = _rot(np.pi / 2)
    assert poses_to_world(np.array([0.0, 0.0, 10.0, 0.0]), T)[3] == pytest.approx(np.pi / 2, abs=1e-12)


def test_tilted_world_yaw_is_the_heading_projected_on_the_ground() -> None:
    rng = np.random.default_rng(2)
    for _ in range(50):
        A = _rot(rng.uniform(-3, 3), rng.normal(0, 0.1), rng.normal(0, 0.1))
        th = rng.uniform(-np.pi, np.pi)
        hw = A @ np.array([np.cos(th), 0.0, -np.sin(th)])
        T = np.eye(4)
        T[:3, :3] = A
        assert wrap_angle(yaw_to_world(th, T) - np.arctan2(-hw[2], hw[0])) == pytest.approx(0.0, abs=1e-12)


def test_jacobian_and_anchoring() -> None:
    rng = np.random.default_rng(3)
    T = _random_poses(rng, 3, 6, tilt=0.0)  # turns about the vertical: the Jacobian is exact
    p = _random_pose_values(rng, 3, 6)
    J = pose_jacobian(T)
    eps = 1e-6
    for j in range(4):
        dp = np.zeros(4)
        dp[j] = eps
        num = (poses_to_world(p + dp, T) - poses_to_world(p - dp, T)) / (2 * eps)
        np.testing.assert_allclose(num, J[..., :, j], atol=1e-7)
    rel = relative_to_first(T)
    assert np.array_equal(rel[:, 0], identity_poses(3))
    np.testing.assert_allclose(np.einsum("nij,ntjk->ntik", T[:, 0], rel), T, atol=1e-10)
    np.testing.assert_allclose(invert_poses(T) @ T, identity_poses(3, 6), atol=1e-12)


def test_check_poses_errors() -> None:
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 4, 4\)"):
        check_poses(np.zeros((3, 3)))
    bad = identity_poses(2)
    bad[1, 3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        check_poses(bad)
    bad = identity_poses(2)
    bad[0, 2, 2] = 0.0
    with pytest.raises(ValueError, match="singular"):
        check_poses(bad)
    bad = identity_poses(2)
    bad[0, 0, 3] = np.nan
    with pytest.raises(ValueError, match="finite"):
        check_poses(bad)


# ------------------------------------------------------------------------------------------
# the data path carries the poses
# ------------------------------------------------------------------------------------------


def test_synthetic_parked_cars_stay_put_in_the_world() -> None:
    tracks = synthetic_tracks([0, 3, 8], seed=0)
    parked = [t for t in tracks if np.all(t.extra["kind"] == KIND_PARKED) and len(t) > 5]
    assert len(parked) >= 10
    for t in parked:
        w = poses_to_world(t.gt, t.T_world_cam)
        np.testing.assert_allclose(w - w[0], 0.0, atol=1e-9)
        assert np.ptp(t.gt[:, 2]) > 1.0  # they do move in the camera frame
    # the planar part of T_world_cam is the ego pose the simulator reports
    t = parked[0]
    np.testing.assert_allclose(t.T_world_cam[:, 0, 3], t.extra["ego_pose"][:, 0], atol=1e-12)
    np.testing.assert_allclose(t.T_world_cam[:, 2, 3], t.extra["ego_pose"][:, 1], atol=1e-12)


def test_kitti_windows_carry_the_ego_pose_file(kitti_root: Path) -> None:
    ds = build_windows("kitti", "mono", split="all", sequences=[4, 12], kitti_root=kitti_root)
    assert ds.T_world_cam.shape == (ds.n_windows, ds.window, 4, 4)
    assert ds.T_world_cam.dtype == np.float64 and not ds.T_world_cam.flags.writeable
    rows = {s: np.loadtxt(kitti_root / "ego_poses" / f"{s:04d}.txt").reshape(-1, 3, 4) for s in (4, 12)}
    for i in np.linspace(0, ds.n_windows - 1, 25).astype(int):
        seq, f0 = int(ds.sequence[i]), int(ds.first_frame[i])
        np.testing.assert_array_equal(ds.T_world_cam[i, :, :3, :], rows[seq][f0 : f0 + ds.window])
    np.testing.assert_array_equal(
        ds.T_world_cam[..., 3, :], np.broadcast_to([0, 0, 0, 1.0], (*ds.gt.shape[:2], 4))
    )
    # the windows' own operations keep the poses aligned with the frames
    rev = ds.reversed()
    np.testing.assert_array_equal(rev.T_world_cam, ds.T_world_cam[:, ::-1])
    sub = ds.subset(np.array([3, 0]))
    np.testing.assert_array_equal(sub.T_world_cam, ds.T_world_cam[[3, 0]])
    np.testing.assert_array_equal(
        ds.spread(5).T_world_cam,
        ds.subset(np.linspace(0, ds.n_windows - 1, 5).round().astype(int)).T_world_cam,
    )


def test_linear_gaussian_windows_have_identity_poses() -> None:
    ds = build_windows("linear-gaussian", split="subval")
    assert np.array_equal(ds.T_world_cam, identity_poses(ds.n_windows, ds.window))


def _label_root(tmp_path: Path, n_frames: int) -> Path:
    (tmp_path / "label_02").mkdir()
    car = "{f} 1 Car 0 0 -1.5 10 10 50 50 1.5 1.6 3.9 1.0 1.6 20.0 -1.57\n"
    (tmp_path / "label_02" / "0000.txt").write_text("".join(car.format(f=f) for f in range(n_frames)))
    (tmp_path / "ego_poses").mkdir()
    return tmp_path


def test_ego_pose_file_errors_name_file_and_line(tmp_path: Path) -> None:
    root = _label_root(tmp_path, 3)
    line = "1 0 0 0.5 0 1 0 0 0 0 1 2.0\n"
    path = root / "ego_poses" / "0000.txt"
    path.write_text(line + line.replace("2.0", "abc"))
    with pytest.raises(KittiFormatError, match=r"0000\.txt:2: non-numeric"):
        parse_ego_poses(path)
    path.write_text(line + "1 0 0\n")
    with pytest.raises(KittiFormatError, match=r"0000\.txt:2: expected 12 numbers"):
        parse_ego_poses(path)
    path.write_text(line.replace("0.5", "inf"))
    with pytest.raises(KittiFormatError, match=r"0000\.txt:1: non-finite"):
        parse_ego_poses(path)
    path.write_text("0 0 0 0 0 0 0 0 0 0 0 0\n")
    with pytest.raises(KittiFormatError, match=r"0000\.txt:1: singular"):
        parse_ego_poses(path)
    path.write_text(line * 2)  # labels go to frame 2: one pose short
    with pytest.raises(KittiFormatError, match=r"0000\.txt: 2 poses, but .*frame 2"):
        load_kitti_tracks(root, [0])
    path.write_text(line * 3)
    (tr,) = load_kitti_tracks(root, [0])
    np.testing.assert_array_equal(tr.T_world_cam[:, 0, 3], [0.5] * 3)
    path.unlink()
    with pytest.raises(FileNotFoundError, match=r"ego-pose file not found: .*0000\.txt"):
        load_kitti_tracks(root, [0])
    (root / "ego_poses").rmdir()  # no folder at all: identity
    (tr,) = load_kitti_tracks(root, [0])
    assert np.array_equal(tr.T_world_cam, identity_poses(3))
    _CACHE.clear()
