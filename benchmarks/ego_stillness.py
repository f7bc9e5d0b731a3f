"""How good are KITTI's ego poses? Parked cars mapped to the world frame should stand still.

python benchmarks/ego_stillness.py            # every 20-frame ground-truth window of a KITTI car

The KITTI ``ego_poses`` are ORB-SLAM3 estimates, not ground truth. A car that does not move is a
fixed point of the world, so its labelled pose mapped through ``T_world_cam``
(:func:`kalpose_env.ego.poses_to_world`) should be the same in every frame; what remains is
label noise plus ego-pose error. Per window of T frames (ground truth, every car, stride 1):

* ``rms drift`` = sqrt(mean over frames of ‖p_w(k) − mean_k p_w‖²), metres;
* ``end drift`` = ‖p_w(T−1) − p_w(0)‖, metres;
* ``yaw drift`` = rms over frames of wrap(θ_w(k) − circular mean θ_w), degrees;

the same numbers in the camera frame show how much those cars move there. A car counts as
parked when its whole track moves less than ``0.3 m/s`` on average in the world frame
(median over the track's frames of the frame-to-frame world speed; a track is longer than its
windows, so the choice is only loosely tied to the figures it selects). Windows are split by
whether the ego moves (camera travel > 2 m over the window): with a still ego the world frame
is the camera frame and the spread is the label noise alone, which gives the floor the moving
windows are compared with (ego-pose share ≈ sqrt(moving² − floor²), on medians).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from kalpose_env.ego import poses_to_world
from kalpose_env.geometry import DT, wrap_angle
from kalpose_env.kitti import load_kitti_tracks
from kalpose_env.paths import kitti_root

FloatArray = npt.NDArray[np.float64]
WINDOW = 20
PARKED_SPEED = 0.3  # m/s, median world-frame speed of the whole track
EGO_MOVING = 2.0  # m of camera travel over the window


def _spread(p: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """rms drift, end drift (m) and rms yaw drift (deg) of windows p (W, T, 4)."""
    pos = p[..., :3]
    rms = np.sqrt(np.mean(np.sum((pos - pos.mean(axis=1, keepdims=True)) ** 2, axis=-1), axis=1))
    end = np.linalg.norm(pos[:, -1] - pos[:, 0], axis=-1)
    yaw = p[..., 3]
    mean = np.arctan2(np.sin(yaw).mean(1), np.cos(yaw).mean(1))
    yaw_rms = np.degrees(np.sqrt(np.mean(wrap_angle(yaw - mean[:, None]) ** 2, axis=1)))
    return rms, end, yaw_rms


def main() -> int:
    tracks = load_kitti_tracks(kitti_root(), range(21))
    rows: dict[str, list[FloatArray]] = {k: [] for k in ("world", "camera", "ego", "depth", "seq")}
    n_parked = 0
    for tr in tracks:
        if len(tr) < WINDOW:
            continue
        w = poses_to_world(tr.gt, tr.T_world_cam)
        speed = np.linalg.norm(np.diff(w[:, :3], axis=0), axis=-1) / DT
        if np.median(speed) >= PARKED_SPEED:
            continue
        n_parked += 1
        idx = np.arange(len(tr) - WINDOW + 1)[:, None] + np.arange(WINDOW)
        rows["world"].append(w[idx])
        rows["camera"].append(tr.gt[idx])
        cam = tr.T_world_cam[idx][..., :3, 3]
        rows["ego"].append(np.linalg.norm(cam[:, -1] - cam[:, 0], axis=-1))
        rows["depth"].append(tr.gt[idx][..., 2].mean(1))
        rows["seq"].append(np.full(len(idx), tr.sequence))
    cat = {k: np.concatenate(v) for k, v in rows.items()}
    moving = cat["ego"] > EGO_MOVING
    print(
        f"KITTI tracking, 21 sequences: {n_parked} parked Car tracks (median world speed < "
        f"{PARKED_SPEED} m/s), {len(moving)} windows of {WINDOW} frames ({moving.sum()} with the ego moving "
        f"> {EGO_MOVING} m over the window, {(~moving).sum()} with it still)\n"
    )
    print(
        "| windows | frame | n | rms drift m (median / p90) | end drift m (median / p90) "
        "| yaw drift ° (median / p90) |"
    )
    print("|---|---|---:|---:|---:|---:|")
    stats = {}
    for label, sel in (("ego moving", moving), ("ego still (label noise floor)", ~moving)):
        for frame in ("world", "camera"):
            rms, end, yaw = _spread(cat[frame][sel])
            stats[(label, frame)] = (rms, end, yaw)
            print(
                f"| {label} | {frame} | {sel.sum()} | {np.median(rms):.3f} / {np.percentile(rms, 90):.3f} | "
                f"{np.median(end):.3f} / {np.percentile(end, 90):.3f} | "
                f"{np.median(yaw):.2f} / {np.percentile(yaw, 90):.2f} |"
            )
    rms_m, _, yaw_m = stats[("ego moving", "world")]
    rms_s, _, yaw_s = stats[("ego still (label noise floor)", "world")]
    # medians: a few slowly creeping "parked" cars (queues at lights) dominate mean squares
    ego_share = np.sqrt(max(np.median(rms_m) ** 2 - np.median(rms_s) ** 2, 0.0))
    yaw_share = np.sqrt(max(np.median(yaw_m) ** 2 - np.median(yaw_s) ** 2, 0.0))
    print(
        f"\nego-pose share of the world-frame drift (medians, moving vs still): ≈ {ego_share:.3f} m rms, "
        f"{yaw_share:.2f}° yaw over {WINDOW} frames (an upper bound: the label noise of a moving "
        f"ego may exceed the still-ego floor); the world frame removes "
        f"{100 * (1 - np.median(rms_m) / np.median(stats[('ego moving', 'camera')][0])):.0f} % of the "
        "camera-frame apparent motion (median rms)"
    )
    d = cat["depth"][moving]
    rel = rms_m / np.maximum(d, 1.0)
    print(
        f"relative to depth (ego moving): median {100 * np.median(rel):.2f} % of the car's depth "
        f"(p90 {100 * np.percentile(rel, 90):.2f} %); median depth {np.median(d):.1f} m"
    )
    print("\nper sequence (ego moving): sequence, windows, median rms drift m, median yaw drift °")
    for s in np.unique(cat["seq"][moving]):
        sel = cat["seq"][moving] == s
        print(f"  {int(s):04d}  {sel.sum():5d}  {np.median(rms_m[sel]):.3f}  {np.median(yaw_m[sel]):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
