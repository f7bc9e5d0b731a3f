r"""How much a detector's score says about its own error, and how its errors run in time.

The simulated mono detector's score (:mod:`kalpose_env.simulated_detections`) is an assumption:
its logit falls by ``score_error`` per unit of the frame's own relative position error. This module
measures that relation, and the temporal structure of the errors, on any set of detections matched
to ground-truth labels — the real files in ``data/detections/`` (PointRCNN, LiDAR; ``lifted2d_rrc``,
real RRC 2D boxes lifted to 3D by a fixed-height camera model) and the simulated detector — so the
simulator can be held to a real one instead of a guess.

**Matching** (:func:`match_file_detections`) — per frame, the detections and the label ``Car``
rows of a sequence are assigned one to one by the Hungarian method on ``1 − IoU`` of their 2D
boxes, a pair kept when ``IoU ≥ min_iou`` (0.5, as the KITTI 2D evaluation and the
``lifted2d_rrc`` README's error figures). Image-based, because a camera detector's depth errors
often exceed any 3D gate (the lifted boxes are biased short by ≈ 1.8 m). The simulated detector
needs no matching: :func:`simulated_matches` takes its detected frames with their tracks, and
:func:`windows_matches` the detected frames of any windows dataset (synthetic scenes).

With per matched frame the ground-truth centre ``t``, the detection ``t̂`` and the score ``s``, the
relative position error is ``r = ‖t̂ − t‖ / ‖t‖``, and :data:`DEPTH_BINS` split the frames by
ground-truth depth ``z`` (depth lowers both score and error, so pooled statistics would mostly
measure depth).

**Score informativeness** (:func:`score_informativeness`):

* ``spearman`` — Spearman's rank correlation of ``s`` with ``r`` within each depth bin of at
  least :data:`MIN_BIN` frames, averaged over the bins (negative: a higher score, a smaller
  error). The same statistic as ``benchmarks/score_sensitivity.py``.
* ``auc_worst10`` — the AUC of ``−s`` as a detector of the worst 10 % of errors: a frame is "worst"
  when its ``r`` is at or above the 90th percentile of its depth bin, and
  ``AUC = P(−s_worst > −s_other) + ½ P(tie)`` (the Mann–Whitney statistic), pooled over the frames
  of the counted bins. 0.5: the score says nothing; 1: the lowest scores are exactly the worst
  frames.

**Temporal structure** (:func:`temporal_structure`), over pairs of matched frames ``(t, t+1)`` of
the same labelled track:

* ``rho_x``, ``rho_y``, ``rho_z``, ``rho_rel_depth`` — the frame-to-frame correlation of the
  errors ``dx, dy, dz`` (metres) and of the relative depth error ``dz / z``, each first
  standardised within its depth bin by its median and robust scale ``1.4826 · MAD`` (the bias and
  the scale change with depth; neither is temporal) and then ranked: Spearman's correlation of
  the pairs, insensitive to the heavy tails. For a Gaussian AR(1) process with coefficient ``ρ``
  it is ``(6/π) asin(ρ/2)`` (0.683 at ρ = 0.7), which ``ar1_spearman`` gives.
* ``tail_share`` — the fraction of matched frames whose standardised relative depth error
  exceeds 3 in magnitude (a Gaussian has 0.27 %; the simulator's 7 % heavy-tail state at scale
  2.8 gives ≈ 2 %).
* ``worst10_persistence`` — ``P(frame t+1 in the worst 10 % | frame t in the worst 10 %)``, the
  worst 10 % by ``r`` within its depth bin (0.10 for independent frames): how long a bad episode
  lasts. ``tail_persistence`` — the same for the ``tail_share`` frames.

The simulator's *assumed* values (its latent AR(1) coefficient ``error_correlation``, tail
fraction ``tail_prob`` and tail-state chain ``P(s_t = tail | s_{t−1} = tail) = λ + (1 − λ)·π``)
are in :func:`assumed_values`; they are of latent states, so compare the measured statistics of
the simulated detections, not the assumed numbers, with a real detector's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment
from scipy.stats import rankdata, spearmanr

from kalpose_env.detectors import MonoDetector
from kalpose_env.geometry import TRANSLATION, Z
from kalpose_env.kitti import CAR, label_path, load_kitti_tracks, parse_kitti_file
from kalpose_env.windows import WindowsDataset

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Inner edges of the ground-truth depth bins, metres: < 10, 10–20, 20–30, 30–40, ≥ 40.
DEPTH_BINS: Final[tuple[float, ...]] = (10.0, 20.0, 30.0, 40.0)
#: A depth bin counts for the score statistics when it holds at least this many matched frames.
MIN_BIN: Final[int] = 100
#: The worst fraction of errors the AUC and the persistence are about.
WORST_FRACTION: Final[float] = 0.10
#: A standardised relative depth error beyond this magnitude is a tail frame.
TAIL_Z: Final[float] = 3.0
#: Robust scale of a normal sample from its median absolute deviation.
MAD_TO_SIGMA: Final[float] = 1.4826


@dataclass(frozen=True)
class Matches:
    """Matched detections, one row per (labelled car, frame), sorted by sequence, track, frame.

    Attributes:
        sequence, track_id, frame: (n,) the label's sequence, track id and frame.
        gt: (n, 3) the label's box centre (x, y, z), camera frame, metres.
        det: (n, 3) the matched detection's (x, y, z).
        score: (n,) the detection's score.
        name: what was matched (for tables).
    """

    sequence: IntArray
    track_id: IntArray
    frame: IntArray
    gt: FloatArray
    det: FloatArray
    score: FloatArray
    name: str = ""

    def __post_init__(self) -> None:
        n = len(self.frame)
        for key in ("sequence", "track_id", "score"):
            if len(getattr(self, key)) != n:
                raise ValueError(f"Matches.{key} has {len(getattr(self, key))} rows, frame has {n}")
        for key in ("gt", "det"):
            if np.shape(getattr(self, key)) != (n, 3):
                raise ValueError(
                    f"Matches.{key} must have shape ({n}, 3), got {np.shape(getattr(self, key))}"
                )

    def __len__(self) -> int:
        return len(self.frame)

    @property
    def depth(self) -> FloatArray:
        return np.asarray(self.gt[:, 2], dtype=np.float64)

    @property
    def rel_error(self) -> FloatArray:
        """``‖t̂ − t‖ / ‖t‖`` per row."""
        return np.asarray(
            np.linalg.norm(self.det - self.gt, axis=1) / np.maximum(np.linalg.norm(self.gt, axis=1), 1e-6),
            dtype=np.float64,
        )


def _sorted(
    seq: IntArray,
    tid: IntArray,
    frame: IntArray,
    gt: FloatArray,
    det: FloatArray,
    score: FloatArray,
    name: str,
) -> Matches:
    order = np.lexsort((frame, tid, seq))
    return Matches(
        sequence=seq[order].astype(np.int64),
        track_id=tid[order].astype(np.int64),
        frame=frame[order].astype(np.int64),
        gt=gt[order].astype(np.float64),
        det=det[order].astype(np.float64),
        score=score[order].astype(np.float64),
        name=name,
    )


def box_iou(a: FloatArray, b: FloatArray) -> FloatArray:
    """(n, m) intersection over union of 2D boxes ``a`` (n, 4) and ``b`` (m, 4), ``[x1, y1, x2, y2]``
    (an empty box, zero area, has IoU 0 with everything)."""
    a = np.asarray(a, dtype=np.float64)[:, None, :]
    b = np.asarray(b, dtype=np.float64)[None, :, :]
    iw = np.clip(np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]), 0.0, None)
    ih = np.clip(np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]), 0.0, None)
    inter = iw * ih
    area_a = np.clip(a[..., 2] - a[..., 0], 0.0, None) * np.clip(a[..., 3] - a[..., 1], 0.0, None)
    area_b = np.clip(b[..., 2] - b[..., 0], 0.0, None) * np.clip(b[..., 3] - b[..., 1], 0.0, None)
    union = area_a + area_b - inter
    return np.asarray(np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0), dtype=np.float64)


def match_file_detections(
    det_dir: str | Path,
    kitti_root: str | Path,
    sequences: Sequence[int],
    min_iou: float = 0.5,
    name: str | None = None,
) -> Matches:
    """Match the result files ``det_dir/NNNN.txt`` of ``sequences`` to the ``Car`` labels of
    ``kitti_root/label_02`` by 2D IoU (module docstring).

    Raises:
        FileNotFoundError: a result or label file is missing (naming it).
        ValueError: ``min_iou`` outside (0, 1], or nothing matched.
    """
    if not 0.0 < float(min_iou) <= 1.0:
        raise ValueError(f"min_iou must lie in (0, 1], got {min_iou}")
    d, root = Path(det_dir), Path(kitti_root)
    cols: dict[str, list[Any]] = {k: [] for k in ("seq", "tid", "frame", "gt", "det", "score")}
    for seq in sequences:
        path = d / f"{int(seq):04d}.txt"
        if not path.is_file():
            raise FileNotFoundError(f"no result file {path} for sequence {int(seq):04d}")
        det = parse_kitti_file(path, with_score=True, types=(CAR,))
        lab = parse_kitti_file(label_path(root, int(seq)), with_score=False, types=(CAR,))
        for f in np.unique(lab.frame):
            li = np.flatnonzero(lab.frame == f)
            di = np.flatnonzero(det.frame == f)
            if len(di) == 0:
                continue
            iou = box_iou(lab.bbox[li], det.bbox[di])
            rows, cs = linear_sum_assignment(1.0 - iou)
            keep = iou[rows, cs] >= min_iou
            li, di = li[rows[keep]], di[cs[keep]]
            cols["seq"].append(np.full(len(li), int(seq)))
            cols["tid"].append(lab.track_id[li])
            cols["frame"].append(lab.frame[li])
            cols["gt"].append(lab.pose[li][:, TRANSLATION])
            cols["det"].append(det.pose[di][:, TRANSLATION])
            cols["score"].append(det.score[di])
    if not cols["seq"] or sum(len(x) for x in cols["seq"]) == 0:
        raise ValueError(
            f"no detection in {d} matched a Car label at IoU >= {min_iou} in the sequences given"
        )
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    return _sorted(cat["seq"], cat["tid"], cat["frame"], cat["gt"], cat["det"], cat["score"], name or d.name)


def simulated_matches(
    kitti_root: str | Path,
    sequences: Sequence[int],
    seed: int = 0,
    detector: MonoDetector | None = None,
    score_model: dict[str, Any] | None = None,
    name: str = "simulated mono",
) -> Matches:
    """The detected frames of the simulated mono detector on the ``Car`` tracks of ``sequences``,
    with the scores of its result files (:func:`~kalpose_env.simulated_detections.track_scores`;
    ``score_model`` overrides fields of its :class:`~kalpose_env.simulated_detections.MonoFileModel`)
    — the same draw as the windows and ``kalpose detect`` of the same seed."""
    from kalpose_env.simulated_detections import MonoFileModel, track_scores

    det = detector or MonoDetector()
    mdl = MonoFileModel(**dict(score_model or {}))
    tracks = load_kitti_tracks(Path(kitti_root), [int(s) for s in sequences])
    parts: dict[str, list[Any]] = {k: [] for k in ("seq", "tid", "frame", "gt", "det", "score")}
    for tr, (meas, hit) in zip(tracks, det.detect(tracks, seed), strict=True):
        sc = track_scores(tr, meas, hit, seed, mdl)
        m = np.asarray(hit, dtype=bool) & (meas[:, Z] > 0)
        parts["seq"].append(np.full(int(m.sum()), tr.sequence))
        parts["tid"].append(np.full(int(m.sum()), tr.track_id))
        parts["frame"].append(tr.frames[m])
        parts["gt"].append(tr.gt[m][:, TRANSLATION])
        parts["det"].append(meas[m][:, TRANSLATION])
        parts["score"].append(sc[m])
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return _sorted(cat["seq"], cat["tid"], cat["frame"], cat["gt"], cat["det"], cat["score"], name)


def windows_matches(ds: WindowsDataset, name: str = "") -> Matches:
    """The detected frames of a windows dataset, each frame once (stride-1 windows repeat a frame in
    up to T windows; the first window holding it is kept): for scenarios without label files, such
    as ``synthetic-mono``. The windows' ``score`` is float32, so ties can differ from the files'."""
    det = np.asarray(ds.detected, dtype=bool)
    w, t = np.nonzero(det)
    seq = np.asarray(ds.sequence, dtype=np.int64)[w]
    tid = np.asarray(ds.track, dtype=np.int64)[w]
    frame = np.asarray(ds.first_frame, dtype=np.int64)[w] + t
    _, first = np.unique(np.stack([seq, tid, frame], axis=1), axis=0, return_index=True)
    w, t = w[first], t[first]
    gt, meas = np.asarray(ds.gt, dtype=np.float64), np.asarray(ds.meas, dtype=np.float64)
    return _sorted(
        seq[first],
        tid[first],
        frame[first],
        gt[w, t][:, TRANSLATION],
        meas[w, t][:, TRANSLATION],
        np.asarray(ds.score, dtype=np.float64)[w, t],
        name,
    )


def depth_bin(depth: FloatArray) -> IntArray:
    """Index of each depth's bin of :data:`DEPTH_BINS` (0: below the first edge)."""
    return np.asarray(np.digitize(np.asarray(depth, dtype=np.float64), DEPTH_BINS), dtype=np.int64)


def _counted_bins(bins: IntArray) -> list[int]:
    return [int(b) for b in np.unique(bins) if int((bins == b).sum()) >= MIN_BIN]


def worst_mask(values: FloatArray, bins: IntArray, fraction: float = WORST_FRACTION) -> npt.NDArray[np.bool_]:
    """True where ``values`` is at or above the ``1 − fraction`` quantile of its bin."""
    out = np.zeros(len(values), dtype=bool)
    for b in np.unique(bins):
        m = bins == b
        out[m] = values[m] >= np.quantile(values[m], 1.0 - fraction)
    return out


def auc(score: FloatArray, positive: npt.NDArray[np.bool_]) -> float:
    """Mann–Whitney AUC: ``P(score_pos > score_neg) + ½ P(tie)`` over all (positive, negative) pairs."""
    pos = np.asarray(positive, dtype=bool)
    n_pos, n_neg = int(pos.sum()), int((~pos).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(score)  # average ranks: ties count one half
    return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def score_informativeness(m: Matches) -> dict[str, float]:
    """``spearman`` (score vs relative error within depth bins, averaged) and ``auc_worst10`` (of
    ``−score`` for the worst 10 % of errors per bin), over the bins of at least :data:`MIN_BIN`
    frames; ``n`` the frames of those bins (module docstring).

    Raises:
        ValueError: no depth bin has :data:`MIN_BIN` frames.
    """
    bins = depth_bin(m.depth)
    counted = _counted_bins(bins)
    if not counted:
        raise ValueError(
            f"{m.name or 'matches'}: no depth bin holds {MIN_BIN} matched frames ({len(m)} in all)"
        )
    rel, s = m.rel_error, m.score
    rhos = [float(spearmanr(s[bins == b], rel[bins == b])[0]) for b in counted]
    keep = np.isin(bins, counted)
    worst = worst_mask(rel[keep], bins[keep])
    return {
        "spearman": float(np.mean(rhos)),
        "auc_worst10": auc(-s[keep], worst),
        "n": float(keep.sum()),
    }


def standardise(values: FloatArray, bins: IntArray) -> FloatArray:
    """``(v − median_bin) / (1.4826 · MAD_bin)`` per depth bin (a zero MAD leaves the scale 1)."""
    out = np.zeros(len(values), dtype=np.float64)
    for b in np.unique(bins):
        m = bins == b
        med = float(np.median(values[m]))
        mad = MAD_TO_SIGMA * float(np.median(np.abs(values[m] - med)))
        out[m] = (values[m] - med) / (mad if mad > 0 else 1.0)
    return out


def consecutive_pairs(m: Matches) -> tuple[IntArray, IntArray]:
    """Indices ``(i, j)`` of the rows where row ``j`` is the next frame (``frame + 1``) of the
    same (sequence, track) as row ``i`` (rows are sorted by sequence, track, frame)."""
    i = np.arange(len(m) - 1)
    j = i + 1
    same = (
        (m.sequence[i] == m.sequence[j]) & (m.track_id[i] == m.track_id[j]) & (m.frame[j] == m.frame[i] + 1)
    )
    return i[same], j[same]


def ar1_spearman(rho: float) -> float:
    """Spearman correlation of two jointly Gaussian variables with Pearson correlation ``rho``:
    ``(6/π) asin(ρ/2)``."""
    return float(6.0 / np.pi * np.arcsin(rho / 2.0))


def _conditional(a: npt.NDArray[np.bool_], b: npt.NDArray[np.bool_]) -> float:
    return float(b[a].mean()) if a.any() else float("nan")


def temporal_structure(m: Matches) -> dict[str, float]:
    """The frame-to-frame correlation of the errors per axis and of the relative depth error, the
    tail share and the persistence of the worst 10 % and of the tails (module docstring).

    Raises:
        ValueError: fewer than 10 consecutive frame pairs.
    """
    i, j = consecutive_pairs(m)
    if len(i) < 10:
        raise ValueError(f"{m.name or 'matches'}: {len(i)} consecutive matched frame pairs, need at least 10")
    bins = depth_bin(m.depth)
    err = m.det - m.gt
    out: dict[str, float] = {"pairs": float(len(i))}
    series = {
        "x": err[:, 0],
        "y": err[:, 1],
        "z": err[:, 2],
        "rel_depth": err[:, 2] / np.maximum(m.depth, 1e-6),
    }
    for key, v in series.items():
        u = standardise(v, bins)
        constant = np.ptp(u[i]) == 0 or np.ptp(u[j]) == 0  # no error on this axis: no correlation
        out[f"rho_{key}"] = float("nan") if constant else float(spearmanr(u[i], u[j])[0])
    tail = np.abs(standardise(series["rel_depth"], bins)) > TAIL_Z
    worst = worst_mask(m.rel_error, bins)
    out["tail_share"] = float(tail.mean())
    out["tail_persistence"] = _conditional(tail[i], tail[j])
    out["worst10_persistence"] = _conditional(worst[i], worst[j])
    return out


def assumed_values(detector: MonoDetector | None = None) -> dict[str, float]:
    """What the simulated mono detector assumes (its latent processes, :class:`MonoDetector`):
    ``rho`` (AR(1) coefficient of every continuous error), ``rho_spearman`` (the Spearman
    correlation that a Gaussian AR(1) with that coefficient has), ``tail_prob`` and
    ``tail_persistence`` (``λ + (1 − λ)·tail_prob``, the tail state's chain)."""
    d = detector or MonoDetector()
    lam = float(d.state_persistence)
    return {
        "rho": float(d.error_correlation),
        "rho_spearman": ar1_spearman(float(d.error_correlation)),
        "tail_prob": float(d.tail_prob),
        "tail_persistence": lam + (1.0 - lam) * float(d.tail_prob),
    }
