"""KITTI tracking: reading ``label_02`` ground truth and detection result files, and association.

Label line (17 fields, space separated)::

    frame track_id type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y

Detection result line (KITTI tracking result format, 18 fields; ``track_id`` may be -1)::

    frame track_id type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y score

Only ``Car`` objects are used. A gap in a GT track splits it (a window never spans a missing frame).
Malformed lines raise :class:`KittiFormatError` naming ``file:line``: a wrong number of fields (a
result line has exactly 18: one extra column is refused, not ignored, since nothing says which
column it is), a non-numeric or non-finite value, and a depth ``z <= 0`` on a line that does not
mark the object truncated. An object at or behind the camera plane can only be partly in view (the
labels hold a few such truncated cars, vans and trucks passing the camera; ``DontCare`` regions sit
at z = -1 and are exempt), so an untruncated one, or a detection of unknown truncation (-1), is
most likely a file in another frame (LiDAR: z up, z < 0 for every car).

Ego poses (``ego_poses/SSSS.txt``, optional): one line per frame, the 12 numbers of the row-major
3×4 ``T_world_cam`` (camera 2 → the first frame's camera 2; ORB-SLAM3 stereo, metric). Tracks carry
them per frame (:attr:`~kalpose_env.tracks.Track.T_world_cam`); without an ``ego_poses/`` folder
they get the identity (a warning is logged).

The ``file`` detector associates detections to GT Car tracks frame by frame with the Hungarian
algorithm on 3D centre distance, gated at ``max(gate_m, gate_rel * z_gt)`` (monocular depth error
grows with depth); a GT frame left unmatched is a missed detection.
"""

from __future__ import annotations

import logging
import math
import re
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from kalpose_env.geometry import KITTI_FX, POSE_DIM
from kalpose_env.result_names import sequence_files
from kalpose_env.tracks import Track, split_at_gaps

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: Focal length of P2 per KITTI tracking training sequence (from the calibration files).
SEQUENCE_FX: Final[dict[int, float]] = {15: 707.0493, 19: 718.3351, 20: 718.856}
CAR: Final[str] = "Car"
N_LABEL_FIELDS: Final[int] = 17
N_RESULT_FIELDS: Final[int] = 18
#: Numbers per line of an ego-pose file (row-major 3×4 ``T_world_cam``).
N_POSE_FIELDS: Final[int] = 12
#: Name of a per-sequence result file: ``NNNN.txt``.
_RESULT_FILE: Final[re.Pattern[str]] = re.compile(r"\d{4}\.txt")

log = logging.getLogger(__name__)


class KittiFormatError(ValueError):
    """A malformed KITTI label or detection line; the message starts with ``file:line``."""


@dataclass(frozen=True)
class KittiObjects:
    """Parsed rows of one file (only the requested types), as arrays.

    Object-format files (one file per image) carry no frame or track id: ``frame`` holds the frame
    index the caller passed and ``track_id`` is -1.
    """

    frame: npt.NDArray[np.int64]
    track_id: npt.NDArray[np.int64]
    truncated: FloatArray
    occluded: npt.NDArray[np.int64]
    dims: FloatArray  # (n, 3) h, w, l
    pose: FloatArray  # (n, 4) x, y, z, rotation_y
    score: FloatArray
    type_name: npt.NDArray[np.str_] = field(default_factory=lambda: np.zeros(0, dtype="<U1"))
    alpha: FloatArray = field(default_factory=lambda: np.zeros(0))
    bbox: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))  # (n, 4) x1, y1, x2, y2 pixels

    def __len__(self) -> int:
        return len(self.frame)


#: Fields of an object-format line (one file per image): ``type truncated occluded alpha x1 y1 x2 y2
#: h w l x y z rotation_y [score]``.
N_OBJECT_LABEL_FIELDS: Final[int] = 15


#: Type of the regions the labels leave unannotated (their 3D fields are placeholders).
DONT_CARE: Final[str] = "DontCare"


def _parse_rows(
    path: Path,
    allowed: tuple[int, ...],
    n_fields: int,
    type_col: int,
    types: Iterable[str] | None,
    what: str,
    depth_cols: tuple[int, int] | None = None,
) -> tuple[list[str], FloatArray]:
    """Type names and numeric columns (all fields but the type, the first ``n_fields`` kept) of the
    lines of ``path`` whose type is in ``types`` (``None``: every type). ``depth_cols`` = (z,
    truncated) columns of the numeric row: a row with z <= 0 that is not marked truncated is
    refused (module doc)."""
    want = None if types is None else set(types)
    lowered = set() if want is None else {t.lower() for t in want}
    names: list[str] = []
    rows: list[list[float]] = []
    text = path.read_text(encoding="utf-8", errors="replace")
    if "\x00" in text:  # UTF-16 (or binary): every field would read as garbage or as another type
        raise KittiFormatError(
            f"{path}: holds NUL bytes (UTF-16 or a binary file?): KITTI files are plain text, "
            "ASCII or UTF-8; save it as UTF-8"
        )
    seen: dict[tuple[str, ...], int] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in allowed:
            raise KittiFormatError(
                f"{path}:{lineno}: expected {n_fields} fields ({what} format), "
                f"got {len(parts)}: {line.strip()!r}"
            )
        if want is not None and parts[type_col] not in want:
            if parts[type_col].lower() in lowered:  # 'car' for 'Car': the class would vanish silently
                raise KittiFormatError(
                    f"{path}:{lineno}: object type {parts[type_col]!r}: KITTI's class names are "
                    f"case-sensitive ({', '.join(sorted(want))}): {line.strip()!r}"
                )
            continue
        try:
            vals = list(map(float, parts[:type_col] + parts[type_col + 1 : n_fields]))
        except ValueError as exc:
            raise KittiFormatError(f"{path}:{lineno}: non-numeric field ({exc}): {line.strip()!r}") from None
        if not all(map(math.isfinite, vals)):
            raise KittiFormatError(f"{path}:{lineno}: non-finite value: {line.strip()!r}")
        if type_col > 0 and (vals[0] < 0 or vals[0] != int(vals[0])):
            raise KittiFormatError(f"{path}:{lineno}: frame must be a non-negative integer: {parts[0]!r}")
        if type_col > 1 and (vals[1] != int(vals[1]) or vals[1] < -1 or vals[1] >= 2**53):
            raise KittiFormatError(
                f"{path}:{lineno}: track id must be an integer >= -1 (-1: no id), got {parts[1]!r}"
            )
        key = tuple(parts)
        if parts[type_col] != DONT_CARE and key in seen:
            raise KittiFormatError(
                f"{path}:{lineno}: repeats line {seen[key]} exactly (a duplicated detection would be "
                f"linked and scored twice): {line.strip()!r}"
            )
        seen.setdefault(key, lineno)
        if depth_cols is not None and parts[type_col] != DONT_CARE:
            z, trunc = vals[depth_cols[0]], vals[depth_cols[1]]
            if z <= 0 and not trunc > 0:
                raise KittiFormatError(
                    f"{path}:{lineno}: depth z = {z:g} <= 0 with truncated = {trunc:g}: an object not "
                    "marked truncated lies in front of the camera (KITTI rectified camera-2 frame, "
                    f"z forward; is the file in another frame, e.g. LiDAR?): {line.strip()!r}"
                )
            h, w, length = vals[depth_cols[0] - 5 : depth_cols[0] - 2]  # the box: before x, y, z
            if min(h, w, length) <= 0:
                raise KittiFormatError(
                    f"{path}:{lineno}: box size h, w, l = {h:g}, {w:g}, {length:g}: each must be > 0 "
                    f"metres (only DontCare rows may have none): {line.strip()!r}"
                )
        names.append(parts[type_col])
        rows.append(vals)
    a = np.asarray(rows, dtype=np.float64) if rows else np.zeros((0, n_fields - 1))
    return names, a


def _objects(
    names: list[str], a: FloatArray, frame: FloatArray, track_id: FloatArray, with_score: bool
) -> KittiObjects:
    # columns from 'truncated' on: 0 trunc 1 occ 2 alpha 3-6 bbox 7 h 8 w 9 l 10 x 11 y 12 z 13 ry [14 score]
    return KittiObjects(
        frame=frame.astype(np.int64),
        track_id=track_id.astype(np.int64),
        truncated=np.clip(a[:, 0], 0.0, 1.0),
        occluded=np.clip(a[:, 1], 0, 3).astype(np.int64),
        dims=a[:, 7:10].copy(),
        pose=a[:, 10:14].copy(),
        score=a[:, 14].copy() if with_score else np.ones(len(a)),
        type_name=np.asarray(names, dtype=str) if names else np.zeros(0, dtype="<U1"),
        alpha=a[:, 2].copy(),
        bbox=a[:, 3:7].copy(),
    )


def parse_kitti_file(path: Path, with_score: bool, types: Iterable[str] | None = (CAR,)) -> KittiObjects:
    """Parse a tracking label (17 fields) or result (18 fields) file, keeping rows whose type is in
    ``types`` (``None``: every type).

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        KittiFormatError: on a line with the wrong number of fields, a non-numeric value or a depth
            z <= 0 of an object not marked truncated (module doc).
    """
    n_fields = N_RESULT_FIELDS if with_score else N_LABEL_FIELDS
    what = "result" if with_score else "label"
    # numeric columns: 0 frame 1 id 2 truncated 3 occluded 4 alpha 5-8 bbox 9-11 hwl 12 x 13 y 14 z ...
    names, a = _parse_rows(path, (n_fields,), n_fields, 2, types, what, depth_cols=(14, 2))
    return _objects(names, a[:, 2:], a[:, 0], a[:, 1], with_score)


def parse_kitti_object_file(
    path: Path, with_score: bool, types: Iterable[str] | None = None, frame: int = 0
) -> KittiObjects:
    """Parse an object-format file (one image): labels have 15 fields (a 16th, a score, is ignored),
    detections 16 (the last is the score); rows whose type is in ``types`` (``None``: every type).

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        KittiFormatError: on a line with the wrong number of fields or a non-numeric value.
    """
    n_fields = N_OBJECT_LABEL_FIELDS + 1 if with_score else N_OBJECT_LABEL_FIELDS
    allowed = (n_fields,) if with_score else (n_fields, n_fields + 1)
    names, a = _parse_rows(
        path, allowed, n_fields, 0, types, "object result" if with_score else "object label"
    )
    n = len(a)
    return _objects(names, a, np.full(n, frame, dtype=np.float64), np.full(n, -1.0), with_score)


def label_path(root: Path, sequence: int) -> Path:
    return root / "label_02" / f"{sequence:04d}.txt"


def ego_pose_path(root: Path, sequence: int) -> Path:
    return root / "ego_poses" / f"{sequence:04d}.txt"


def parse_ego_poses(path: Path) -> FloatArray:
    """``T_world_cam`` (F, 4, 4) of every frame of one ego-pose file (one line per frame, 12
    numbers: the row-major 3×4 pose; blank lines are not allowed, frame k is line k+1).

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        KittiFormatError: ``file:line`` on a line without 12 finite numbers or with a singular
            rotation block.
    """
    rows: list[list[float]] = []
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    for lineno, line in enumerate(lines, start=1):
        parts = line.split()
        if len(parts) != N_POSE_FIELDS:
            raise KittiFormatError(
                f"{path}:{lineno}: expected {N_POSE_FIELDS} numbers (row-major 3x4 T_world_cam), "
                f"got {len(parts)}: {line.strip()!r}"
            )
        try:
            vals = list(map(float, parts))
        except ValueError as exc:
            raise KittiFormatError(f"{path}:{lineno}: non-numeric field ({exc}): {line.strip()!r}") from None
        if not all(map(math.isfinite, vals)):
            raise KittiFormatError(f"{path}:{lineno}: non-finite value: {line.strip()!r}")
        rows.append(vals)
    poses = np.zeros((len(rows), 4, 4))
    if rows:
        poses[:, :3, :] = np.asarray(rows, dtype=np.float64).reshape(-1, 3, 4)
        singular = np.flatnonzero(np.abs(np.linalg.det(poses[:, :3, :3])) < 1e-6)  # every frame at once
        if len(singular):
            k = int(singular[0])  # frame k is line k + 1 (no blank lines)
            raise KittiFormatError(f"{path}:{k + 1}: singular rotation block: {lines[k].strip()!r}")
    poses[:, 3, 3] = 1.0
    return poses


#: Where a KITTI tracking root lists each sequence's frame count (``seq empty first count``).
SEQMAP: Final[str] = "splits/training.seqmap"


def seqmap_frame_counts(root: Path) -> dict[int, int]:
    """Frame count per sequence from ``root/splits/training.seqmap`` (its last column); {} when
    the root has none (a partial root: only the checks that need no count then run)."""
    path = root / SEQMAP
    if not path.is_file():
        return {}
    out: dict[int, int] = {}
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        try:
            out[int(parts[0])] = int(parts[3])
        except (IndexError, ValueError):
            raise KittiFormatError(f"{path}:{lineno}: expected 'seq empty first count': {line!r}") from None
    return out


def load_kitti_tracks(root: Path, sequences: Sequence[int]) -> list[Track]:
    """Car tracks of the given sequences from ``root/label_02``, split at gaps, with the ego poses
    of ``root/ego_poses`` (identity, with a warning, when that folder does not exist).

    Raises:
        FileNotFoundError: naming the path tried and ``KALPOSE_KITTI_ROOT`` when the root or a
            label file is missing, or an ego-pose file is missing from an existing ``ego_poses/``.
        KittiFormatError: ``file:line`` on a malformed label or ego-pose line; naming the ego-pose
            file when it has fewer lines than the labels have frames, or (where the root's
            ``splits/training.seqmap`` gives the sequence's frame count) not exactly one line per
            frame: ego poses of another sequence would silently move every world-frame estimate.
    """
    if not (root / "label_02").is_dir():
        raise FileNotFoundError(
            f"KITTI tracking labels not found: {root / 'label_02'} does not exist "
            f"(resolved from {root}); pass kitti_root=... / --kitti-root or set KALPOSE_KITTI_ROOT"
        )
    with_ego = (root / "ego_poses").is_dir()
    if not with_ego:
        log.warning("no ego poses at %s: tracks get the identity T_world_cam", root / "ego_poses")
    tracks: list[Track] = []
    counts = seqmap_frame_counts(root)
    for seq in sequences:
        path = label_path(root, seq)
        if not path.is_file():
            raise FileNotFoundError(
                f"KITTI label file not found: {path} (set KALPOSE_KITTI_ROOT or kitti_root)"
            )
        obj = parse_kitti_file(path, with_score=False)
        fx = SEQUENCE_FX.get(int(seq), KITTI_FX)
        poses: FloatArray | None = None
        if with_ego:
            ppath = ego_pose_path(root, seq)
            if not ppath.is_file():
                raise FileNotFoundError(f"KITTI ego-pose file not found: {ppath}")
            poses = parse_ego_poses(ppath)
            if len(obj.frame) and int(obj.frame.max()) >= len(poses):
                raise KittiFormatError(
                    f"{ppath}: {len(poses)} poses, but {path} labels frame {int(obj.frame.max())}"
                )
            n_frames = counts.get(int(seq))
            if n_frames is not None and len(poses) != n_frames:
                raise KittiFormatError(
                    f"{ppath}: {len(poses)} poses, but sequence {int(seq):04d} has {n_frames} frames "
                    f"({root / SEQMAP}): one pose per frame is needed; are these another sequence's?"
                )
        for tid in np.unique(obj.track_id):
            sel = obj.track_id == tid
            frames = obj.frame[sel]
            if len(np.unique(frames)) != len(frames):
                raise KittiFormatError(f"{path}: track {tid} has two boxes in one frame")
            tracks.extend(
                split_at_gaps(
                    int(seq),
                    int(tid),
                    frames,
                    obj.pose[sel],
                    obj.occluded[sel],
                    obj.truncated[sel],
                    obj.dims[sel],
                    fx=fx,
                    T_world_cam=None if poses is None else poses[frames],
                )
            )
    return tracks


@dataclass
class AssociationStats:
    """How the detections of a file detector matched the GT Car frames."""

    gt_frames: int = 0
    matched: int = 0
    detections: int = 0
    unmatched_detections: int = 0
    sum_dist: float = 0.0
    missing_files: list[str] = field(default_factory=list)

    @property
    def recall(self) -> float:
        return self.matched / self.gt_frames if self.gt_frames else float("nan")

    def summary(self) -> str:
        mean = self.sum_dist / self.matched if self.matched else float("nan")
        miss = f", missing files: {', '.join(self.missing_files)}" if self.missing_files else ""
        return (
            f"association: {self.matched}/{self.gt_frames} GT car frames matched "
            f"(recall {self.recall:.3f}), {self.detections} detections, "
            f"{self.unmatched_detections} unmatched (false positives or other objects), "
            f"mean centre distance {mean:.2f} m{miss}"
        )


#: A sequence's association recall is checked (``FileDetector(min_recall=...)``) from this many
#: ground-truth car frames on (fewer: the recall of a few far cars says little).
RECALL_MIN_FRAMES: Final[int] = 100


class FileDetector:
    """Real detections from per-sequence KITTI tracking result files (``DIR/0000.txt`` ...)."""

    name = "file"

    def __init__(
        self,
        directory: Path,
        score_threshold: float = 0.0,
        gate_m: float = 3.0,
        gate_rel: float = 0.15,
        types: Sequence[str] = (CAR,),
        min_recall: float = 0.2,
        frame_counts: Mapping[int, int] | None = None,
    ) -> None:
        if not 0.0 <= min_recall <= 1.0:
            raise ValueError(f"min_recall must be in [0, 1], got {min_recall}")
        if not directory.is_dir():
            raise FileNotFoundError(f"detections directory not found: {directory}")
        # misnamed result files, broken links and symlink loops are errors naming them
        if not sequence_files(directory):
            raise FileNotFoundError(
                f"no KITTI tracking result files (NNNN.txt) in the detections directory {directory}"
            )
        self.directory = directory
        self.score_threshold = float(score_threshold)
        self.gate_m = float(gate_m)
        self.gate_rel = float(gate_rel)
        self.types = tuple(types)
        self.min_recall = float(min_recall)
        self.frame_counts = dict(frame_counts or {})
        self.stats = AssociationStats()
        #: After :meth:`detect`: the score of the row matched to every frame (0 where missed).
        self.scores: list[FloatArray] = []

    def detect(self, tracks: Sequence[Track], seed: int) -> list[tuple[FloatArray, BoolArray]]:
        """Associate detections to ``tracks`` frame by frame; ``seed`` is unused (real data). The
        matched rows' scores are left in :attr:`scores`.

        Raises:
            FileNotFoundError: the directory has no file for a sequence of ``tracks``, naming them
                and the files it has (a silent all-missed sequence would score as NaN, train on
                nothing, or fit noise to missed frames).
            ValueError: no detection matched any ground-truth car frame (wrong directory, wrong
                frame, wrong type); a sequence's association recall (GT car frames matched) is
                below ``min_recall`` (default 0.2; sequences with at least
                :data:`RECALL_MIN_FRAMES` car frames) — the real detectors here reach 0.48-0.97
                per sequence, the files of the wrong sequences 0.04-0.10 —; a detection in a frame
                beyond the sequence's ``frame_counts`` (another sequence's file). A sequence file
                without detections is only a warning.
        """
        del seed
        self.stats = AssociationStats()
        out: list[tuple[FloatArray, BoolArray]] = [
            (np.zeros((len(t), POSE_DIM)), np.zeros(len(t), dtype=bool)) for t in tracks
        ]
        self.scores = [np.zeros(len(t)) for t in tracks]
        by_seq: dict[int, list[int]] = defaultdict(list)
        per_seq: dict[int, tuple[int, int]] = {}  # matched, GT car frames of each non-empty file
        for i, t in enumerate(tracks):
            by_seq[t.sequence].append(i)
        missing = sorted(seq for seq in by_seq if not (self.directory / f"{seq:04d}.txt").is_file())
        if missing:
            have = sorted(f.name for f in self.directory.iterdir() if _RESULT_FILE.fullmatch(f.name))
            raise FileNotFoundError(
                f"no result file in {self.directory} for sequence(s) "
                f"{', '.join(f'{q:04d}' for q in missing)} (it has {', '.join(have)}); give the "
                "sequences of the files it has (--sequences / --split) or a directory holding them"
            )
        for seq, members in by_seq.items():
            path = self.directory / f"{seq:04d}.txt"
            det = parse_kitti_file(path, with_score=True, types=self.types)
            if len(det) == 0:
                log.warning(
                    "%s holds no %s detections: every frame of its tracks is missed", path, self.types
                )
            n_frames = self.frame_counts.get(int(seq))
            if n_frames is not None and len(det) and int(det.frame.max()) >= n_frames:
                raise ValueError(
                    f"{path}: a detection in frame {int(det.frame.max())}, but sequence {seq:04d} has "
                    f"{n_frames} frames: the file is likely another sequence's (files swapped or renamed?)"
                )
            matched_before, gt_before = self.stats.matched, self.stats.gt_frames
            keep = det.score >= self.score_threshold
            det_frame, det_pose, det_score = det.frame[keep], det.pose[keep], det.score[keep]
            self.stats.detections += int(keep.sum())
            gt_by_frame: dict[int, list[tuple[int, int]]] = defaultdict(list)
            for i in members:
                for k, f in enumerate(tracks[i].frames):
                    gt_by_frame[int(f)].append((i, k))
            det_order = np.argsort(det_frame, kind="stable")
            det_frame, det_pose, det_score = det_frame[det_order], det_pose[det_order], det_score[det_order]
            bounds = np.searchsorted(det_frame, np.arange(det_frame.max() + 2 if len(det_frame) else 1))
            for f, gts in gt_by_frame.items():
                self.stats.gt_frames += len(gts)
                if f + 1 >= len(bounds):
                    continue
                d = det_pose[bounds[f] : bounds[f + 1]]
                d_score = det_score[bounds[f] : bounds[f + 1]]
                if len(d) == 0:
                    continue
                g = np.stack([tracks[i].gt[k] for i, k in gts])
                dist = np.linalg.norm(g[:, None, :3] - d[None, :, :3], axis=-1)
                gate = np.maximum(self.gate_m, self.gate_rel * np.abs(g[:, 2]))[:, None]
                cost = np.where(dist <= gate, dist, 1e6)
                rows, cols = linear_sum_assignment(cost)
                for r, c in zip(rows, cols, strict=True):
                    if cost[r, c] >= 1e6:
                        continue
                    i, k = gts[r]
                    out[i][0][k] = d[c]
                    out[i][1][k] = True
                    self.scores[i][k] = d_score[c]
                    self.stats.matched += 1
                    self.stats.sum_dist += float(dist[r, c])
            self.stats.unmatched_detections = self.stats.detections - self.stats.matched
            if len(det):
                per_seq[seq] = (self.stats.matched - matched_before, self.stats.gt_frames - gt_before)
        if self.stats.gt_frames and not self.stats.matched:
            raise ValueError(
                f"no detection in {self.directory} matched a ground-truth car of sequence(s) "
                f"{', '.join(f'{q:04d}' for q in sorted(by_seq))} ({self.stats.detections} detections, "
                f"{self.stats.gt_frames} car frames): nothing to train, fit or score. Are the files of "
                "these sequences, in the rectified camera-2 frame, with Car rows?"
            )
        low = [
            (seq, m, g)
            for seq, (m, g) in sorted(per_seq.items())
            if g >= RECALL_MIN_FRAMES and m / g < self.min_recall
        ]
        if low:
            shown = "; ".join(
                f"{seq:04d}.txt: recall {m / g:.3f} ({m} of {g} car frames)" for seq, m, g in low
            )
            raise ValueError(
                f"detections in {self.directory} barely match the labels: {shown}, below min_recall "
                f"{self.min_recall:g} (real detectors reach 0.48-0.97 per sequence). Likely cause: the "
                "files of other sequences (swapped or renamed), another coordinate frame or another "
                "object type; training, fits and scores would read a wrong association. Fix the files, "
                "or lower min_recall (detector_kwargs={'min_recall': ...}) if the detector is that weak"
            )
        return out
