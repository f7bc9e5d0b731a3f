"""Linked tracks (or a detections folder) → the arrays an unsupervised fit reads, no ground truth.

A self-fit sees what a detector user has: result files. :func:`link_directory` links every
``NNNN.txt`` into tracks exactly as ``kalpose smooth`` does (:func:`kalpose_env.linking.link_tracks`,
the file's ids or gated association). :func:`fit_data` cuts the tracks into chunks of at most
:data:`CHUNK` frames, each starting at a detected frame (the filter starts diffuse there), and
prepares per chunk:

* ``z`` (N, T, 4): the measurements, the yaw resolved for heading flips and outliers by the robust
  smoother's own clean-up (:func:`~agents.kalman.robust.clean_yaw`: consistency with the
  neighbouring frames) and continuous along time; ``valid`` (N, T, 4): detected, and for the yaw
  not an outlier;
* ``depth`` (N, T): the noise's depth argument, a straight line through the chunk's measured
  depths (:func:`depth_argument`);
* the raw ``meas`` / ``detected`` (what a smoother is handed) and the detection ``score``.

It also counts what the fit reports without modelling it: flips and yaw outliers found by the
clean-up, missed frames inside tracks, whether the files have a heading at all (a lifted 2D
detector writes ``rotation_y = 0`` everywhere).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

from agents.kalman.robust import clean_yaw
from kalpose_env.detection_files import read_result_file, sequence_files
from kalpose_env.geometry import POSE_DIM, YAW, Z
from kalpose_env.linking import LINK_PRESETS, LinkedTrack, LinkSettings, link_tracks

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
#: Frames per fitting chunk (longer tracks are cut; each chunk starts diffuse).
CHUNK: Final[int] = 32
#: Fewest detections a chunk needs to enter the fit.
MIN_DETECTIONS: Final[int] = 4
#: Yaw spread (rad) below which the files are taken to carry no heading.
NO_HEADING_STD: Final[float] = 1e-6
#: Median relative second difference of the depth (|z_t − 2 z_{t−1} + z_{t−2}| / z, three
#: consecutive detections) below which a detector gets the LiDAR association gates.
LIDAR_SECOND_DIFF: Final[float] = 0.015
#: Smallest depth argument (m) of the noise std.
MIN_DEPTH: Final[float] = 0.5


@dataclass(frozen=True)
class FitData:
    """Fitting arrays of N chunks of T frames (module docstring); ``scores`` (M,) of every
    detection of the tracks; counts of the tracks and detections seen."""

    z: FloatArray
    valid: BoolArray
    depth: FloatArray
    meas: FloatArray
    detected: BoolArray
    scores: FloatArray
    n_tracks: int
    n_detections: int
    n_flips: int
    n_yaw_outliers: int
    has_heading: bool

    @property
    def n_chunks(self) -> int:
        return int(self.z.shape[0])

    def subset(self, idx: npt.ArrayLike) -> FitData:
        """The chunks ``idx`` (counts kept: they describe the files)."""
        i = np.asarray(idx)
        return FitData(
            self.z[i],
            self.valid[i],
            self.depth[i],
            self.meas[i],
            self.detected[i],
            self.scores,
            self.n_tracks,
            self.n_detections,
            self.n_flips,
            self.n_yaw_outliers,
            self.has_heading,
        )


def link_directory(
    detections: str | Path, link: LinkSettings | str = "mono", sequences: Sequence[int] | None = None
) -> tuple[list[LinkedTrack], FloatArray]:
    """Every track of the folder's result files and the score of every detection row.

    Raises:
        FileNotFoundError: no ``NNNN.txt`` in the folder, or a requested sequence has no file.
    """
    d = Path(detections)
    files = sequence_files(d)
    if not files:
        raise FileNotFoundError(f"no KITTI tracking result files (NNNN.txt) in the detections directory {d}")
    if sequences is not None:
        missing = [int(s) for s in sequences if int(s) not in files]
        if missing:
            raise FileNotFoundError(
                f"no result file for sequence(s) {', '.join(f'{q:04d}' for q in missing)} in {d}"
            )
        files = {int(s): files[int(s)] for s in sequences}
    settings = LINK_PRESETS[link] if isinstance(link, str) else link
    tracks: list[LinkedTrack] = []
    scores: list[FloatArray] = []
    for seq, path in files.items():
        rf = read_result_file(path)
        if len(rf.objects) == 0:
            continue
        tracks += link_tracks(rf.objects, seq, settings, source=str(path))
        scores.append(np.asarray(rf.objects.score, dtype=np.float64))
    return tracks, (np.concatenate(scores) if scores else np.zeros(0))


def depth_second_difference(tracks: Sequence[LinkedTrack]) -> float:
    """Median ``|z_t − 2 z_{t−1} + z_{t−2}| / z_t`` over three consecutive detections (NaN if none):
    the frame-to-frame depth jitter with constant-velocity motion removed."""
    vals = []
    for t in tracks:
        z, d = t.meas[:, Z], t.detected
        ok = d[2:] & d[1:-1] & d[:-2]
        if ok.any():
            sd = np.abs(z[2:] - 2 * z[1:-1] + z[:-2]) / np.maximum(np.abs(z[2:]), 1e-3)
            vals.append(sd[ok])
    return float(np.median(np.concatenate(vals))) if vals else float("nan")


def detector_grade(detections: str | Path, sequences: Sequence[int] | None = None) -> str | None:
    """``"lidar"`` or ``"mono"``: the depth precision of a folder's detector, from its depth jitter
    (:func:`depth_second_difference` of the mono-gated tracks below :data:`LIDAR_SECOND_DIFF`: a
    LiDAR-grade detector); None when no track has three consecutive detections to measure it."""
    tracks, _ = link_directory(detections, "mono", sequences)
    jitter = depth_second_difference(tracks)
    if not np.isfinite(jitter):
        return None
    return "lidar" if jitter < LIDAR_SECOND_DIFF else "mono"


def choose_link(detections: str | Path, sequences: Sequence[int] | None = None) -> str:
    """``"lidar"`` or ``"mono"`` gates for a folder (:func:`detector_grade`; ``"mono"``, the wider
    gates, when the jitter cannot be measured)."""
    return detector_grade(detections, sequences) or "mono"


def depth_argument(z: FloatArray, det: BoolArray) -> FloatArray:
    """The depth the noise std ``σ(d) = s + b d`` of a chunk is evaluated at: the least-squares line
    through the chunk's measured depths (at every frame, missed ones included), at least
    :data:`MIN_DEPTH`; the measured depth itself if fewer than two frames are detected.

    Not the per-frame measured depth: that carries the frame's own depth error, so a far-reading
    error would widen its own σ and the fit would under-estimate the depth noise's correlation
    (on the simulator at ρ = 0.7 the per-frame argument fits ρ_z at the 0.9 cap and the depth
    noise 30 % too high; the line recovers both, ``tests/agents/test_selffit.py``)."""
    t = np.arange(len(z), dtype=np.float64)
    ok = np.asarray(det, dtype=bool)
    if ok.sum() < 2:
        return np.full(len(z), max(float(z[ok][0]) if ok.any() else 20.0, MIN_DEPTH))
    slope, icpt = np.polyfit(t[ok], z[ok], 1)
    return np.asarray(np.maximum(icpt + slope * t, MIN_DEPTH), dtype=np.float64)


def chunk_arrays(
    meas: Sequence[FloatArray], detected: Sequence[BoolArray], chunk: int = CHUNK
) -> tuple[FloatArray, BoolArray]:
    """Tracks (each (L, 4), (L,)) → right-padded chunks (N, T ≤ chunk, 4), (N, T), each starting at a
    detected frame and holding at least :data:`MIN_DETECTIONS` detections."""
    pieces: list[tuple[FloatArray, BoolArray]] = []
    for m, d in zip(meas, detected, strict=True):
        m = np.asarray(m, dtype=np.float64)
        d = np.asarray(d, dtype=bool)
        start = 0
        n = len(d)
        while start < n:
            nz = np.flatnonzero(d[start:])
            if not len(nz):
                break
            s = start + int(nz[0])
            e = min(s + chunk, n)
            if int(d[s:e].sum()) >= MIN_DETECTIONS:
                pieces.append((m[s:e], d[s:e]))
            start = e
    if not pieces:
        return np.zeros((0, 1, POSE_DIM)), np.zeros((0, 1), dtype=bool)
    t = max(len(p[1]) for p in pieces)
    out_m = np.zeros((len(pieces), t, POSE_DIM))
    out_d = np.zeros((len(pieces), t), dtype=bool)
    for i, (m, d) in enumerate(pieces):
        out_m[i, : len(d)] = np.where(d[:, None], m, 0.0)
        out_d[i, : len(d)] = d
    return out_m, out_d


def fit_data(
    meas: Sequence[FloatArray] | FloatArray,
    detected: Sequence[BoolArray] | BoolArray,
    scores: FloatArray | None = None,
    n_tracks: int | None = None,
    chunk: int = CHUNK,
) -> FitData:
    """The fitting arrays (module docstring) of tracks given as measurements (L, 4) and masks (L,)
    (or windows (N, T, 4), (N, T), taken as tracks).

    Raises:
        ValueError: no chunk has :data:`MIN_DETECTIONS` detections (nothing to fit on).
    """
    ms = list(meas)
    ds = list(detected)
    m, d = chunk_arrays(ms, ds, chunk)
    if len(m) == 0:
        raise ValueError(
            f"no track has {MIN_DETECTIONS} detections within {chunk} frames: nothing to fit the noise on"
        )
    n_det = int(sum(int(np.asarray(x, dtype=bool).sum()) for x in ds))
    yaw_det = np.concatenate(
        [np.asarray(mm)[np.asarray(dd, dtype=bool), YAW] for mm, dd in zip(ms, ds, strict=True)]
    )
    has_heading = bool(len(yaw_det) and np.std(yaw_det) > NO_HEADING_STD)
    valid = np.repeat(d[..., None], POSE_DIM, axis=2)
    z = m.copy()
    n_flip = n_out = 0
    if has_heading:
        yc, good, flipped = clean_yaw(m[..., YAW], d)
        z[..., YAW] = np.where(good, yc, 0.0)
        valid[..., YAW] = good
        n_flip = int(flipped.sum())
        n_out = int((d & ~good).sum())
    depth = np.stack([depth_argument(m[i, :, Z], d[i]) for i in range(len(m))])
    sc = np.zeros(0) if scores is None else np.asarray(scores, dtype=np.float64)
    return FitData(
        z=z,
        valid=valid,
        depth=depth,
        meas=m,
        detected=d,
        scores=sc,
        n_tracks=len(ms) if n_tracks is None else int(n_tracks),
        n_detections=n_det,
        n_flips=n_flip,
        n_yaw_outliers=n_out,
        has_heading=has_heading,
    )


def tracks_fit_data(tracks: Sequence[LinkedTrack], scores: FloatArray | None = None) -> FitData:
    """:func:`fit_data` of linked tracks."""
    return fit_data([t.meas for t in tracks], [t.detected for t in tracks], scores, len(tracks))
