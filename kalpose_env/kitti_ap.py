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

Inputs are read by :mod:`kalpose_env.ap_inputs` (tracking or object-format directories).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final, Literal

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from kalpose_env.ap_inputs import GT_CLASS, GT_OTHER, EvalSet, load_eval_set
from kalpose_env.boxes import (
    bev_intersection_pairs,
    bev_overlap_pairs,
    box3d_overlap_pairs,
    image_overlap_pairs,
)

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

#: The devkit's "no detection" score: a detection scoring at or below it is never chosen.
NO_DETECTION: Final[float] = -10000000.0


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
