"""Ground-truth tracks: the common currency between scene sources and the windows dataset.

A :class:`Track` is one vehicle seen in consecutive frames of one sequence, with no frame missing
(a source that has gaps splits the track). Every source (synthetic scenes, linear-gaussian, KITTI
labels) produces a list of tracks; detector models turn a track into measurements; the windows
dataset cuts tracks into fixed-length windows. A track also carries the camera's pose in a fixed
world frame at each of its frames (``T_world_cam``; the identity where a source has no ego motion),
so that filters can remove the ego motion (:mod:`kalpose_env.ego`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from kalpose_env.ego import identity_poses
from kalpose_env.geometry import KITTI_FX, POSE_DIM

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Track:
    """One vehicle over ``L`` consecutive frames of one sequence.

    Attributes:
        sequence: sequence (scene) index within the source.
        track_id: object id within the sequence; unique per (sequence, track_id, first frame).
        frames: (L,) consecutive frame numbers.
        gt: (L, 4) ground-truth pose [x, y, z, yaw] in the camera frame.
        occlusion: (L,) KITTI occlusion level 0 visible, 1 partly, 2 largely, 3 unknown/fully.
        truncation: (L,) fraction of the box outside the image, 0..1.
        dims: (L, 3) box size [h, w, l] in metres.
        fx: focal length of the camera that saw it (pixels).
        extra: per-frame metadata of the source (synthetic scenes: kind, speed, …).
        T_world_cam: (L, 4, 4) pose of the camera in the sequence's world frame at each frame
            (float64; not given: a camera that does not move, the identity).
    """

    sequence: int
    track_id: int
    frames: IntArray
    gt: FloatArray
    occlusion: IntArray
    truncation: FloatArray
    dims: FloatArray
    fx: float = KITTI_FX
    extra: dict[str, FloatArray] = field(default_factory=dict)
    T_world_cam: FloatArray = field(default_factory=lambda: identity_poses(0))

    def __post_init__(self) -> None:
        n = len(self.frames)
        poses = np.asarray(self.T_world_cam, dtype=np.float64)
        if poses.shape == (0, 4, 4):  # not given: a camera that does not move
            poses = identity_poses(n)
        if poses.shape != (n, 4, 4):
            raise ValueError(f"Track T_world_cam must have shape ({n}, 4, 4), got {poses.shape}")
        object.__setattr__(self, "T_world_cam", poses)
        if self.gt.shape != (n, POSE_DIM):
            raise ValueError(f"Track gt must have shape ({n}, {POSE_DIM}), got {self.gt.shape}")
        for name in ("occlusion", "truncation"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"Track {name} must have shape ({n},)")
        if self.dims.shape != (n, 3):
            raise ValueError(f"Track dims must have shape ({n}, 3), got {self.dims.shape}")
        if n > 1 and not np.all(np.diff(self.frames) == 1):
            raise ValueError("Track frames must be consecutive; split tracks at gaps")

    def __len__(self) -> int:
        return len(self.frames)


def split_at_gaps(
    sequence: int,
    track_id: int,
    frames: IntArray,
    gt: FloatArray,
    occlusion: IntArray,
    truncation: FloatArray,
    dims: FloatArray,
    fx: float = KITTI_FX,
    T_world_cam: FloatArray | None = None,
) -> list[Track]:
    """Sort by frame and split wherever a frame is missing: each piece becomes one :class:`Track`.

    ``T_world_cam`` (L, 4, 4) per frame, in the order of ``frames`` (None: identity)."""
    order = np.argsort(frames, kind="stable")
    poses = None if T_world_cam is None else np.asarray(T_world_cam, dtype=np.float64)[order]
    frames, gt = frames[order], gt[order]
    occlusion, truncation, dims = occlusion[order], truncation[order], dims[order]
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    pieces: list[Track] = []
    for idx in np.split(np.arange(len(frames)), breaks):
        if len(idx) == 0:
            continue
        pieces.append(
            Track(
                sequence=sequence,
                track_id=track_id,
                frames=frames[idx].astype(np.int64),
                gt=gt[idx].astype(np.float64),
                occlusion=occlusion[idx].astype(np.int64),
                truncation=truncation[idx].astype(np.float64),
                dims=dims[idx].astype(np.float64),
                fx=fx,
                T_world_cam=identity_poses(len(idx)) if poses is None else poses[idx],
            )
        )
    return pieces
