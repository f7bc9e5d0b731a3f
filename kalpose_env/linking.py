r"""Detections of one sequence → tracks, without ground truth (what ``kalpose smooth`` filters).

Two ways to link, chosen per row:

* **file track ids** — rows whose ``track_id`` is ≥ 0 are linked by that id (a tracker wrote the
  file). Two rows of one id in one frame are an error.
* **association** — rows with ``track_id < 0`` (a per-frame detector, e.g. the PointRCNN files) are
  linked among themselves frame by frame, as 3D trackers such as AB3DMOT do: every live track
  predicts its centre ``ĉ`` with constant velocity, and detections ``z`` are matched to predictions
  with the Hungarian algorithm on the gated, normalised 3D centre distance (an ellipsoidal gate,
  long along the depth axis because image-based depth errors grow with depth and dominate)::

      d = sqrt((Δx / g)² + (Δy / g)² + (Δz / g_z)²),   g = gate_m,   g_z = max(gate_m, gate_rel · ẑ)

  a pair with ``d > 1`` is never matched. A track detected only once has no velocity yet, so its
  gates are ``birth_gate_scale · Δ`` times larger (a car at the image border of a turning ego car
  moves over 2 m a frame across the view). Per track, an α-β filter on the centre ``c`` with velocity
  ``v`` (Δ frames since its last detection, ``r`` the innovation)::

      ĉ = c + Δ v;    r = z − ĉ;    c ← ĉ + α r;    v ← v + (β / Δ) r

  (a track's second detection sets ``v = (z − c) / Δ`` and ``c = z`` directly). A detection left
  unmatched starts a new track; a track not matched for more than ``max_gap`` frames ends. New ids
  start above the file's largest id. Headings play no part (monocular headings flip).

The gates must suit the detector: :data:`LINK_PRESETS` holds ``mono`` (the defaults, for
image-based detectors whose depth errors reach 5–15 % of the depth) and ``lidar`` (1 m across, 5 %
of the depth along: LiDAR detectors such as PointRCNN are 5–10× more precise, and wide gates
there chain false positives onto real cars).

**The id-switch gate.** A tracker may give one id to two cars (an id switch: the id jumps to a car
53 m away). So every id, the file's or the association's, is gated by its innovation: its
detections, in frame order, run through the α-β filter above, and a detection is that track's
when its normalised innovation

    d² = rᵀ G⁻¹ r ≤ 1,   G = k² diag(g², g², g_z²)   (k = ``switch_gate``, default 3)

under the link's motion model (r from the α-β prediction; G widened as above for a track seen
once), or under the constant-position model (r from the track's last detection, G × Δ² for Δ
frames since; the α-β state then restarts at the detection — a velocity from two noisy mono
detections can be metres per frame off). G is k times the association's gate box: a tracker's
own id is trusted further than a bare proximity match, so only a jump well outside the
association gate counts (k = 3 splits none of the 21 KITTI label sequences' own tracks, with
either preset, nor any track of the 21 sequences' simulated mono detections, seed 0, with the
labels' ids; k = 1 would split 81 label tracks under ``lidar``). A detection that fails
continues the nearest other piece of the same id that it does fit (an id that switches back and
forth), or starts a new piece, i.e. a new track with an id above the file's largest. The number of
new pieces is :attr:`LinkResult.gate_splits` (``kalpose smooth`` reports it). Ids built by the
association pass the gate by construction (it matched them under a tighter gate), so the gate
only ever splits file ids.

Either way, a track becomes the consecutive frames from its first to its last detection, missed
frames inside it masked (``detected = False``, measurement 0, as in the windows dataset); a gap of
more than ``max_gap`` missed frames splits it.
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from kalpose_env.geometry import POSE_DIM, TRANSLATION, X, Y, Z
from kalpose_env.kitti import KittiFormatError, KittiObjects

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
_NO_MATCH: Final[float] = 1e9
logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LinkSettings:
    """How detections are linked (module docstring).

    Args:
        max_gap: missed frames bridged inside a track (more split it; the association ends a
            track not matched for more than this many frames).
        gate_m: association gate across the viewing direction (x, y) and floor of the depth gate,
            metres.
        gate_rel: depth gate as a fraction of the predicted depth.
        birth_gate_scale: gate multiplier per frame since the detection of a track seen once.
        alpha: α of the α-β centre filter (weight of the innovation on the centre).
        beta: β of the α-β centre filter (weight of the innovation on the velocity).
        switch_gate: the id-switch gate as a multiple of the association gate (module docstring);
            ``inf`` turns the gate off.
    """

    max_gap: int = 5
    gate_m: float = 2.0
    gate_rel: float = 0.2
    birth_gate_scale: float = 2.5
    alpha: float = 0.5
    beta: float = 0.1
    switch_gate: float = 3.0

    def __post_init__(self) -> None:
        if self.max_gap < 0:
            raise ValueError(f"max_gap must be >= 0, got {self.max_gap}")
        if not (self.gate_m > 0 and self.gate_rel >= 0 and self.birth_gate_scale >= 1):
            raise ValueError(
                "need gate_m > 0, gate_rel >= 0 and birth_gate_scale >= 1, got "
                f"{self.gate_m}, {self.gate_rel}, {self.birth_gate_scale}"
            )
        if not (0.0 < self.alpha <= 1.0 and 0.0 <= self.beta <= 2.0):
            raise ValueError(f"need 0 < alpha <= 1 and 0 <= beta <= 2, got {self.alpha}, {self.beta}")
        if not self.switch_gate >= 1.0:
            raise ValueError(f"need switch_gate >= 1, got {self.switch_gate}")


@dataclass(frozen=True)
class LinkedTrack:
    """One linked object over consecutive frames ``frames`` (L,) of a sequence.

    ``rows`` (L,) is the row (into the file's parsed objects) detected in each frame, −1 where the
    track was missed; ``meas`` (L, 4) the detected pose (0 where missed); ``detected`` (L,);
    ``score`` (L,) the detections' confidence (the file's score column), 0 where missed — None:
    1 on every detected frame, as the windows dataset's default."""

    sequence: int
    track_id: int
    frames: IntArray
    rows: IntArray
    meas: FloatArray
    detected: BoolArray
    score: FloatArray | None = None

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def scores(self) -> FloatArray:
        """``score`` with its default filled in (1 where detected, 0 where missed)."""
        if self.score is None:
            return self.detected.astype(np.float64)
        return np.where(self.detected, np.asarray(self.score, dtype=np.float64), 0.0)


#: Link settings per kind of detector (module docstring).
LINK_PRESETS: Final[dict[str, LinkSettings]] = {
    "mono": LinkSettings(),
    "lidar": LinkSettings(gate_m=1.0, gate_rel=0.05),
}


def _gate_distance(
    s: LinkSettings, pred: FloatArray, hits: npt.ArrayLike, dt: FloatArray, z: FloatArray
) -> FloatArray:
    """Normalised distances d (tracks, detections) of detections ``z`` (n, 3) to the predicted centres
    ``pred`` (m, 3) of tracks with ``hits`` detections, ``dt`` (m,) frames since their last one
    (module docstring: d ≤ 1 passes the gate)."""
    diff = pred[:, None, :] - z[None, :, :]
    # a track seen once has no velocity yet: its gate grows with the frames since
    widen = np.where(np.asarray(hits) == 1, s.birth_gate_scale * dt, 1.0)[:, None]
    g = s.gate_m * widen
    gz = np.maximum(s.gate_m, s.gate_rel * np.abs(pred[:, Z]))[:, None] * widen
    out: FloatArray = np.sqrt((diff[..., X] / g) ** 2 + (diff[..., Y] / g) ** 2 + (diff[..., Z] / gz) ** 2)
    return out


Vec3 = tuple[float, float, float]


@dataclass
class _Piece:
    """One gated piece of a track id under construction: its rows, the α-β state (centre ``c``,
    velocity ``v``) and its last detection's centre ``z_last``."""

    rows: list[int]
    c: Vec3
    v: Vec3
    last: int
    z_last: Vec3
    hits: int = 1
    by_gate: bool = False


def _gate_d(gate_m: float, gate_rel: float, widen: float, c: Vec3, z: Vec3) -> float:
    """:func:`_gate_distance` of one centre ``c`` and one detection ``z`` under gates scaled by
    ``widen``, in Python floats (the same operations in the same order, so the same number)."""
    g = gate_m * widen
    gz = max(gate_m, gate_rel * abs(c[Z])) * widen
    dx, dy, dz = (c[X] - z[X]) / g, (c[Y] - z[Y]) / g, (c[Z] - z[Z]) / gz
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def _ab_step(s: LinkSettings, c: Vec3, v: Vec3, hits: int, d: float, z: Vec3) -> tuple[Vec3, Vec3]:
    """The α-β update of centre ``c`` and velocity ``v`` (``hits`` detections so far) by detection
    ``z``, ``d`` frames after the last one, in Python floats (a track's second detection sets the
    velocity directly): ``c⁻ = c + d v``, ``c = c⁻ + α (z − c⁻)``, ``v = v + (β / d) (z − c⁻)``."""
    if hits == 1:
        return z, ((z[0] - c[0]) / d, (z[1] - c[1]) / d, (z[2] - c[2]) / d)
    a, b = s.alpha, s.beta / d
    pred = (c[0] + d * v[0], c[1] + d * v[1], c[2] + d * v[2])
    inn = (z[0] - pred[0], z[1] - pred[1], z[2] - pred[2])
    return (
        (pred[0] + a * inn[0], pred[1] + a * inn[1], pred[2] + a * inn[2]),
        (v[0] + b * inn[0], v[1] + b * inn[1], v[2] + b * inn[2]),
    )


def associate(
    frame: npt.ArrayLike, pose: npt.ArrayLike, settings: LinkSettings | None = None, first_id: int = 0
) -> IntArray:
    """Track ids (from ``first_id``) of detections ``frame`` (n,), ``pose`` (n, 4) of one sequence,
    by gated constant-velocity association with Hungarian matching (module docstring)."""
    s = settings or LinkSettings()
    f = np.asarray(frame, dtype=np.int64)
    p = np.asarray(pose, dtype=np.float64)
    ids = np.full(len(f), -1, dtype=np.int64)
    order = np.argsort(f, kind="stable")
    bounds = np.flatnonzero(np.diff(f[order])) + 1
    # live tracks: parallel lists of id, centre, velocity (Python floats), last frame, number of hits
    t_id: list[int] = []
    t_c: list[Vec3] = []
    t_v: list[Vec3] = []
    t_last: list[int] = []
    t_hits: list[int] = []
    next_id = int(first_id)
    centres = p[:, TRANSLATION]
    for group in np.split(order, bounds) if len(order) else []:
        fr = int(f[group[0]])
        keep = [k for k in range(len(t_id)) if fr - t_last[k] - 1 <= s.max_gap]
        if len(keep) < len(t_id):
            t_id, t_c, t_v = [t_id[k] for k in keep], [t_c[k] for k in keep], [t_v[k] for k in keep]
            t_last, t_hits = [t_last[k] for k in keep], [t_hits[k] for k in keep]
        z = centres[group]
        zs = z.tolist()
        matched_det = np.zeros(len(group), dtype=bool)
        if t_id:
            dt = fr - np.asarray(t_last, dtype=np.float64)
            pred = np.asarray(t_c) + dt[:, None] * np.asarray(t_v)
            dist = _gate_distance(s, pred, t_hits, dt, z)
            cost = np.where(dist <= 1.0, dist, _NO_MATCH)
            for r, c in zip(*linear_sum_assignment(cost), strict=True):
                if cost[r, c] >= _NO_MATCH:
                    continue
                matched_det[c] = True
                ids[group[c]] = t_id[r]
                zc: Vec3 = (zs[c][0], zs[c][1], zs[c][2])
                t_c[r], t_v[r] = _ab_step(s, t_c[r], t_v[r], t_hits[r], float(dt[r]), zc)
                t_last[r] = fr
                t_hits[r] += 1
        for c in np.flatnonzero(~matched_det).tolist():
            ids[group[c]] = next_id
            t_id.append(next_id)
            t_c.append((zs[c][0], zs[c][1], zs[c][2]))
            t_v.append((0.0, 0.0, 0.0))
            t_last.append(fr)
            t_hits.append(1)
            next_id += 1
    return ids


def link_ids(obj: KittiObjects, settings: LinkSettings | None = None) -> IntArray:
    """A track id per row of ``obj``: the file's id where ≥ 0, else from :func:`associate` (ids above
    the file's largest)."""
    ids = obj.track_id.astype(np.int64).copy()
    free = ids < 0
    if free.any():
        first = int(ids.max(initial=-1)) + 1
        ids[free] = associate(obj.frame[free], obj.pose[free], settings, first_id=first)
    return ids


def _gate_pieces(obj: KittiObjects, rows: IntArray, s: LinkSettings) -> list[_Piece]:
    """The rows of one id (in frame order) cut into pieces by the gap rule and the id-switch gate
    (module docstring): a detection continues the live piece (last seen at most ``max_gap`` missed
    frames before) it fits best — d ≤ 1 from the α-β prediction, or from the piece's last detection
    under the constant-position model (gate × Δ frames; the α-β state then restarts there) — or
    starts a new piece, ``by_gate`` when a live piece existed but none fitted.

    One Python-float step per detection (the numbers of :func:`_gate_distance` and the
    α-β update of :func:`_ab_step`): a loop over 3-vectors is several times faster
    in floats than in numpy arrays.
    """
    pieces: list[_Piece] = []
    k = s.switch_gate
    gated = math.isfinite(k)
    gm, gr, birth = s.gate_m * k, s.gate_rel * k, s.birth_gate_scale
    frames = obj.frame[rows].tolist()
    centres = obj.pose[rows][:, TRANSLATION].astype(np.float64).tolist()
    zero: Vec3 = (0.0, 0.0, 0.0)
    for r, fr, zl in zip(rows.tolist(), frames, centres, strict=True):
        z: Vec3 = (zl[0], zl[1], zl[2])
        live = [q for q in pieces if fr - q.last - 1 <= s.max_gap]
        best: _Piece | None = None
        restart = False
        if live and not gated:
            best = max(live, key=lambda q: q.last)
        elif live:
            best_d, cand, cand_restart = math.inf, live[0], False
            for q in live:
                dt = float(fr - q.last)
                pred = (q.c[0] + dt * q.v[0], q.c[1] + dt * q.v[1], q.c[2] + dt * q.v[2])
                d_pred = _gate_d(gm, gr, birth * dt if q.hits == 1 else 1.0, pred, z)
                d = min(d_pred, _gate_d(gm, gr, 1.0, q.z_last, z) / dt)
                if d < best_d:  # the first of equal distances, as argmin
                    best_d, cand, cand_restart = d, q, d_pred > 1.0
            if best_d <= 1.0:
                best, restart = cand, cand_restart
        if best is None:
            pieces.append(_Piece([r], z, zero, fr, z, by_gate=bool(live)))
            continue
        if restart:  # the prediction was off (a velocity from noisy detections): restart the filter
            best.c, best.v, best.hits = z, zero, 1
        else:
            best.c, best.v = _ab_step(s, best.c, best.v, best.hits, float(fr - best.last), z)
            best.hits += 1
        best.rows.append(r)
        best.last = fr
        best.z_last = z
    return pieces


def _track(obj: KittiObjects, sequence: int, tid: int, piece: IntArray) -> LinkedTrack:
    """The :class:`LinkedTrack` of rows ``piece`` (frame order) under id ``tid``."""
    fr = obj.frame[piece]
    span = np.arange(int(fr[0]), int(fr[-1]) + 1, dtype=np.int64)
    at = fr - fr[0]
    full_rows = np.full(len(span), -1, dtype=np.int64)
    full_rows[at] = piece
    meas = np.zeros((len(span), POSE_DIM))
    meas[at] = obj.pose[piece]
    score = np.zeros(len(span))
    score[at] = obj.score[piece]
    return LinkedTrack(int(sequence), tid, span, full_rows, meas, full_rows >= 0, score)


@dataclass(frozen=True)
class LinkResult:
    """The tracks of one sequence and how many new tracks the id-switch gate started (module
    docstring)."""

    tracks: list[LinkedTrack]
    gate_splits: int = 0


def link_tracks_stats(
    obj: KittiObjects, sequence: int, settings: LinkSettings | None = None, source: str = "detections"
) -> LinkResult:
    """Tracks of one sequence's rows (module docstring), ordered by id then first frame, and the
    number of id-switch gate splits (each split piece gets a new id above every other).

    Raises:
        KittiFormatError: two rows of one file track id in one frame (``source`` names the file).
    """
    s = settings or LinkSettings()
    ids = link_ids(obj, s)
    by_id: dict[int, list[int]] = defaultdict(list)
    for row, tid in enumerate(ids):
        by_id[int(tid)].append(row)
    tracks: list[LinkedTrack] = []
    next_id = int(ids.max(initial=-1)) + 1
    splits = 0
    for tid in sorted(by_id):
        rows = np.asarray(by_id[tid], dtype=np.int64)
        rows = rows[np.argsort(obj.frame[rows], kind="stable")]
        frames = obj.frame[rows]
        dup = np.flatnonzero(np.diff(frames) == 0)
        if len(dup):
            raise KittiFormatError(
                f"{source}: track id {tid} has two detections in frame {int(frames[dup[0]])}"
            )
        for piece in _gate_pieces(obj, rows, s):
            own = tid
            if piece.by_gate:
                own, next_id, splits = next_id, next_id + 1, splits + 1
            tracks.append(_track(obj, sequence, own, np.asarray(piece.rows, dtype=np.int64)))
    tracks.sort(key=lambda t: (t.track_id, int(t.frames[0])))
    if splits:
        logger.info(
            "%s: the id-switch gate split %d track(s) (a detection far from its track's prediction)",
            source,
            splits,
        )
    return LinkResult(tracks, splits)


def link_tracks(
    obj: KittiObjects, sequence: int, settings: LinkSettings | None = None, source: str = "detections"
) -> list[LinkedTrack]:
    """Tracks of one sequence's rows (module docstring), ordered by id then first frame: the tracks
    of :func:`link_tracks_stats`.

    Raises:
        KittiFormatError: two rows of one file track id in one frame (``source`` names the file).
    """
    return link_tracks_stats(obj, sequence, settings, source).tracks
