r"""The simulated monocular detector as a detector user sees it: KITTI tracking result files.

``simulate_mono_detections(root, sequences, seed)`` measures every ground-truth Car track of the
chosen KITTI tracking sequences with :class:`~kalpose_env.detectors.MonoDetector` and turns each
detected frame into a result line (``frame track_id Car -1 -1 alpha x1 y1 x2 y2 h w l x y z ry
score``), adding what a 3D pose alone lacks — a 2D box, a box size, a confidence — and false
positives. :func:`write_mono_detections` writes one ``NNNN.txt`` per sequence (every sequence gets a
file, empty when nothing was detected). ``kalpose detect`` is the command line.

**3D pose** — exactly the windows' measurements: the same tracks (``label_02`` split at gaps), the
same ``MonoDetector.detect(tracks, seed)`` draw, so ``x y z rotation_y`` of the line of frame ``t``
of a track is ``meas[t]`` of :func:`~kalpose_env.windows.build_windows` (``source="kitti"``,
``detector="mono"``, same seed), and the missed frames (``detected = False``) have no line — nor
would a detection at or behind the camera plane (z ≤ 0: possible in principle for a truncated car
passing the camera, never drawn with seeds 0–2 on the 21 sequences), which no image-based detector
outputs and result files refuse (:func:`~kalpose_env.kitti.parse_kitti_file`). Tracks
shorter than a window are written too (the windows drop them; AP counts them). Everything this
module adds is drawn from its own generators (``track_rng(seed, track, DIMS_TAG)`` per track and one
per sequence for the false positives), so it never shifts the detector's draw.

**Box size** (assumed: ``mono_detector_stats.md`` has no size figures) — a relative error per
dimension ``d ∈ {h, w, l}``, a unit AR(1) process ``e^d`` as the position errors have (the same car
looks alike from frame to frame)::

    d̂_t = d_t · exp(dims_rel_std[d] · k_t · e^d_t),   corr(e^d_t, e^d_{t−1}) = dims_correlation

with ``k_t = occlusion_error_scale[o_t] (1 + truncation_error_scale τ_t)`` of the detector (occluded
and truncated cars are sized worse). The defaults (4 %, 4 %, 5 % for h, w, l) are typical of
published monocular detectors' dimension errors on KITTI (≈ 0.06 m, 0.07 m, 0.2 m for a
1.5 × 1.6 × 3.9 m car).

**2D box** (assumed: a 2D box consistent with the 3D one) — the 8 corners of the *detected* 3D box
projected with the camera model of :func:`kalpose_env.scenes.camera.project_boxes` (KITTI P2 of the
2011_09_26 drives), the image coordinates rescaled about the principal point by ``fx_seq /
KITTI_FX`` for sequences filmed with another focal length (0015, 0019, 0020), clipped to the
1242 × 375 image. A real detector's 2D box is usually tighter than its 3D box's projection, so AP_2D
of these files is only indicative; AP_BEV and AP_3D use the 2D box only through the devkit's
minimum height (25 px moderate).

**Score** (assumed: the stats file has no scores) — a logistic confidence that falls with depth,
occlusion, truncation and the detection's own error (a detector's confidence carries some
information about its localisation quality)::

    score_t = σ(score_bias − score_depth · z_t − score_occlusion · o_t − score_truncation · τ_t
               − score_error · ‖t̂_t − t_t‖ / ‖t_t‖ + score_noise · n_t),   n_t ~ N(0, 1)

(``z, o, τ`` of the ground truth; at the defaults the median score of a visible car is ≈ 0.87 at
10 m, ≈ 0.59 at 40 m, ≈ 0.34 at 30 m when largely occluded, on the 21 KITTI sequences, seed 0).
:func:`track_scores` draws it; the windows dataset carries the same score per frame (``score``),
as a detector user has it.

The error term is what makes the score informative, and a score that tells a filter more about a
frame's error than a real detector's does is a leak of the simulation's hidden truth. The default
``score_error`` = :data:`DEFAULT_SCORE_ERROR` (4.5) is calibrated (:mod:`kalpose_env.score_calibration`,
``kalpose calibrate``) to the more informative of the two real detectors with scores in
``data/detections/``: on the 13 subtrain sequences the Spearman correlation of score and relative
position error within depth bins is −0.33 for PointRCNN and −0.31 to −0.32 for the simulated
detector (seeds 0–2; −0.36 on the synthetic-mono subtrain scenes); the lifted RRC camera
detector's score is uninformative (+0.06). 4.5 keeps both mono scenarios within ±0.05 of
PointRCNN (5 would leave synthetic-mono at −0.38). The value before the calibration,
:data:`OLD_DEFAULT_SCORE_ERROR` (10: Spearman −0.46), is kept as the named
setting :data:`SCORE_PRESETS` ``["old-default"]`` for sensitivity studies
(``score_model=SCORE_PRESETS["old-default"]``). The score is drawn from its own generator, after the
size errors, so ``score_error`` (any score field) changes the scores only: the measurements, misses
and flips of a seed are the same, bit for bit, at every score setting.

**False positives** (assumed: the stats file gives recall but no precision) — per frame of every
sequence (frame count from ``splits/training.seqmap``, else the last label frame + 1) a Poisson
number with mean ``fp_per_frame`` of car-sized boxes (the mean KITTI car ``1.53 × 1.63 × 3.88`` m,
each dimension × exp(N(0, 0.08²))) on the road: depth ``z ~ U(fp_depth_m)``, image column ``u ~ U(0,
1242)`` → ``x = (u − c_x) z / f_x``, bottom height ``y ~ N(1.65, 0.15²)`` (the camera's height above
the road), yaw uniform, score ``σ(N(fp_score_logit, 1))``. Independent from frame to frame. At the
default 0.3 per frame about 12 % of the lines are false positives (precision ≈ 0.88 at score 0 on
the 2.5 detected cars per frame of KITTI tracking).

**Track ids** — ``-1`` (a per-frame detector has no identities, as the PointRCNN files), or with
``write_track_ids`` the ground-truth track id (a perfect tracker); false positives always ``-1``.

Deterministic: the same root, sequences, seed and settings give the same files, byte for byte.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import ClassVar, Final

import numpy as np
import numpy.typing as npt

from kalpose_env.detection_files import format_result_lines, observation_angle, write_text
from kalpose_env.detectors import MonoDetector, ar1_unit, track_rng
from kalpose_env.geometry import KITTI_CX, KITTI_CY, KITTI_FX, KITTI_IMAGE_H, KITTI_IMAGE_W, TRANSLATION, Z
from kalpose_env.kitti import CAR, SEQUENCE_FX, KittiObjects, label_path, load_kitti_tracks, parse_kitti_file
from kalpose_env.scenes.camera import project_boxes
from kalpose_env.tracks import Track

FloatArray = npt.NDArray[np.float64]

#: Default logit lost per unit of relative position error: calibrated to PointRCNN's score (module
#: docstring, :mod:`kalpose_env.score_calibration`).
DEFAULT_SCORE_ERROR: Final[float] = 4.5
#: The default before the calibration (issue #25): a score more informative than any real detector's.
OLD_DEFAULT_SCORE_ERROR: Final[float] = 10.0
#: Named score settings (``score_model`` overrides of :class:`MonoFileModel`) for sensitivity studies:
#: ``default`` (calibrated), ``old-default`` (score_error 10), ``no-error-term`` (score_error 0: the
#: score still falls with depth, occlusion and truncation).
SCORE_PRESETS: Final[dict[str, dict[str, float]]] = {
    "default": {"score_error": DEFAULT_SCORE_ERROR},
    "old-default": {"score_error": OLD_DEFAULT_SCORE_ERROR},
    "no-error-term": {"score_error": 0.0},
}

#: Mean KITTI Car size [h, w, l], metres (false positives).
MEAN_CAR_DIMS: Final[tuple[float, float, float]] = (1.53, 1.63, 3.88)
#: Height of the KITTI camera above the road, metres (false positives' bottom y).
CAMERA_HEIGHT_M: Final[float] = 1.65
TRACKING_SEQMAP: Final[str] = "splits/training.seqmap"


@dataclass(frozen=True)
class MonoFileModel:
    """What the result files add to the mono detector's 3D poses (module docstring for the model).

    Args:
        dims_rel_std: relative 1σ of the h, w, l errors.
        dims_correlation: AR(1) coefficient of the size errors from frame to frame, in (−1, 1).
        score_bias: logit of a visible, untruncated, error-free car at zero depth.
        score_depth: logit lost per metre of depth.
        score_occlusion: logit lost per KITTI occlusion level.
        score_truncation: logit lost per unit of truncation.
        score_error: logit lost per unit of relative position error ‖t̂ − t‖ / ‖t‖ (default
            :data:`DEFAULT_SCORE_ERROR`, calibrated; :data:`OLD_DEFAULT_SCORE_ERROR` before).
        score_noise: 1σ of the logit noise.
        fp_per_frame: mean number of false positives per frame (Poisson).
        fp_depth_m: (near, far) range of the false positives' depth, metres.
        fp_score_logit: mean logit of a false positive's score (1σ = 1).
        write_track_ids: write the ground-truth track id instead of ``-1``.
    """

    dims_rel_std: tuple[float, float, float] = (0.04, 0.04, 0.05)
    dims_correlation: float = 0.9
    score_bias: float = 2.5
    score_depth: float = 0.05
    score_occlusion: float = 0.7
    score_truncation: float = 2.0
    score_error: float = DEFAULT_SCORE_ERROR
    score_noise: float = 0.5
    fp_per_frame: float = 0.3
    fp_depth_m: tuple[float, float] = (5.0, 60.0)
    fp_score_logit: float = -1.5
    write_track_ids: bool = False
    DIMS_TAG: ClassVar[int] = 29
    FP_TAG: ClassVar[int] = 31

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                object.__setattr__(self, f.name, tuple(float(x) for x in v))
        if len(self.dims_rel_std) != 3 or not all(np.isfinite(s) and s >= 0 for s in self.dims_rel_std):
            raise ValueError(
                f"dims_rel_std must be 3 finite non-negative values (h, w, l): {self.dims_rel_std}"
            )
        if not -1.0 < self.dims_correlation < 1.0:
            raise ValueError(f"dims_correlation must lie in (-1, 1), got {self.dims_correlation}")
        lo, hi = self.fp_depth_m
        if not 0.0 < lo <= hi:
            raise ValueError(f"fp_depth_m must satisfy 0 < near <= far, got {self.fp_depth_m}")
        if not (np.isfinite(self.fp_per_frame) and self.fp_per_frame >= 0):
            raise ValueError(f"fp_per_frame must be finite and non-negative, got {self.fp_per_frame}")
        if self.score_noise < 0:
            raise ValueError(f"score_noise must be non-negative, got {self.score_noise}")


def _sigmoid(x: FloatArray) -> FloatArray:
    return np.asarray(1.0 / (1.0 + np.exp(-x)), dtype=np.float64)


def image_boxes(pose: FloatArray, dims: FloatArray, fx: float) -> FloatArray:
    """Image boxes [x1, y1, x2, y2] (n, 4) of 3D boxes: :func:`project_boxes` (KITTI P2) rescaled
    about the principal point by ``fx / KITTI_FX``, clipped to the image."""
    box, _, _ = project_boxes(pose, dims)
    s = float(fx) / KITTI_FX
    c = np.array([KITTI_CX, KITTI_CY, KITTI_CX, KITTI_CY])
    box = c + (box - c) * s
    lo = np.array([0.0, 0.0, 0.0, 0.0])
    hi = np.array([KITTI_IMAGE_W, KITTI_IMAGE_H, KITTI_IMAGE_W, KITTI_IMAGE_H], dtype=np.float64)
    return np.clip(box, lo, hi)


def sequence_frames(root: Path, sequence: int) -> int:
    """Frame count of a KITTI tracking sequence: ``splits/training.seqmap`` (last column), else the
    last frame of its label file + 1."""
    seqmap = root / TRACKING_SEQMAP
    if seqmap.is_file():
        for line in seqmap.read_text(encoding="utf-8").splitlines():
            parts = line.split()
            if len(parts) >= 4 and parts[0].isdigit() and int(parts[0]) == int(sequence):
                return int(parts[3])
    lab = parse_kitti_file(label_path(root, sequence), with_score=False, types=None)
    return int(lab.frame.max(initial=-1)) + 1


def track_scores(
    track: Track,
    meas: FloatArray,
    detected: npt.NDArray[np.bool_],
    seed: int,
    model: MonoFileModel | None = None,
) -> FloatArray:
    """(L,) the confidence of every frame of one measured track (the module docstring's score; 0
    where the detector missed it): the score its result line has, which the windows carry too
    (:func:`kalpose_env.windows.build_windows`, array ``score``)."""
    mdl = model or MonoFileModel()
    n = len(track)
    rng = track_rng(seed, track, mdl.DIMS_TAG)
    rng.standard_normal((n, 3))  # the size errors come first (see _track_rows)
    noise = rng.standard_normal(n)  # score logit noise
    t, t_hat = track.gt[:, TRANSLATION], np.asarray(meas, dtype=np.float64)[:, TRANSLATION]
    rel_err = np.linalg.norm(t_hat - t, axis=1) / np.maximum(np.linalg.norm(t, axis=1), 1e-6)
    logit = (
        mdl.score_bias
        - mdl.score_depth * track.gt[:, Z]
        - mdl.score_occlusion * np.clip(track.occlusion, 0, 3)
        - mdl.score_truncation * np.clip(track.truncation, 0.0, 1.0)
        - mdl.score_error * rel_err
        + mdl.score_noise * noise
    )
    return np.where(np.asarray(detected, dtype=bool), _sigmoid(logit), 0.0)


def _track_rows(
    track: Track,
    meas: FloatArray,
    det: npt.NDArray[np.bool_],
    detector: MonoDetector,
    model: MonoFileModel,
    seed: int,
) -> KittiObjects:
    """The result rows of the detected frames of one track."""
    n = len(track)
    rng = track_rng(seed, track, model.DIMS_TAG)
    w = rng.standard_normal((n, 3))  # size errors (h, w, l); the score noise follows (track_scores)
    k = detector.error_scale(track.occlusion, track.truncation)
    e = ar1_unit(w, model.dims_correlation)
    dims = track.dims * np.exp(np.asarray(model.dims_rel_std) * k[:, None] * e)
    score = track_scores(track, meas, det, seed, model)
    sel = np.flatnonzero(det & (meas[:, Z] > 0))
    pose = meas[sel]
    tid = track.track_id if model.write_track_ids else -1
    m = len(sel)
    return KittiObjects(
        frame=track.frames[sel].astype(np.int64),
        track_id=np.full(m, tid, dtype=np.int64),
        truncated=np.full(m, -1.0),
        occluded=np.full(m, -1, dtype=np.int64),
        dims=dims[sel],
        pose=pose,
        score=score[sel],
        type_name=np.full(m, CAR),
        alpha=observation_angle(pose),
        bbox=image_boxes(pose, dims[sel], track.fx),
    )


def _false_positives(root: Path, sequence: int, fx: float, model: MonoFileModel, seed: int) -> KittiObjects:
    """False positives of one sequence (module docstring)."""
    n_frames = sequence_frames(root, sequence)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(sequence), model.FP_TAG]))
    counts = rng.poisson(model.fp_per_frame, n_frames)
    m = int(counts.sum())
    u = rng.random((m, 4))
    g = rng.standard_normal((m, 5))
    lo, hi = model.fp_depth_m
    z = lo + (hi - lo) * u[:, 0]
    x = (u[:, 1] * KITTI_IMAGE_W - KITTI_CX) * z / fx
    y = CAMERA_HEIGHT_M + 0.15 * g[:, 0]
    yaw = -np.pi + 2.0 * np.pi * u[:, 2]
    pose = np.stack([x, y, z, yaw], axis=1)
    dims = np.asarray(MEAN_CAR_DIMS) * np.exp(0.08 * g[:, 1:4])
    return KittiObjects(
        frame=np.repeat(np.arange(n_frames, dtype=np.int64), counts),
        track_id=np.full(m, -1, dtype=np.int64),
        truncated=np.full(m, -1.0),
        occluded=np.full(m, -1, dtype=np.int64),
        dims=dims,
        pose=pose,
        score=_sigmoid(model.fp_score_logit + g[:, 4]),
        type_name=np.full(m, CAR),
        alpha=observation_angle(pose),
        bbox=image_boxes(pose, dims, fx),
    )


def _concat_sorted(parts: Sequence[KittiObjects]) -> KittiObjects:
    """Rows of ``parts`` ordered by frame, then by score (highest first), deterministic."""
    kept = [p for p in parts if len(p)]
    if not kept:
        return KittiObjects(
            frame=np.zeros(0, dtype=np.int64),
            track_id=np.zeros(0, dtype=np.int64),
            truncated=np.zeros(0),
            occluded=np.zeros(0, dtype=np.int64),
            dims=np.zeros((0, 3)),
            pose=np.zeros((0, 4)),
            score=np.zeros(0),
            type_name=np.zeros(0, dtype="<U3"),
            alpha=np.zeros(0),
            bbox=np.zeros((0, 4)),
        )
    cat = {f.name: np.concatenate([getattr(p, f.name) for p in kept]) for f in fields(KittiObjects)}
    order = np.lexsort((-cat["score"], cat["frame"]))
    return KittiObjects(**{k: v[order] for k, v in cat.items()})


def simulate_mono_detections(
    root: Path,
    sequences: Sequence[int],
    seed: int = 0,
    detector: MonoDetector | None = None,
    model: MonoFileModel | None = None,
) -> dict[int, KittiObjects]:
    """The simulated result rows of every sequence (see the module docstring), ordered by frame.

    Raises:
        FileNotFoundError: the KITTI root or a label file is missing.
    """
    det = detector or MonoDetector()
    mdl = model or MonoFileModel()
    out: dict[int, KittiObjects] = {}
    for seq in sequences:
        tracks = load_kitti_tracks(root, [int(seq)])
        detections = det.detect(tracks, seed)
        parts = [_track_rows(t, m, d, det, mdl, seed) for t, (m, d) in zip(tracks, detections, strict=True)]
        fx = SEQUENCE_FX.get(int(seq), KITTI_FX)
        if mdl.fp_per_frame > 0:
            parts.append(_false_positives(root, int(seq), fx, mdl, seed))
        out[int(seq)] = _concat_sorted(parts)
    return out


def write_mono_detections(
    out_dir: str | Path,
    root: Path,
    sequences: Sequence[int],
    seed: int = 0,
    detector: MonoDetector | None = None,
    model: MonoFileModel | None = None,
) -> list[Path]:
    """Write ``out_dir/NNNN.txt`` for every sequence (atomically); returns the paths written."""
    rows = simulate_mono_detections(root, sequences, seed, detector, model)
    d = Path(out_dir)
    return [write_text(d / f"{seq:04d}.txt", format_result_lines(obj)) for seq, obj in rows.items()]
