r"""Scene context of a window's detections: how much of each detection the frame's nearer detections hide.

A monocular detector errs more on occluded cars (:class:`~kalpose_env.detectors.MonoDetector`'s
error scale grows with the KITTI occlusion level), and occlusion is not in the four numbers of a
detection — but it is in the *frame*: a car is occluded by the nearer cars in front of it, and a
tracker sees every detection of the frame. :func:`window_cover` measures that from detections
only (no ground truth, no occlusion label):

1. every detected frame of every window of the dataset gives a box at its *measured* pose with the
   mean KITTI car size :data:`MEAN_CAR_DIMS` (a detection's own size is not in the windows), one
   box per (sequence, track, frame);
2. the boxes are projected into the image (:func:`~kalpose_env.scenes.camera.project_boxes`, KITTI
   P2) and each box's covered fraction is the share of its 5 × 5 sample points inside the boxes of
   nearer detections of the same frame (:func:`~kalpose_env.scenes.camera.occluded_fraction`)::

       cover_k = |{sample points of box k inside a nearer box of frame k}| / 25     ∈ [0, 1]

Missed frames get 0. On kitti-mono subval the cover of the simulated detector's measurements
correlates with the true occlusion level at 0.62 (mean cover 0.002 / 0.10 / 0.36 for levels
0 / 1 / 2; synthetic-mono: 0.56, 0.008 / 0.27 / 0.29, its vans and trucks occluding undetected).

"The frame's detections" are those in the dataset's windows: a track shorter than the window
length, or a window left out by :meth:`~kalpose_env.windows.WindowsDataset.subset`, hides nothing.
Objects that are never detected (vans, trucks, missed cars) hide nothing either.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

from kalpose_env.scenes.camera import occluded_fraction, project_boxes
from kalpose_env.windows import WindowsDataset

FloatArray = npt.NDArray[np.float64]
#: The box size ``[h, w, l]`` (m) given to every detection: the mean KITTI tracking car.
MEAN_CAR_DIMS: Final[tuple[float, float, float]] = (1.53, 1.63, 3.88)


def frame_numbers(ds: WindowsDataset) -> npt.NDArray[np.int64]:
    """(N, T) sequence frame number of every window position (time-reversed windows count down)."""
    k = np.arange(ds.window, dtype=np.int64)
    if ds.reversed_time:
        k = k[::-1]
    return np.asarray(ds.first_frame, dtype=np.int64)[:, None] + k[None, :]


def window_cover(ds: WindowsDataset) -> FloatArray:
    """(N, T) fraction of each detection's image box covered by nearer detections (module docstring)."""
    n, t = ds.n_windows, ds.window
    out = np.zeros((n, t), dtype=np.float64)
    det = np.asarray(ds.detected, dtype=bool)
    if n == 0 or not det.any():
        return out
    frames = frame_numbers(ds)
    seq = np.broadcast_to(np.asarray(ds.sequence, dtype=np.int64)[:, None], (n, t))
    trk = np.broadcast_to(np.asarray(ds.track, dtype=np.int64)[:, None], (n, t))
    wi, ki = np.nonzero(det)
    keys = np.stack([seq[wi, ki], frames[wi, ki], trk[wi, ki]], axis=1)
    # one box per (sequence, frame, track): overlapping windows repeat the same detection
    uniq, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    pose = np.asarray(ds.meas, dtype=np.float64)[wi[first], ki[first]]
    ok = pose[:, 2] > 0.5  # a box behind or at the camera cannot be projected meaningfully
    frac = np.zeros(len(uniq), dtype=np.float64)
    if ok.any():
        dims = np.broadcast_to(np.asarray(MEAN_CAR_DIMS, dtype=np.float64), (int(ok.sum()), 3))
        _, clipped, _ = project_boxes(pose[ok], np.ascontiguousarray(dims))
        # (sequence, frame) as one frame id; the sequences are < 10⁴ and frames < 10⁶
        fid = uniq[ok, 0] * 1_000_000 + uniq[ok, 1]
        dist = np.linalg.norm(pose[ok, :3], axis=1)
        frac[ok] = occluded_fraction(fid, clipped, dist)
    out[wi, ki] = frac[np.asarray(inverse).reshape(-1)]
    return out
