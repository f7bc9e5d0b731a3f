"""What the ego camera sees of a simulated scene: the scene's vehicles turned into tracks.

:func:`observe` takes the recorded world poses of one scene's moving vehicles and its parked cars
(those within 25 m behind to 110 m ahead of the ego each frame), moves them into the camera
(:func:`~kalpose_env.scenes.camera.world_to_camera`; the height follows the ground elevation under
the car relative to the ego's ground plane, and the camera, ``camera_height`` above the road,
pitches by ``1.5 mrad per m/s²`` of ego acceleration: nose down when braking) and keeps a car in a
frame when it is *in view*: its 2D box overlaps the image by ≥ 2 px each way and its centre depth
is ``min_depth < z < r``, ``r`` being the car's labelling range (drawn per car,
``r = 30 + 55 u²`` m by default: far cars are often not labelled in KITTI, and this gives KITTI's
depth spread). Vans and trucks are never kept. Every vehicle in the image (also beyond its range,
vans, trucks, parked cars) occludes. A car that leaves and comes back is cut into two tracks with
the same id.

The occlusion level is raised by *occluder events* (a pole, a bus or a pedestrian not simulated:
level 2 or 3 for 3–15 frames, about ``occluder_event_rate`` = one event per 150 visible frames).

Per-track metadata in :attr:`Track.extra` (all float arrays of length ``L`` unless noted):
``kind`` (code, :data:`~kalpose_env.scenes.config.KIND_NAMES`), ``speed`` (m/s), ``yaw_rate``
(rad/s, world frame), ``lane_change`` (1 while changing lanes), ``ego_speed`` (m/s), ``ego_pose``
(L, 3) ``[x, z, rotation_y]`` of the camera in the sequence's world frame (the camera frame at
frame 0; the full pose is the track's ``T_world_cam``), ``bbox`` (L, 4) in-image 2D box
``[u1, v1, u2, v2]`` and ``occluded_fraction``.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import DT, KITTI_FX, POSE_DIM, YAW
from kalpose_env.scenes.camera import (
    ego_world_pose,
    ego_world_transform,
    occluded_fraction,
    occlusion_level,
    project_boxes,
    world_to_camera,
)
from kalpose_env.scenes.config import KIND_PARKED
from kalpose_env.scenes.road import elevation
from kalpose_env.scenes.scene import Scene, parked_cars
from kalpose_env.scenes.traffic import World
from kalpose_env.tracks import Track, split_at_gaps


def observe(scene: Scene, world: World, rec: dict[str, npt.NDArray[Any]]) -> list[Track]:
    """Turn one scene's simulated vehicles into tracks as the ego camera sees them."""
    cfg, rng, sequence, n_frames = scene.cfg, scene.rng, scene.sequence, scene.n_frames
    parked = parked_cars(scene)
    warm = cfg.warmup_frames
    ego = world.ego_pose[scene.idx, warm : scene.n_total]
    ego_acc = world.ego_acc[scene.idx, warm : scene.n_total]
    wob = scene.wobble[warm:]
    cars = world.cars
    # moving records (not the ego)
    keep = rec["car"] != scene.ego
    t, car = rec["t"][keep], rec["car"][keep]
    wx, wy, wpsi, speed, lc = (rec[k][keep] for k in ("x", "y", "psi", "v", "lc"))
    # ids local to the scene: rank of the slot among the scene's slots (creation order)
    own = np.flatnonzero(cars.i["seq"][: cars.n] == scene.idx)
    local_id = np.searchsorted(own, car)
    dims = np.stack([cars.f["h"][car], cars.f["w"][car], cars.f["l"][car]], 1)
    other = cars.i["is_other"][car] == 1
    rng_lim = cars.f["range"][car]
    kind = cars.i["kind"][car].astype(np.float64)
    # parked records: cars within the ego's neighbourhood each frame
    ps = parked["s"]
    ego_track_s = world.ego_s[scene.idx, warm : scene.n_total]
    lo = np.searchsorted(ps, ego_track_s - 25.0)
    hi = np.searchsorted(ps, ego_track_s + 110.0)
    cnt = hi - lo
    pt = np.repeat(np.arange(n_frames), cnt)
    ptr = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    pidx = np.repeat(lo, cnt) + (np.arange(cnt.sum()) - np.repeat(ptr, cnt))
    base_id = len(own)
    t = np.concatenate([t, pt])
    car = np.concatenate([local_id, base_id + pidx])
    wx = np.concatenate([wx, parked["x"][pidx]])
    wy = np.concatenate([wy, parked["y"][pidx]])
    wpsi = np.concatenate([wpsi, parked["psi"][pidx]])
    speed = np.concatenate([speed, np.zeros(len(pidx))])
    lc = np.concatenate([lc, np.zeros(len(pidx))])
    dims = np.concatenate([dims, np.stack([parked["h"], parked["w"], parked["l"]], 1)[pidx]])
    other = np.concatenate([other, parked["other"][pidx] > 0])
    rng_lim = np.concatenate([rng_lim, parked["range"][pidx]])
    kind = np.concatenate([kind, np.full(len(pidx), float(KIND_PARKED))])
    # camera frame
    cpsi = ego[t, 2] + wob[t]
    fwd, left, rotation_y = world_to_camera(wx, wy, wpsi, ego[t, 0], ego[t, 1], cpsi)
    waves = scene.waves
    e_car, _, _ = elevation(wx, wy, waves)
    e_ego, gx, gy = elevation(ego[:, 0], ego[:, 1], waves)
    g_f = np.cos(ego[:, 2]) * gx + np.sin(ego[:, 2]) * gy
    g_l = -np.sin(ego[:, 2]) * gx + np.cos(ego[:, 2]) * gy
    pitch = 0.0015 * ego_acc
    rel_h = e_car - e_ego[t] - g_f[t] * fwd - g_l[t] * left
    gt = np.empty((len(t), POSE_DIM))
    gt[:, 0] = -left
    gt[:, 2] = fwd
    gt[:, 1] = cfg.camera_height - rel_h + pitch[t] * fwd
    gt[:, YAW] = rotation_y
    # visibility
    near = (fwd > cfg.min_depth) & (fwd < 120.0)
    idx = np.flatnonzero(near)
    _, clipped, trunc = project_boxes(gt[idx], dims[idx])
    wv = clipped[:, 2] - clipped[:, 0]
    hv = clipped[:, 3] - clipped[:, 1]
    vis_local = (wv >= 2.0) & (hv >= 2.0) & (fwd[idx] < rng_lim[idx])
    # occluders: everything in the image (also beyond the labelling range, trucks, parked)
    occ_local = (wv >= 2.0) & (hv >= 2.0)
    oi = idx[occ_local]
    frac_all = occluded_fraction(t[oi], clipped[occ_local], np.hypot(gt[oi, 0], gt[oi, 2]))
    frac = np.zeros(len(idx))
    frac[occ_local] = frac_all
    sel = vis_local & ~other[idx]
    r = idx[sel]
    r_box, r_trunc, r_frac = clipped[sel], trunc[sel], frac[sel]
    level = occlusion_level(r_frac)
    # group into tracks
    order = np.lexsort((t[r], car[r]))
    r, r_box, r_trunc, r_frac, level = r[order], r_box[order], r_trunc[order], r_frac[order], level[order]
    # occluder events
    n_ev = rng.poisson(cfg.occluder_event_rate * len(r))
    ev_at = np.sort(rng.integers(0, max(len(r), 1), n_ev))
    for a in ev_at:
        dur = int(rng.integers(3, 16))
        lvl = 2 if rng.random() < 0.7 else 3
        seg = slice(int(a), min(int(a) + dur, len(r)))
        same = car[r[seg]] == car[r[a]]
        level[seg] = np.where(same, np.maximum(level[seg], lvl), level[seg])
    ego_world = ego_world_pose(ego, wob)
    ego_T = ego_world_transform(ego, wob, e_ego, g_f, g_l, pitch)
    tracks: list[Track] = []
    ids, starts = np.unique(car[r], return_index=True)
    ends = np.append(starts[1:], len(r))
    for cid, a, b in zip(ids, starts, ends, strict=True):
        rr = r[a:b]
        fr = t[rr]
        pieces = split_at_gaps(
            sequence, int(cid), fr, gt[rr], level[a:b], r_trunc[a:b], dims[rr], KITTI_FX, ego_T[fr]
        )
        yaw_u = np.unwrap(wpsi[rr])
        for pc in pieces:
            o = int(np.searchsorted(fr, pc.frames[0]))
            sl = slice(o, o + len(pc))
            tf = pc.frames
            yr = np.gradient(yaw_u[sl], DT) if len(pc) > 1 else np.zeros(1)
            extra = {
                "kind": kind[rr[sl]],
                "speed": speed[rr[sl]],
                "yaw_rate": yr,
                "lane_change": lc[rr[sl]],
                "ego_speed": ego[tf, 3],
                "ego_pose": ego_world[tf],
                "bbox": r_box[a:b][sl],
                "occluded_fraction": r_frac[a:b][sl],
            }
            tracks.append(replace(pc, extra=extra))
    return tracks
