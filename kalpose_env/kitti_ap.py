"""KITTI object-detection average precision for class Car, computed as the official devkit does.

This reproduces ``devkit_object/cpp/evaluate_object.cpp`` (the version with 40 recall positions) for
Car: AP of image boxes (2D), bird's-eye-view boxes (BEV) and 3D boxes, at easy / moderate / hard, with
the IoU threshold 0.7 (the benchmark's) and 0.5 (for all three metrics), as R40 and R11.

## Per image and difficulty (``cleanData``)
- ground truth: ``Car`` is valid unless its 2D height y2 − y1 ≤ 40 / 25 / 25 px, occlusion > 0 / 1 / 2
  or truncation > 0.15 / 0.30 / 0.50 (then *ignored*); ``Van`` (the neighbouring class) is ignored;
  every other type takes no part; ``DontCare`` boxes are regions.
- detections: ignored when ⌊|y1 − y2|⌋ < 40 / 25 / 25 px (whatever their type); otherwise a ``Car``
  is valid and any other type takes no part. Types compare case-insensitively.
- a detection is a candidate for a ground-truth box when overlap(det, gt) > threshold (strict).

## Matching (``computeStatistics``), ground truth in file order, each detection used once
- *threshold pass* (all scores): each car/van box takes the unused candidate with the highest score;
  a valid box taken by a valid detection is a true positive and its score joins the list v.
- *precision pass* at score threshold τ (detections with score < τ are left out): each car/van box
  takes the unused valid candidate of largest overlap, or, when none, the first unused ignored
  candidate. TP = valid box with a valid detection; a box or detection that is ignored makes the
  pair neither TP nor FP; FP = valid detections with score ≥ τ that took no box and do not lie in a
  DontCare region, where "lie in" is overlap(det, region) / (det's own area, or volume) > threshold,
  the overlap being the metric's own (2D, BEV or 3D). DontCare regions therefore matter for BEV and
  3D only when their 3D fields describe a real box: object-format regions sit at x = z = −1000.

## Curve and AP (``getThresholds``, ``eval_class``)
Scores v sorted descending; walking i = 0, 1, …, the score v_i becomes the next threshold unless the
next recall (i+2)/n_gt is nearer than (i+1)/n_gt to the current target recall, which then grows by
1/40 (n_gt = number of valid boxes). Precision p_t = TP / (TP + FP) at the t-th threshold
(t < 41, the rest 0), then p_t ← max_{s ≥ t} p_s. R40 = Σ_{t=1..40} p_t / 40, R11 = Σ_{t=0,4,…,40} p_t
/ 11, both ×100. Fewer than 41 thresholds (few ground-truth boxes) leave zeros in the array.

## How it is vectorised (same result as the per-image loops)
A box's choice depends only on earlier choices that involve the same detections, so the matching
splits into the connected components of the candidate graph (box — detection, overlap > threshold).
Components of equal shape are matched together, over all score thresholds at once; boxes and
detections outside every component contribute closed-form counts (FN, or FP unless in DontCare).

## Inputs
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
from typing import Final, Literal

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from kalpose_env.boxes import (
    BOX_DIM,
    bev_intersection_pairs,
    bev_overlap_pairs,
    box3d_overlap_pairs,
    image_overlap_pairs,
    make_boxes,
)
from kalpose_env.kitti import KittiFormatError, KittiObjects, parse_kitti_file, parse_kitti_object_file

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

DIFFICULTIES: Final[tuple[str, ...]] = ("easy", "moderate", "hard")
MIN_HEIGHT: Final[tuple[int, ...]] = (40, 25, 25)
MAX_OCCLUSION: Final[tuple[int, ...]] = (0, 1, 2)
MAX_TRUNCATION: Final[tuple[float, ...]] = (0.15, 0.30, 0.50)
N_SAMPLE_PTS: Final[int] = 41
METRICS: Final[tuple[str, ...]] = ("2d", "bev", "3d")
IOU_THRESHOLDS: Final[tuple[float, ...]] = (0.7, 0.5)
#: Result keys in the order of the reference file: ``metric@threshold``.
RESULT_KEYS: Final[tuple[str, ...]] = ("3d@0.7", "bev@0.7", "3d@0.5", "bev@0.5", "2d@0.7", "2d@0.5")
Protocol = Literal["R40", "R11"]
PROTOCOLS: Final[tuple[Protocol, ...]] = ("R40", "R11")

EVAL_CLASS: Final[str] = "car"
NEIGHBOUR_CLASS: Final[str] = "van"
DONTCARE: Final[str] = "dontcare"
GT_OTHER, GT_NEIGHBOUR, GT_CLASS = -1, 0, 1
#: The devkit's "no detection" score: a detection scoring at or below it is never chosen.
NO_DETECTION: Final[float] = -10000000.0
TRACKING_SEQMAP: Final[str] = "splits/training.seqmap"
#: Object-benchmark 3D fields of a DontCare region: h w l, then x y z ry.
DONTCARE_DIMS: Final[tuple[float, float, float]] = (-1.0, -1.0, -1.0)
DONTCARE_POSE: Final[tuple[float, float, float, float]] = (-1000.0, -1000.0, -1000.0, -10.0)


# ----------------------------------------------------------------------------------------------------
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


def _seqmap_frames(root: Path) -> dict[int, int]:
    """Frame count per sequence from ``root/splits/training.seqmap`` (last column = count)."""
    path = root / TRACKING_SEQMAP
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
    counts = _seqmap_frames(root if root is not None else label_dir.parent)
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
    if sequences is not None:
        raise ValueError(f"sequences only apply to KITTI tracking inputs; {gt} holds object-format files")
    if det_fields not in (None, 16):
        raise ValueError(
            f"{gt} holds object-format labels but {detections} does not hold object-format detections "
            f"(first line has {det_fields} fields, expected 16)"
        )
    return load_object_dirs(gt, detections)


# ----------------------------------------------------------------------------------------------------
# matching


def _same_image_pairs(img_a: IntArray, img_b: IntArray, n_images: int) -> tuple[IntArray, IntArray]:
    """All (a, b) row pairs that share an image, a-major (``img_b`` must be sorted)."""
    cnt_b = np.bincount(img_b, minlength=n_images)
    start_b = np.cumsum(cnt_b) - cnt_b
    reps = cnt_b[img_a]
    ia = np.repeat(np.arange(len(img_a)), reps)
    offs = np.arange(int(reps.sum())) - np.repeat(np.cumsum(reps) - reps, reps)
    ib = np.repeat(start_b[img_a], reps) + offs
    return ia.astype(np.int64), ib.astype(np.int64)


@dataclass(frozen=True)
class _PairOverlaps:
    """Overlaps of one metric: car/van boxes × detections, DontCare regions × detections."""

    gt: IntArray
    det: IntArray
    overlap: FloatArray
    dc_det: IntArray
    dc_overlap: FloatArray  # overlap / detection's own area or volume


def _pair_overlaps(es: EvalSet) -> dict[str, _PairOverlaps]:
    """Overlaps of every metric (the BEV intersections computed once, for BEV and 3D)."""
    cand = np.flatnonzero(es.gt_class != GT_OTHER)
    g, d = _same_image_pairs(es.gt_image[cand], es.det_image, es.n_images)
    g = cand[g]
    dc = np.flatnonzero(es.gt_dontcare)
    cg, cd = _same_image_pairs(es.gt_image[dc], es.det_image, es.n_images)
    cg = dc[cg]
    out = {
        "2d": _PairOverlaps(
            g,
            d,
            image_overlap_pairs(es.det_bbox[d], es.gt_bbox[g]),
            cd,
            image_overlap_pairs(es.det_bbox[cd], es.gt_bbox[cg], "a"),
        )
    }
    det_g, gt_g, det_c, dc_c = es.det_box[d], es.gt_box[g], es.det_box[cd], es.gt_box[cg]
    inter_g, inter_c = bev_intersection_pairs(det_g, gt_g), bev_intersection_pairs(det_c, dc_c)
    for metric, fn in (("bev", bev_overlap_pairs), ("3d", box3d_overlap_pairs)):
        out[metric] = _PairOverlaps(
            g, d, fn(det_g, gt_g, "union", inter_g), cd, fn(det_c, dc_c, "a", inter_c)
        )
    return out


@dataclass(frozen=True)
class _Bucket:
    """Components with K boxes and J detections: edges ``(n, K, J)`` and member indices."""

    edge: BoolArray
    overlap: FloatArray
    gt: IntArray  # (n, K) global box rows, file order
    det: IntArray  # (n, J) global detection rows, file order


def _components(n_gt: int, n_det: int, eg: IntArray, ed: IntArray, eo: FloatArray) -> list[_Bucket]:
    """Connected components of the candidate graph, grouped by shape (K boxes, J detections)."""
    if len(eg) == 0:
        return []
    n = n_gt + n_det
    graph = coo_matrix((np.ones(len(eg)), (eg, n_gt + ed)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    gts, dets = np.unique(eg), np.unique(ed)
    uniq, inv = np.unique(np.concatenate([labels[gts], labels[n_gt + dets]]), return_inverse=True)
    cg, cd = inv[: len(gts)], inv[len(gts) :]
    n_comp = len(uniq)
    k_size, j_size = np.bincount(cg, minlength=n_comp), np.bincount(cd, minlength=n_comp)

    def positions(comp: IntArray, sizes: IntArray) -> IntArray:
        order = np.argsort(comp, kind="stable")  # members ascending = file order
        pos = np.empty(len(comp), dtype=np.int64)
        pos[order] = np.arange(len(comp)) - (np.cumsum(sizes) - sizes)[comp[order]]
        return pos

    pg, pd = positions(cg, k_size), positions(cd, j_size)
    g_comp = np.full(n_gt, -1)
    g_pos = np.full(n_gt, -1)
    g_comp[gts], g_pos[gts] = cg, pg
    d_pos = np.full(n_det, -1)
    d_pos[dets] = pd
    e_comp, e_k, e_j = g_comp[eg], g_pos[eg], d_pos[ed]
    buckets: list[_Bucket] = []
    shapes = np.unique(np.stack([k_size, j_size], axis=1), axis=0)
    for k_n, j_n in shapes:
        sel = np.flatnonzero((k_size == k_n) & (j_size == j_n))
        slot = np.full(n_comp, -1)
        slot[sel] = np.arange(len(sel))
        edge = np.zeros((len(sel), k_n, j_n), dtype=bool)
        ov = np.zeros((len(sel), k_n, j_n))
        m = slot[e_comp] >= 0
        edge[slot[e_comp[m]], e_k[m], e_j[m]] = True
        ov[slot[e_comp[m]], e_k[m], e_j[m]] = eo[m]
        gt_rows = np.zeros((len(sel), k_n), dtype=np.int64)
        mg = slot[cg] >= 0
        gt_rows[slot[cg[mg]], pg[mg]] = gts[mg]
        det_rows = np.zeros((len(sel), j_n), dtype=np.int64)
        md = slot[cd] >= 0
        det_rows[slot[cd[md]], pd[md]] = dets[md]
        buckets.append(_Bucket(edge, ov, gt_rows, det_rows))
    return buckets


def _threshold_pass(b: _Bucket, score: FloatArray, det_valid: BoolArray, gt_valid: BoolArray) -> FloatArray:
    """Scores of the true positives when every box takes its highest-scoring unused candidate."""
    s = score[b.det]
    dval = det_valid[b.det]
    gval = gt_valid[b.gt]
    n, k_n, _ = b.edge.shape
    rows = np.arange(n)
    assigned = np.zeros(s.shape, dtype=bool)
    out: list[FloatArray] = []
    for k in range(k_n):
        cand = b.edge[:, k, :] & ~assigned & (s > NO_DETECTION)
        has = cand.any(axis=1)
        j = np.where(cand, s, -np.inf).argmax(axis=1)
        assigned[rows[has], j[has]] = True
        tp = has & gval[:, k] & dval[rows, j]
        out.append(s[rows, j][tp])
    return np.concatenate(out) if out else np.zeros(0)


def _precision_pass(
    b: _Bucket,
    thresholds: FloatArray,
    score: FloatArray,
    det_valid: BoolArray,
    det_ignored: BoolArray,
    gt_valid: BoolArray,
    det_counts: BoolArray,
) -> tuple[IntArray, IntArray]:
    """Per score threshold: true positives, and assigned detections among ``det_counts`` (valid and
    outside DontCare: these would otherwise be false positives)."""
    s = score[b.det]
    dval, dign = det_valid[b.det], det_ignored[b.det]
    gval = gt_valid[b.gt]
    active = s[:, None, :] >= thresholds[None, :, None]  # (n, T, J)
    assigned = np.zeros(active.shape, dtype=bool)
    tp = np.zeros(active.shape[:2], dtype=np.int64)
    for k in range(b.edge.shape[1]):
        cand = b.edge[:, None, k, :] & active & ~assigned
        cv = cand & dval[:, None, :]
        ci = cand & dign[:, None, :]
        any_v, any_i = cv.any(axis=2), ci.any(axis=2)
        jv = np.where(cv, b.overlap[:, None, k, :], -np.inf).argmax(axis=2)
        j = np.where(any_v, jv, ci.argmax(axis=2))
        c_idx, t_idx = np.nonzero(any_v | any_i)
        assigned[c_idx, t_idx, j[c_idx, t_idx]] = True
        tp += any_v & gval[:, k, None]
    removed = (assigned & det_counts[b.det][:, None, :]).sum(axis=(0, 2))
    return tp.sum(axis=0), removed


def get_thresholds(scores: FloatArray, n_gt: int) -> FloatArray:
    """The devkit's ``getThresholds``: scores (descending) nearest to the recalls 0, 1/40, …, 1."""
    v = sorted((float(x) for x in scores), reverse=True)
    t: list[float] = []
    current = 0.0
    last = len(v) - 1
    for i, score in enumerate(v):
        l_recall = (i + 1) / n_gt
        r_recall = (i + 2) / n_gt if i < last else l_recall
        if (r_recall - current) < (current - l_recall) and i < last:
            continue
        t.append(score)
        current += 1.0 / (N_SAMPLE_PTS - 1.0)
    return np.asarray(t, dtype=np.float64)


def _precision_curve(
    es: EvalSet, po: _PairOverlaps, threshold: float, difficulty: int
) -> tuple[FloatArray, int]:
    """The 41-entry precision array of one metric, IoU threshold and difficulty, and n_gt."""
    h_gt = es.gt_bbox[:, 3] - es.gt_bbox[:, 1]
    ignore = (
        (es.gt_occluded > MAX_OCCLUSION[difficulty])
        | (es.gt_truncated > MAX_TRUNCATION[difficulty])
        | (h_gt <= MIN_HEIGHT[difficulty])
    )
    gt_valid = (es.gt_class == GT_CLASS) & ~ignore
    n_gt = int(gt_valid.sum())
    h_det = np.trunc(np.abs(es.det_bbox[:, 1] - es.det_bbox[:, 3]))
    det_ignored = h_det < MIN_HEIGHT[difficulty]
    det_valid = ~det_ignored & es.det_is_class
    in_dc = np.zeros(len(es.det_score), dtype=bool)
    in_dc[po.dc_det[po.dc_overlap > threshold]] = True

    e = (po.overlap > threshold) & (det_valid | det_ignored)[po.det]
    buckets = _components(len(es.gt_image), len(es.det_image), po.gt[e], po.det[e], po.overlap[e])
    v = [_threshold_pass(b, es.det_score, det_valid, gt_valid) for b in buckets]
    thresholds = get_thresholds(np.concatenate(v) if v else np.zeros(0), n_gt)[:N_SAMPLE_PTS]
    precision = np.zeros(N_SAMPLE_PTS)
    if len(thresholds) == 0:
        return precision, n_gt
    det_counts = det_valid & ~in_dc
    counted = np.sort(es.det_score[det_counts])
    fp = len(counted) - np.searchsorted(counted, thresholds, side="left")
    tp = np.zeros(len(thresholds), dtype=np.int64)
    for b in buckets:
        tp_b, removed = _precision_pass(
            b, thresholds, es.det_score, det_valid, det_ignored, gt_valid, det_counts
        )
        tp += tp_b
        fp -= removed
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(tp + fp > 0, tp / (tp + fp), 0.0)
    precision[: len(p)] = p
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    return precision, n_gt


# ----------------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class APResult:
    """Precision arrays ``(3 difficulties, 41)`` per result key (``"3d@0.7"`` …) and the number of valid
    ground-truth cars per difficulty."""

    precision: dict[str, FloatArray]
    n_gt: tuple[int, int, int]
    n_images: int

    def ap(self, protocol: Protocol) -> dict[str, list[float]]:
        """AP in percent per key, ``[easy, moderate, hard]``: R40 = mean of entries 1…40, R11 = mean of
        entries 0, 4, …, 40."""
        if protocol == "R40":
            return {k: [float(x) for x in p[:, 1:].sum(axis=1) / 40 * 100] for k, p in self.precision.items()}
        if protocol == "R11":
            return {
                k: [float(x) for x in p[:, ::4].sum(axis=1) / 11 * 100] for k, p in self.precision.items()
            }
        raise ValueError(f"unknown protocol {protocol!r}; valid: {', '.join(PROTOCOLS)}")

    def to_dict(self) -> dict[str, dict[str, list[float]]]:
        """``{"R40": {"3d@0.7": [e, m, h], ...}, "R11": {...}}``: the layout of the reference file."""
        return {"R40": self.ap("R40"), "R11": self.ap("R11")}


def evaluate(es: EvalSet) -> APResult:
    """AP of class Car for 2D, BEV and 3D boxes at IoU 0.7 and 0.5, every difficulty."""
    overlaps = _pair_overlaps(es)
    precision: dict[str, FloatArray] = {}
    n_gt = [0, 0, 0]
    for key in RESULT_KEYS:
        metric, thr = key.split("@")
        rows = []
        for d in range(len(DIFFICULTIES)):
            p, n_gt[d] = _precision_curve(es, overlaps[metric], float(thr), d)
            rows.append(p)
        precision[key] = np.stack(rows)
    return APResult(precision=precision, n_gt=(n_gt[0], n_gt[1], n_gt[2]), n_images=es.n_images)


def evaluate_kitti_ap(gt: Path, detections: Path, sequences: Sequence[int] | None = None) -> APResult:
    """Load (see :func:`load_eval_set`) and evaluate."""
    return evaluate(load_eval_set(gt, detections, sequences))
