"""The inputs of the KITTI AP evaluation: ground truth and detections as one :class:`EvalSet`.

- ground truth: a KITTI tracking root (``label_02/NNNN.txt``; sequences chosen by the caller) or a
  directory of object-format label files, one per image (``000000.txt`` …);
- detections: a directory of KITTI tracking result files (``NNNN.txt``, last field the score) or of
  object-format files (16 fields, last the score), the same layout as the ground truth.
With tracking inputs every frame of a sequence is one image (the frame count from
``splits/training.seqmap`` when the root has it, else the last frame seen + 1), and the tracking
DontCare rows (h w l = −1000, x y z = −10 −1 −1) are rewritten to the object convention (h w l = −1,
x y z = −1000, ry = −10) so that they do not hide every BEV false positive of their frame.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

from kalpose_env.boxes import BOX_DIM, make_boxes
from kalpose_env.kitti import (
    KittiFormatError,
    KittiObjects,
    parse_kitti_file,
    parse_kitti_object_file,
    seqmap_frame_counts,
)

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

EVAL_CLASS: Final[str] = "car"
NEIGHBOUR_CLASS: Final[str] = "van"
DONTCARE: Final[str] = "dontcare"
#: Ground-truth roles: another type (no part), the neighbouring class (ignored), the class.
GT_OTHER, GT_NEIGHBOUR, GT_CLASS = -1, 0, 1
#: Object-benchmark 3D fields of a DontCare region: h w l, then x y z ry.
DONTCARE_DIMS: Final[tuple[float, float, float]] = (-1.0, -1.0, -1.0)
DONTCARE_POSE: Final[tuple[float, float, float, float]] = (-1000.0, -1000.0, -1000.0, -10.0)

# evaluation set


@dataclass(frozen=True)
class EvalSet:
    """Ground truth and detections of every evaluation image, concatenated image by image (rows of one
    image in file order). Boxes are ``[x, y, z, h, w, l, ry]`` (:mod:`kalpose_env.boxes`), image boxes
    ``[x1, y1, x2, y2]``."""

    n_images: int
    gt_image: IntArray
    gt_class: IntArray  # GT_CLASS (car), GT_NEIGHBOUR (van), GT_OTHER
    gt_dontcare: BoolArray
    gt_truncated: FloatArray
    gt_occluded: IntArray
    gt_bbox: FloatArray
    gt_box: FloatArray
    det_image: IntArray
    det_is_class: BoolArray
    det_bbox: FloatArray
    det_box: FloatArray
    det_score: FloatArray

    @classmethod
    def from_images(cls, images: Sequence[tuple[KittiObjects, KittiObjects]]) -> EvalSet:
        """One image per ``(ground truth, detections)`` pair of parsed objects (all types kept)."""
        gts = [g for g, _ in images]
        dets = [d for _, d in images]
        gt_image = np.repeat(np.arange(len(images)), [len(g) for g in gts])
        det_image = np.repeat(np.arange(len(images)), [len(d) for d in dets])
        gt_types = _cat_names([g.type_name for g in gts])
        det_types = _cat_names([d.type_name for d in dets])
        gt_class = np.full(len(gt_types), GT_OTHER, dtype=np.int64)
        gt_class[gt_types == EVAL_CLASS] = GT_CLASS
        gt_class[gt_types == NEIGHBOUR_CLASS] = GT_NEIGHBOUR
        return cls(
            n_images=len(images),
            gt_image=gt_image.astype(np.int64),
            gt_class=gt_class,
            gt_dontcare=gt_types == DONTCARE,
            gt_truncated=_cat([g.truncated for g in gts], (0,)),
            gt_occluded=_cat([g.occluded for g in gts], (0,)).astype(np.int64),
            gt_bbox=_cat([g.bbox for g in gts], (0, 4)),
            gt_box=_cat([make_boxes(g.pose, g.dims) for g in gts], (0, BOX_DIM)),
            det_image=det_image.astype(np.int64),
            det_is_class=det_types == EVAL_CLASS,
            det_bbox=_cat([d.bbox for d in dets], (0, 4)),
            det_box=_cat([make_boxes(d.pose, d.dims) for d in dets], (0, BOX_DIM)),
            det_score=_cat([d.score for d in dets], (0,)),
        )


def _cat(parts: Sequence[npt.NDArray[np.generic]], empty_shape: tuple[int, ...]) -> FloatArray:
    kept = [p for p in parts if len(p)]
    return np.concatenate(kept).astype(np.float64) if kept else np.zeros(empty_shape)


def _cat_names(parts: Sequence[npt.NDArray[np.str_]]) -> npt.NDArray[np.str_]:
    kept = [p for p in parts if len(p)]
    return np.char.lower(np.concatenate(kept).astype(str)) if kept else np.zeros(0, dtype="<U1")


# ----------------------------------------------------------------------------------------------------
# loading


def _first_field_count(files: Sequence[Path]) -> int | None:
    """Number of fields of the first non-empty line among ``files`` (None: all empty)."""
    for f in files:
        with f.open(encoding="utf-8", errors="replace") as fh:
            for line in fh:
                parts = line.split()
                if parts:
                    return len(parts)
    return None


def _tracking_label_dir(gt: Path) -> Path | None:
    """``gt/label_02`` for a tracking root; ``gt`` itself when it holds tracking label files."""
    if (gt / "label_02").is_dir():
        return gt / "label_02"
    files = sorted(gt.glob("*.txt"))
    if files and all(re.fullmatch(r"\d{4}", f.stem) for f in files) and _first_field_count(files) == 17:
        return gt
    return None


def _subset(obj: KittiObjects, sel: npt.NDArray[np.bool_] | IntArray) -> KittiObjects:
    return KittiObjects(
        frame=obj.frame[sel],
        track_id=obj.track_id[sel],
        truncated=obj.truncated[sel],
        occluded=obj.occluded[sel],
        dims=obj.dims[sel],
        pose=obj.pose[sel],
        score=obj.score[sel],
        type_name=obj.type_name[sel],
        alpha=obj.alpha[sel],
        bbox=obj.bbox[sel],
    )


def _tracking_dontcare_to_object(obj: KittiObjects) -> KittiObjects:
    """Rewrite the 3D fields of DontCare rows to the object benchmark's convention (2D box kept)."""
    dc = np.char.lower(obj.type_name.astype(str)) == DONTCARE if len(obj) else np.zeros(0, dtype=bool)
    if not dc.any():
        return obj
    dims, pose = obj.dims.copy(), obj.pose.copy()
    dims[dc] = DONTCARE_DIMS
    pose[dc] = DONTCARE_POSE
    return KittiObjects(
        frame=obj.frame,
        track_id=obj.track_id,
        truncated=obj.truncated,
        occluded=obj.occluded,
        dims=dims,
        pose=pose,
        score=obj.score,
        type_name=obj.type_name,
        alpha=obj.alpha,
        bbox=obj.bbox,
    )


def _split_frames(obj: KittiObjects, n_frames: int) -> list[KittiObjects]:
    order = np.argsort(obj.frame, kind="stable")  # file order kept within a frame
    bounds = np.searchsorted(obj.frame[order], np.arange(n_frames + 1))
    return [_subset(obj, order[bounds[f] : bounds[f + 1]]) for f in range(n_frames)]


def load_tracking(
    label_dir: Path, detections: Path, sequences: Sequence[int] | None = None, root: Path | None = None
) -> EvalSet:
    """Every frame of the chosen sequences as one image: labels ``label_dir/NNNN.txt``, detections
    ``detections/NNNN.txt`` (tracking result format). ``sequences=None``: every sequence with both a
    label and a detection file. ``root``: where ``splits/training.seqmap`` gives the frame counts.

    Raises:
        FileNotFoundError: a label or detection file of a requested sequence is missing.
        KittiFormatError: a malformed line (``file:line``) or a detection beyond its sequence's frames.
    """
    if sequences is None:
        have = {int(f.stem) for f in detections.glob("*.txt") if re.fullmatch(r"\d{4}", f.stem)}
        sequences = sorted(s for s in have if (label_dir / f"{s:04d}.txt").is_file())
        if not sequences:
            raise FileNotFoundError(
                f"no sequence has both a label file in {label_dir} and detections in {detections}"
            )
    counts = seqmap_frame_counts(root if root is not None else label_dir.parent)
    images: list[tuple[KittiObjects, KittiObjects]] = []
    for seq in sequences:
        lab_path, det_path = label_dir / f"{seq:04d}.txt", detections / f"{seq:04d}.txt"
        for p, what in ((lab_path, "label"), (det_path, "detection")):
            if not p.is_file():
                raise FileNotFoundError(f"KITTI tracking {what} file not found for sequence {seq}: {p}")
        gt = _tracking_dontcare_to_object(parse_kitti_file(lab_path, with_score=False, types=None))
        det = parse_kitti_file(det_path, with_score=True, types=None)
        last = max(int(gt.frame.max(initial=-1)), int(det.frame.max(initial=-1))) + 1
        n = counts.get(int(seq), last)
        if len(det) and int(det.frame.max()) >= n:
            raise KittiFormatError(
                f"{det_path}: frame {int(det.frame.max())} is beyond sequence {seq}'s {n} frames"
            )
        if len(gt) and int(gt.frame.max()) >= n:
            raise KittiFormatError(
                f"{lab_path}: frame {int(gt.frame.max())} is beyond the seqmap's {n} frames"
            )
        images.extend(zip(_split_frames(gt, n), _split_frames(det, n), strict=True))
    return EvalSet.from_images(images)


def load_object_dirs(gt_dir: Path, det_dir: Path) -> EvalSet:
    """One image per ``gt_dir/*.txt`` object label file; its detections are ``det_dir/<same name>``
    (a missing detection file is an image without detections, logged).

    Raises:
        FileNotFoundError: no label file in ``gt_dir``.
        ValueError: detection files for images that have no label file.
        KittiFormatError: a malformed line (``file:line``).
    """
    gt_files = sorted(gt_dir.glob("*.txt"))
    if not gt_files:
        raise FileNotFoundError(f"no label files (*.txt) in {gt_dir}")
    names = {f.name for f in gt_files}
    extra = sorted(f.name for f in det_dir.glob("*.txt") if f.name not in names)
    if extra:
        raise ValueError(
            f"{det_dir} has detection files for images without ground truth in {gt_dir}: "
            f"{', '.join(extra[:5])}{' ...' if len(extra) > 5 else ''}"
        )
    images: list[tuple[KittiObjects, KittiObjects]] = []
    missing = 0
    for k, f in enumerate(gt_files):
        gt = parse_kitti_object_file(f, with_score=False, frame=k)
        d = det_dir / f.name
        if d.is_file():
            det = parse_kitti_object_file(d, with_score=True, frame=k)
        else:
            missing += 1
            det = _subset(gt, np.zeros(len(gt), dtype=bool))
        images.append((gt, det))
    if missing:
        logger.warning(
            "%d of %d images have no detection file in %s (no detections)", missing, len(gt_files), det_dir
        )
    return EvalSet.from_images(images)


def load_eval_set(gt: Path, detections: Path, sequences: Sequence[int] | None = None) -> EvalSet:
    """Ground truth and detections from disk, the layout recognised from ``gt``: a tracking root (or
    its ``label_02``) with tracking result files, or object-format directories.

    Raises:
        FileNotFoundError: a directory is missing.
        ValueError: the detections' layout does not match the ground truth's, or ``sequences`` was
            given for object-format inputs.
    """
    gt, detections = Path(gt), Path(detections)
    for p, what in ((gt, "ground truth"), (detections, "detections")):
        if not p.is_dir():
            raise FileNotFoundError(f"{what} directory not found: {p}")
    det_fields = _first_field_count(sorted(detections.glob("*.txt")))
    label_dir = _tracking_label_dir(gt)
    if label_dir is not None:
        if det_fields not in (None, 18, 19):
            raise ValueError(
                f"{gt} holds KITTI tracking labels but {detections} does not hold tracking result files "
                f"(first line has {det_fields} fields, expected 18)"
            )
        return load_tracking(label_dir, detections, sequences, root=label_dir.parent)
    if not any(gt.glob("*.txt")):  # neither a tracking root nor object-format labels
        raise FileNotFoundError(
            f"ground truth {gt} holds no labels: neither a KITTI tracking root (label_02/NNNN.txt) nor "
            "object-format label files (NNNNNN.txt)"
        )
    if sequences is not None:
        raise ValueError(f"sequences only apply to KITTI tracking inputs; {gt} holds object-format files")
    if det_fields not in (None, 16):
        raise ValueError(
            f"{gt} holds object-format labels but {detections} does not hold object-format detections "
            f"(first line has {det_fields} fields, expected 16)"
        )
    return load_object_dirs(gt, detections)
