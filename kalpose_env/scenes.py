"""Synthetic driving scenes: an ego camera in traffic, seen like KITTI tracking sees it.

This is the ``synthetic`` source of the windows dataset. Each of the 21 scenes mirrors one KITTI
tracking sequence: a 10 Hz video (:data:`~kalpose_env.geometry.DT`) of 150–800 frames from a camera
on a car driving through city, residential, arterial or country-road traffic. Every car that the
camera sees becomes a :class:`~kalpose_env.tracks.Track` of ground-truth poses in the KITTI
rectified camera-2 frame (x right, y down, z forward, metres; yaw = ``rotation_y``).

What is simulated
-----------------
*Road.* A planar centre line built from a curvature profile ``κ(s)`` over arc length ``s``::

    ψ(s) = ψ₀ + ∫ κ ds,     X(s) = ∫ cos ψ ds,     Y(s) = ∫ sin ψ ds

``κ`` is a sum of slow sinusoids (radius of curvature ~ 0.5–2 km) and, at intersections where the ego
turns, a 90° arc of radius 12–20 m. Lanes are offsets ``d`` along the left normal
``n = (-sin ψ, cos ψ)``: ``p = C(s) + d n(s)``. Same-direction lanes, oncoming lanes and parking
strips depend on the scene layout (:data:`LAYOUTS`). The ground is a gentle elevation field
(grades ≲ 1 %), so a car's bottom is at ``y ≈ 1.65 m`` give or take a few centimetres to decimetres.

*Intersections.* Every 80–400 m (not on country roads). Signalised ones run a light cycle
(period 50–90 s); the cross street gets green while the road is red (with 2 s all-red). At straight
intersections cars cross on the cross street and some turn on or off the road.

*Vehicles* are kinematic bicycles that track the curvature of their path exactly: with wheelbase
``L`` and steering ``δ = atan(L κ(σ))`` the bicycle equations ::

    Ẋ = v cos ψ,    Ẏ = v sin ψ,    ψ̇ = v tan(δ) / L = v κ(σ),    σ̇ = v

reduce to motion along the path by arc length ``σ``; speed and yaw rate both change (the yaw rate
follows the path curvature and the speed). The speed follows the Intelligent Driver Model (IDM)::

    v̇ = a [1 - (v / v₀)⁴ - (s*(v, Δv) / g)²],     s* = s₀ + max(0, v T + v Δv / (2 √(a b)))

with gap ``g`` to the leader in the same lane (or to a red light's stop line, or to a point where
the car pulls up for a few seconds), desired speed ``v₀`` capped by curves (lateral acceleration
≤ 2.5 m/s²) and by turns ahead. Lane changes shift ``d`` smoothly over 30–60 m of travel,
``d(p) = d₀ + Δd (1 - cos πp) / 2``; the heading then turns by ``atan(∂d/∂σ)`` so the box always
points where the car goes. Kinds of vehicle (:data:`KIND_NAMES`): same-direction traffic in the
ego lane and next to it, oncoming traffic, crossing traffic, turning cars (off the road into the
cross street, or from the cross street onto the road), cars stopping at lights or pulling up, and
parked cars on both sides (the left side facing the other way). Vans and trucks (10 %) move and
occlude like cars but are not cars, so they make no tracks (as in KITTI's ``Car`` class).
Cars are spawned at the edges of a bubble around the ego (260 m ahead, 120 m behind) whenever a
lane has room, so cars keep entering and leaving; 60 frames of warm-up run before frame 0.

*Ego.* The ego is one of the IDM cars (in its own lane, behind its leader, stopping at red lights)
with a desired speed that changes every 8–25 s within 0–15 m/s, occasional stops, and (on
multi-lane roads) lane changes. Its camera is 1.65 m above the road, pitches by
``1.5 mrad per m/s²`` of acceleration (nose down when braking) and yaws by a few mrad of
lane-keeping wobble.

Camera and visibility
---------------------
A car at world ``(X, Y, ψ)`` is moved into the camera at ``(Xₑ, Yₑ, ψₑ)``::

    f = cos ψₑ ΔX + sin ψₑ ΔY,   l = -sin ψₑ ΔX + cos ψₑ ΔY,   x = -l,   z = f
    rotation_y = wrap(-π/2 - (ψ - ψₑ))

(KITTI's ``rotation_y = 0`` faces the camera's +x; the heading vector is ``(cos ry, 0, -sin ry)``,
so a car driving straight ahead has ``ry = -π/2``). ``(x, y, z)`` is the *bottom centre* of the box
``[h, w, l]``. The 8 corners are projected with the KITTI P2 intrinsics (``fx = fy = 721.5377``,
principal point ``(609.56, 172.85)``, image 1242×375; corners closer than 0.3 m are clamped to the
near plane). A car is *in view* when its 2D box overlaps the image by ≥ 2 px each way, its centre is
2 m < z < r and r is the car's labelling range (drawn per car, ``r = 30 + 55 u²`` m: far cars
are often not labelled in KITTI, and this gives KITTI's depth spread). A car that leaves and
comes back is cut into two tracks with the same id.

* ``truncation`` = fraction of the projected 2D box area outside the image, in [0, 1].
* ``occlusion`` = the KITTI level of the covered fraction of the in-image box by boxes of nearer
  vehicles (5×5 sample points; < 15 % → 0, < 50 % → 1, < 85 % → 2, else 3), raised by *occluder
  events* (a pole, a bus or a pedestrian not simulated: level 2 or 3 for 3–15 frames, about one
  event per 150 visible frames).

Per-track metadata in :attr:`Track.extra` (all float arrays of length ``L`` unless noted):
``kind`` (code, :data:`KIND_NAMES`), ``speed`` (m/s), ``yaw_rate`` (rad/s, world frame),
``lane_change`` (1 while changing lanes), ``ego_speed`` (m/s), ``ego_pose`` (L, 3)
``[x, z, rotation_y]`` of the camera in the sequence's world frame (the camera frame at frame 0),
``bbox`` (L, 4) in-image 2D box ``[u1, v1, u2, v2]`` and ``occluded_fraction``.

Randomness: sequence ``k`` uses ``default_rng(SeedSequence([seed, 5003, k]))`` only, so a scene
is the same whatever other scenes are built with it. All scenes of one call are simulated in
lock-step (one numpy operation per frame for every car of every scene): the 21 scenes take
about 2.5 s on one (slow) core.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import (
    DT,
    KITTI_CX,
    KITTI_CY,
    KITTI_FX,
    KITTI_IMAGE_H,
    KITTI_IMAGE_W,
    POSE_DIM,
    YAW,
    Z,
    wrap_angle,
)
from kalpose_env.tracks import Track, split_at_gaps

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: Codes of ``Track.extra["kind"]``.
KIND_SAME: Final[int] = 0
KIND_ONCOMING: Final[int] = 1
KIND_CROSSING: Final[int] = 2
KIND_TURNING: Final[int] = 3
KIND_PARKED: Final[int] = 4
KIND_NAMES: Final[dict[int, str]] = {
    KIND_SAME: "same-direction",
    KIND_ONCOMING: "oncoming",
    KIND_CROSSING: "crossing",
    KIND_TURNING: "turning",
    KIND_PARKED: "parked",
}
#: Scene seed tag: sequence ``k`` draws from ``SeedSequence([seed, SEED_TAG, k])``.
SEED_TAG: Final[int] = 5003

_INF: Final[float] = float("inf")
_ROAD_DS: Final[float] = 0.5  # road sampling step (m)
_PATH_DS: Final[float] = 0.25  # sampling step of cross-street / turn paths (m)
_FAM_BIG: Final[float] = 1.0e6  # separates stop-line families in one sorted key
_CROSS_HALF: Final[float] = 1.7  # cross-street lanes at s_k ± this (m)
_STOP_BACK: Final[float] = 12.0  # road stop line this far before the intersection centre (m)
_CROSS_REACH: Final[float] = 110.0  # cross streets reach this far from the road (m)


@dataclass(frozen=True)
class SceneConfig:
    """Knobs of the simulator; ``synthetic_tracks(..., **kwargs)`` overrides any of them."""

    min_frames: int = 150
    """Shortest sequence (frames); lengths are log-uniform between ``min_frames`` and ``max_frames``."""
    max_frames: int = 800
    """Longest sequence (frames)."""
    warmup_frames: int = 60
    """Frames simulated before frame 0 so that traffic has settled."""
    camera_height: float = 1.65
    """Camera height above the road (m): the y of a car's bottom on flat ground."""
    ego_max_speed: float = 15.0
    """Ego desired speeds are drawn in [0, ego_max_speed] m/s."""
    min_range: float = 30.0
    """Per-car labelling range ``r = min + (max - min) u²``, ``u ~ U(0, 1)`` (m, depth z): far
    cars are often unlabelled in KITTI, so short ranges are more common."""
    max_range: float = 85.0
    """See ``min_range``."""
    min_depth: float = 2.0
    """A car is in view only when its centre depth z exceeds this (m)."""
    traffic_density: float = 1.0
    """Scales the density of moving traffic (inverse headways)."""
    parked_density: float = 1.0
    """Scales the share of kerb occupied by parked cars."""
    other_vehicle_share: float = 0.1
    """Share of vehicles that are vans/trucks: they occlude but make no tracks."""
    occluder_event_rate: float = 1.0 / 150.0
    """Occluder events per visible frame of a car."""
    layout: str | None = None
    """Force one layout of :data:`LAYOUTS` for every sequence (None: drawn per sequence)."""


@dataclass(frozen=True)
class Layout:
    """Cross-section and traffic of one kind of street (offsets ``d`` in m, + = left of the ego)."""

    name: str
    same_lanes: tuple[float, ...]
    oncoming_lanes: tuple[float, ...]
    parking: tuple[float, ...]
    parked_occupancy: float
    speed: float
    """Mean desired speed of traffic (m/s)."""
    gap: float
    """Mean extra headway between moving cars in one lane (m)."""
    intersection_spacing: tuple[float, float]
    """Distance range between intersections (m); (0, 0) for none."""
    signal_prob: float
    ego_turn_prob: float
    cross_gap: float
    """Mean extra headway of cross-street traffic (m)."""


#: Street layouts; ``weight`` is the chance a sequence uses it (KITTI is mostly city/residential).
LAYOUTS: Final[dict[str, tuple[Layout, float]]] = {
    "city": (
        Layout("city", (0.0,), (3.4,), (-2.9, 6.3), 0.22, 11.0, 70.0, (90, 250), 0.85, 0.25, 35.0),
        0.4,
    ),
    "residential": (
        Layout("residential", (0.0,), (3.0,), (-2.7, 5.7), 0.35, 8.0, 140.0, (80, 200), 0.3, 0.25, 80.0),
        0.3,
    ),
    "arterial": (
        Layout("arterial", (0.0, 3.5), (7.5, 11.0), (-2.9,), 0.15, 13.0, 55.0, (150, 400), 0.95, 0.15, 30.0),
        0.2,
    ),
    "road": (
        Layout("road", (-3.6, 0.0), (4.0,), (), 0.0, 14.0, 90.0, (0, 0), 0.0, 0.0, 0.0),
        0.1,
    ),
}


# ------------------------------------------------------------------------------------------
# geometry helpers


def _integrate_path(
    x0: float, y0: float, psi0: float, kappa: FloatArray, ds: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Samples of a planar curve with curvature ``kappa`` per step ``ds`` (midpoint rule).

    Returns ``X, Y, ψ`` of length ``len(kappa) + 1`` (ψ unwrapped).
    """
    psi = psi0 + np.concatenate([[0.0], np.cumsum(kappa * ds)])
    mid = 0.5 * (psi[1:] + psi[:-1])
    x = x0 + np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
    y = y0 + np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])
    return x, y, psi


def _speed_limit(kappa: FloatArray, ds: float, reverse: bool, a_lat: float = 2.5) -> FloatArray:
    """Curve speed limit ``√(a_lat/|κ|)`` anticipated with 2 m/s² braking in the travel direction.

    ``v_lim²(σ) = min over σ' ahead of [v_c²(σ') + 2 b (σ' - σ)]``: a cumulative minimum.
    """
    vc2 = np.minimum(a_lat / np.maximum(np.abs(kappa), 1e-9), 40.0**2)
    s = np.arange(len(kappa)) * ds
    b2 = 2.0 * 2.0
    if not reverse:
        m = np.minimum.accumulate((vc2 + b2 * s)[::-1])[::-1]
        return np.sqrt(np.maximum(m - b2 * s, 0.0))
    m = np.minimum.accumulate(vc2 - b2 * s)
    return np.sqrt(np.maximum(m + b2 * s, 0.0))


def _box_corners(gt: FloatArray, dims: FloatArray) -> FloatArray:
    """(n, 8, 3) corners of KITTI boxes: ``gt`` (n, 4) bottom-centre pose, ``dims`` (n, 3) h w l."""
    h, w, length = dims[:, 0:1], dims[:, 1:2], dims[:, 2:3]
    xc = 0.5 * length * np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64)
    zc = 0.5 * w * np.array([1, -1, -1, 1, 1, -1, -1, 1], dtype=np.float64)
    yc = -h * np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=np.float64)
    c, s = np.cos(gt[:, YAW : YAW + 1]), np.sin(gt[:, YAW : YAW + 1])
    x = c * xc + s * zc + gt[:, 0:1]
    z = -s * xc + c * zc + gt[:, Z : Z + 1]
    y = yc + gt[:, 1:2]
    return np.stack([x, y, z], axis=-1)


def project_boxes(gt: FloatArray, dims: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Project 3D boxes into the KITTI image.

    Args:
        gt: (n, 4) poses [x, y, z, yaw] (bottom centre, camera frame).
        dims: (n, 3) sizes [h, w, l].

    Returns:
        ``box`` (n, 4) the full 2D box [u1, v1, u2, v2] of the 8 projected corners (depths clamped
        to ≥ 0.3 m), ``clipped`` (n, 4) the same box clipped to the image, and ``truncation`` (n,)
        the fraction of the full box's area outside the image (1 when it misses the image).
    """
    corners = _box_corners(gt, dims)
    depth = np.maximum(corners[..., 2], 0.3)
    u = KITTI_FX * corners[..., 0] / depth + KITTI_CX
    v = KITTI_FX * corners[..., 1] / depth + KITTI_CY
    box = np.stack([u.min(1), v.min(1), u.max(1), v.max(1)], axis=1)
    lim = np.array([0.0, 0.0, KITTI_IMAGE_W, KITTI_IMAGE_H])
    clipped = np.concatenate([np.maximum(box[:, :2], lim[:2]), np.minimum(box[:, 2:], lim[2:])], 1)
    area = np.maximum((box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1]), 1e-9)
    inside = np.clip(clipped[:, 2] - clipped[:, 0], 0, None) * np.clip(clipped[:, 3] - clipped[:, 1], 0, None)
    return box, clipped, np.clip(1.0 - inside / area, 0.0, 1.0)


def occluded_fraction(
    frame: IntArray, clipped: FloatArray, distance: FloatArray, grid: int = 5, shrink: float = 0.1
) -> FloatArray:
    """Fraction of each 2D box covered by the boxes of nearer objects in the same frame.

    All frames at once: every ordered pair (i, j) of boxes of one frame with ``distance[j] <
    distance[i]`` and overlapping boxes is formed, ``grid × grid`` sample points of box ``i`` are
    tested against box ``j``, and a point counts as covered if any nearer box contains it (so
    overlapping occluders are not double counted). An occluder's box is shrunk by ``shrink`` of
    its width and height on each side: a car's silhouette does not fill the corners of its box.
    """
    n = len(frame)
    if n == 0:
        return np.zeros(0)
    order = np.argsort(frame, kind="stable")
    f = frame[order]
    box = clipped[order]
    dist = distance[order]
    uniq, start, counts = np.unique(f, return_index=True, return_counts=True)
    grp = np.searchsorted(uniq, f)
    reps = counts[grp]
    i_rep = np.repeat(np.arange(n), reps)
    ptr = np.concatenate([[0], np.cumsum(reps)[:-1]])
    within = np.arange(len(i_rep)) - np.repeat(ptr, reps)
    j_rep = start[grp][i_rep] + within
    bw = (box[:, 2] - box[:, 0]) * shrink
    bh = (box[:, 3] - box[:, 1]) * shrink
    occ_box = box + np.stack([bw, bh, -bw, -bh], axis=1)
    bi, bj = box[i_rep], occ_box[j_rep]
    keep = (
        (dist[j_rep] < dist[i_rep])
        & (bj[:, 0] < bi[:, 2])
        & (bj[:, 2] > bi[:, 0])
        & (bj[:, 1] < bi[:, 3])
        & (bj[:, 3] > bi[:, 1])
    )
    i_k, bi, bj = i_rep[keep], bi[keep], bj[keep]
    g = (np.arange(grid) + 0.5) / grid
    gu, gv = np.meshgrid(g, g, indexing="ij")
    pu = bi[:, 0:1] + gu.ravel() * (bi[:, 2:3] - bi[:, 0:1])
    pv = bi[:, 1:2] + gv.ravel() * (bi[:, 3:4] - bi[:, 1:2])
    inside = (pu >= bj[:, 0:1]) & (pu <= bj[:, 2:3]) & (pv >= bj[:, 1:2]) & (pv <= bj[:, 3:4])
    cell = (i_k[:, None] * grid * grid + np.arange(grid * grid))[inside]
    covered = np.bincount(cell, minlength=n * grid * grid).reshape(n, grid * grid) > 0
    out = np.empty(n)
    out[order] = covered.mean(axis=1)
    return out


def occlusion_level(fraction: FloatArray) -> IntArray:
    """KITTI-like occlusion level of a covered fraction: < .15 → 0, < .5 → 1, < .85 → 2, else 3."""
    return np.digitize(fraction, [0.15, 0.5, 0.85]).astype(np.int64)


# ------------------------------------------------------------------------------------------
# the road and its intersections


@dataclass
class _Road:
    x: FloatArray
    y: FloatArray
    psi: FloatArray
    kappa: FloatArray
    vlim_fwd: FloatArray
    vlim_rev: FloatArray
    inter_s: FloatArray  # (K,) intersection centres (road s)
    inter_turn: BoolArray  # ego (and the road) turns there
    signal: BoolArray
    cycle: FloatArray
    green: FloatArray
    offset: FloatArray
    length: float

    def at(self, s: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """Centre-line x, y, heading and curvature at arc lengths ``s`` (linear interpolation)."""
        fi = np.minimum(np.maximum(s * (1.0 / _ROAD_DS), 0.0), len(self.x) - 1.000001)
        i = fi.astype(np.int64)
        a = fi - i
        x = self.x[i] + a * (self.x[i + 1] - self.x[i])
        y = self.y[i] + a * (self.y[i + 1] - self.y[i])
        psi = self.psi[i] + a * (self.psi[i + 1] - self.psi[i])
        return x, y, psi, self.kappa[np.minimum(i, len(self.kappa) - 1)]


def _build_road(
    rng: np.random.Generator, layout: Layout, length: float, s_ego: float, cfg: SceneConfig
) -> _Road:
    n = int(np.ceil(length / _ROAD_DS)) + 1
    s = np.arange(n) * _ROAD_DS
    # intersections
    lo, hi = layout.intersection_spacing
    centres: list[float] = []
    if hi > 0:
        pos = s_ego + rng.uniform(-0.8, 0.6) * lo
        while pos < length - 60.0:
            if pos > 60.0:
                centres.append(pos)
            pos += rng.uniform(lo, hi)
    inter_s = np.asarray(centres, dtype=np.float64)
    k = len(inter_s)
    inter_turn = rng.random(k) < layout.ego_turn_prob
    # gentle curvature: slow sinusoids, straight near intersections
    kappa = np.zeros(n)
    n_sin = 4
    kstd = rng.uniform(1 / 2000, 1 / 600)
    for _ in range(n_sin):
        lam = rng.uniform(250.0, 1500.0)
        kappa += kstd * np.sqrt(2.0 / n_sin) * np.sin(2 * np.pi * s / lam + rng.uniform(0, 2 * np.pi))
    if k:
        dist = np.min(np.abs(s[:, None] - inter_s[None, :]), axis=1)
        kappa *= np.clip((dist - 35.0) / 35.0, 0.0, 1.0)
        for c, turn in zip(inter_s, inter_turn, strict=True):
            if turn:
                radius = rng.uniform(12.0, 20.0)
                half = 0.25 * np.pi * radius
                kappa[np.abs(s - c) < half] = rng.choice([-1.0, 1.0]) / radius
    x, y, psi = _integrate_path(0.0, 0.0, rng.uniform(-np.pi, np.pi), kappa[:-1], _ROAD_DS)
    signal = rng.random(k) < layout.signal_prob
    cycle = rng.uniform(50.0, 90.0, k)
    return _Road(
        x=x,
        y=y,
        psi=psi,
        kappa=kappa,
        vlim_fwd=_speed_limit(kappa, _ROAD_DS, reverse=False),
        vlim_rev=_speed_limit(kappa, _ROAD_DS, reverse=True),
        inter_s=inter_s,
        inter_turn=inter_turn,
        signal=signal,
        cycle=cycle,
        green=rng.uniform(0.45, 0.65, k),
        offset=rng.uniform(0.0, 1.0, k) * cycle,
        length=float(s[-1]),
    )


# ------------------------------------------------------------------------------------------
# the traffic simulation


_STATIC_FIELDS: Final[tuple[str, ...]] = (
    "h", "w", "l", "v0", "th", "s0", "amax", "b", "range", "s", "dirn", "d", "d_from", "d_to",
    "lc_p", "lc_len", "sig", "v", "stop_q", "stop_dur", "stop_rel", "cap_q", "cap_v",
    "switch_q",
)  # fmt: skip
_INT_FIELDS: Final[tuple[str, ...]] = (
    "kind", "mode", "lane", "fam", "path", "turn_k", "turn_c", "is_other", "in_lc", "active",
    "seq",
)  # fmt: skip


_FI: Final[dict[str, int]] = {k: n for n, k in enumerate(_STATIC_FIELDS)}
_II: Final[dict[str, int]] = {k: n for n, k in enumerate(_INT_FIELDS)}


class _Cars:
    """Struct-of-arrays of vehicle slots (grown on demand).

    ``F`` (float fields × slots) and ``I`` (int fields × slots) hold everything, so one step
    gathers all active cars with one fancy index; ``f`` and ``i`` are per-field row views.
    """

    def __init__(self, cap: int = 512) -> None:
        self.n = 0
        self._alloc(np.zeros((len(_STATIC_FIELDS), cap)), np.zeros((len(_INT_FIELDS), cap), np.int64))

    def _alloc(self, F: FloatArray, I: IntArray) -> None:
        self.F, self.I = F, I
        self.f: dict[str, FloatArray] = {k: F[n] for k, n in _FI.items()}
        self.i: dict[str, IntArray] = {k: I[n] for k, n in _II.items()}

    def add(self, **attrs: float) -> int:
        if self.n == self.F.shape[1]:
            self._alloc(
                np.concatenate([self.F, np.zeros_like(self.F)], 1),
                np.concatenate([self.I, np.zeros_like(self.I)], 1),
            )
        j = self.n
        self.n += 1
        for k in ("stop_q", "stop_rel", "cap_q", "switch_q", "cap_v"):
            self.f[k][j] = _INF
        self.i["path"][j] = -1
        self.i["active"][j] = 1
        for k, val in attrs.items():
            if k in self.f:
                self.f[k][j] = val
            else:
                self.i[k][j] = int(val)
        return j


class _Paths:
    """Bank of sampled paths (cross streets, turns), concatenated for vectorised look-up."""

    def __init__(self) -> None:
        self._chunks: list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]] = []
        self.start: list[int] = []
        self.count: list[int] = []
        self._total = 0
        self._dirty = True
        self.x = self.y = self.psi = self.vlim = np.zeros(0)
        self.start_arr = np.zeros(0, dtype=np.int64)
        self.count_arr = np.zeros(0, dtype=np.int64)

    def add(self, x: FloatArray, y: FloatArray, psi: FloatArray, kappa: FloatArray) -> int:
        """Add a path sampled every ``_PATH_DS`` m (``kappa`` per step); returns its id."""
        vlim = _speed_limit(np.append(kappa, 0.0), _PATH_DS, False)
        self._chunks.append((x, y, psi, vlim))
        self.start.append(self._total)
        self.count.append(len(x))
        self._total += len(x)
        self._dirty = True
        return len(self.start) - 1

    def _pack(self) -> None:
        if self._dirty:
            self.x, self.y, self.psi, self.vlim = (
                np.concatenate([c[k] for c in self._chunks]) for k in range(4)
            )
            self.start_arr = np.asarray(self.start, dtype=np.int64)
            self.count_arr = np.asarray(self.count, dtype=np.int64)
            self._dirty = False

    def at(self, p: IntArray, sig: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """x, y, heading and speed limit of paths ``p`` at arc lengths ``sig``."""
        self._pack()
        fi = np.minimum(np.maximum(sig * (1.0 / _PATH_DS), 0.0), self.count_arr[p] - 1.000001)
        i0 = fi.astype(np.int64)
        a = fi - i0
        i = self.start_arr[p] + i0
        x = self.x[i] + a * (self.x[i + 1] - self.x[i])
        y = self.y[i] + a * (self.y[i + 1] - self.y[i])
        psi = self.psi[i] + a * (self.psi[i + 1] - self.psi[i])
        return x, y, psi, self.vlim[i]


@dataclass
class _Entry:
    """Where new vehicles appear: a lane end (road bubble edge or cross-street start)."""

    lane: int
    side: int  # +1: cars flow away towards higher q; -1: the entry is the lane's high-q end
    kind: int
    dirn: float  # road direction (0 for cross paths)
    d: float  # road lane offset
    paths: tuple[int, ...] = ()  # cross entries: (straight, turn-on, turn-on)
    inter: int = -1
    next_gap: float = 0.0
    road_edge: str = ""  # "front" / "rear" for road entries
    seq: int = 0  # scene (position in the batch)


@dataclass
class _Record:
    """Per-frame states of moving vehicles (flat arrays, appended frame by frame)."""

    t: list[IntArray]
    car: list[IntArray]
    x: list[FloatArray]
    y: list[FloatArray]
    psi: list[FloatArray]
    v: list[FloatArray]
    lc: list[FloatArray]


class _Scene:
    """One sequence: its road, entries, ego plan and random generator (simulated by a _World)."""

    def __init__(
        self,
        world: _World,
        idx: int,
        rng: np.random.Generator,
        layout: Layout,
        n_frames: int,
        cfg: SceneConfig,
    ):
        self.world = world
        self.idx = idx
        self.sequence = idx
        self.rng = rng
        self.lay = layout
        self.cfg = cfg
        self.n_frames = n_frames
        self.n_total = n_frames + cfg.warmup_frames
        self.s_start = 250.0
        length = self.s_start + cfg.ego_max_speed * 1.05 * self.n_total * DT + 450.0
        self.road = _build_road(rng, layout, length, self.s_start, cfg)
        self.paths = world.paths
        self.cars = world.cars
        self.lane_base = idx * 10000
        self.fam_fwd, self.fam_rev = 2 * idx, 2 * idx + 1
        self.inter_base = world.add_intersections(self.road)
        same = sorted(layout.same_lanes)
        onc = sorted(layout.oncoming_lanes)
        self.same = same
        self.onc = onc
        self.d_axis = 0.5 * (same[-1] + onc[0])
        every = list(layout.same_lanes + layout.oncoming_lanes + layout.parking)
        self.half_width = 0.5 * (max(every) - min(every)) + 1.5
        self.lane_d: dict[int, float] = {}
        self.lane_dir: dict[int, float] = {}
        for j, d in enumerate(same):
            self.lane_d[self.lane_base + j] = d
            self.lane_dir[self.lane_base + j] = 1.0
        for j, d in enumerate(onc):
            self.lane_d[self.lane_base + 10 + j] = d
            self.lane_dir[self.lane_base + 10 + j] = -1.0
        self.next_lane_key = self.lane_base + 100
        self.entries: list[_Entry] = []
        #: turn-on path id → (σ at the end of the arc, road s there, direction, target lane d)
        self.turn_on: dict[int, tuple[float, float, float, float]] = {}
        n_w = 3
        lam = rng.uniform(300.0, 900.0, n_w)
        ang = rng.uniform(0.0, 2 * np.pi, n_w)
        #: ground elevation waves: rows [amplitude, kx, ky, phase]
        self.waves = np.stack(
            [
                rng.uniform(0.1, 0.4, n_w),
                2 * np.pi / lam * np.cos(ang),
                2 * np.pi / lam * np.sin(ang),
                rng.uniform(0.0, 2 * np.pi, n_w),
            ],
            axis=1,
        )
        self._setup_stop_lines_and_cross()
        self._setup_entries()
        self._setup_ego()
        for e in self.entries:
            e.seq = idx
        world.entries.extend(self.entries)

    # -- set-up ------------------------------------------------------------------------
    def _add_stops(self, fam: int, q: float, inter: int, cross: bool) -> None:
        self.world.add_stop(fam, q, self.inter_base + inter, cross)

    def _setup_stop_lines_and_cross(self) -> None:
        road = self.road
        for k, (sk, turn, sig) in enumerate(zip(road.inter_s, road.inter_turn, road.signal, strict=True)):
            if sig:
                self._add_stops(self.fam_fwd, sk - _STOP_BACK, k, False)
                self._add_stops(self.fam_rev, -(sk + _STOP_BACK), k, False)
            if turn or not sig or self.lay.cross_gap <= 0:
                continue
            for c in (1, -1):
                s_c = sk + c * _CROSS_HALF
                cx, cy, cpsi, _ = road.at(np.array([s_c]))
                nx, ny = -np.sin(cpsi[0]), np.cos(cpsi[0])
                d_start = self.d_axis - c * _CROSS_REACH
                n_pts = int(2 * _CROSS_REACH / _PATH_DS) + 1
                dd = d_start + c * np.arange(n_pts) * _PATH_DS
                px, py = cx[0] + dd * nx, cy[0] + dd * ny
                heading = cpsi[0] + c * np.pi / 2
                straight = self.paths.add(px, py, np.full(n_pts, heading), np.zeros(n_pts - 1))
                lane = self._new_lane()
                sig_stop = _CROSS_REACH - self.half_width - 3.0
                self._add_stops(self.world.fam_path0 + straight, sig_stop, k, True)
                turns: list[int] = []
                for dirn in (1.0, -1.0):
                    if dirn > 0:
                        d_t = self.same[0] if c > 0 else self.same[-1]
                    else:
                        d_t = self.onc[0] if c > 0 else self.onc[-1]
                    radius = self.rng.uniform(5.5, 7.5) if c * dirn > 0 else self.rng.uniform(8.0, 10.0)
                    n_arc = round(0.5 * np.pi * radius / _PATH_DS)
                    radius = n_arc * _PATH_DS / (0.5 * np.pi)
                    n_a = round(c * (d_t - c * radius - d_start) / _PATH_DS)
                    tau = -c * dirn
                    kap = np.concatenate([np.full(n_arc, tau / radius), np.zeros(12)])
                    ax, ay, apsi = _integrate_path(float(px[n_a]), float(py[n_a]), heading, kap, _PATH_DS)
                    x_all = np.concatenate([px[:n_a], ax])
                    y_all = np.concatenate([py[:n_a], ay])
                    psi_all = np.concatenate([np.full(n_a, heading), apsi])
                    k_all = np.concatenate([np.zeros(n_a), kap])
                    p = self.paths.add(x_all, y_all, psi_all, k_all)
                    self._add_stops(self.world.fam_path0 + p, sig_stop, k, True)
                    self.turn_on[p] = (n_a + n_arc) * _PATH_DS, s_c + dirn * radius, dirn, d_t
                    turns.append(p)
                self.entries.append(
                    _Entry(lane, 1, KIND_CROSSING, 0.0, 0.0, (straight, *turns), k, self.headway(True))
                )

    def _new_lane(self) -> int:
        self.next_lane_key += 1
        return self.next_lane_key

    def headway(self, cross: bool = False) -> float:
        mean = (self.lay.cross_gap if cross else self.lay.gap) / max(self.cfg.traffic_density, 1e-3)
        return 8.0 + float(self.rng.exponential(mean))

    def _setup_entries(self) -> None:
        for key, d in self.lane_d.items():
            dirn = self.lane_dir[key]
            kind = KIND_SAME if dirn > 0 else KIND_ONCOMING
            if dirn > 0:
                self.entries.append(_Entry(key, 1, kind, dirn, d, road_edge="rear", next_gap=self.headway()))
                self.entries.append(
                    _Entry(key, -1, kind, dirn, d, road_edge="front", next_gap=self.headway())
                )
            else:
                self.entries.append(_Entry(key, 1, kind, dirn, d, road_edge="front", next_gap=self.headway()))

    def _setup_ego(self) -> None:
        rng, cfg = self.rng, self.cfg
        ego_lane = int(np.flatnonzero(np.asarray(self.same) == 0.0)[0])
        v_start = 0.0 if rng.random() < 0.2 else rng.uniform(4.0, cfg.ego_max_speed)
        self.ego = self.cars.add(
            kind=-1, h=1.5, w=1.7, l=4.5, v0=v_start, th=1.2, s0=2.5, amax=1.5, b=2.0,
            s=self.s_start, dirn=1.0, d=0.0, d_from=0.0, d_to=0.0, v=v_start,
            lane=self.lane_base + ego_lane, fam=self.fam_fwd, is_other=1, seq=self.idx,
        )  # fmt: skip
        # desired-speed schedule and pull-up stops of the ego
        n = self.n_total
        v0 = np.empty(n)
        self.ego_stop_at: dict[int, float] = {}
        t = 0
        first = True
        while t < n:
            dur = int(rng.uniform(8.0, 25.0) / DT)
            if first and v_start == 0.0:
                self.ego_stop_at[0] = rng.uniform(3.0, 25.0)
            elif rng.random() < 0.1:
                self.ego_stop_at[t] = rng.uniform(3.0, 12.0)
            if rng.random() < 0.15:
                v0[t : t + dur] = rng.uniform(2.0, 6.0)
            else:
                v0[t : t + dur] = rng.uniform(7.0, cfg.ego_max_speed)
            first = False
            t += dur
        self.ego_v0 = v0
        self.wobble = np.zeros(n)
        tt = np.arange(n) * DT
        for _ in range(3):
            self.wobble += rng.uniform(0.0, 0.003) * np.sin(
                2 * np.pi * tt / rng.uniform(2.0, 12.0) + rng.uniform(0, 6.3)
            )

    # -- vehicles ------------------------------------------------------------------------
    def _new_vehicle_attrs(self, kind: int) -> dict[str, float]:
        rng = self.rng
        other = rng.random() < self.cfg.other_vehicle_share
        if other:
            h, w, length = rng.uniform(2.0, 3.4), rng.uniform(1.9, 2.5), rng.uniform(5.0, 10.0)
        else:
            h = float(np.clip(rng.normal(1.53, 0.14), 1.25, 2.0))
            w = float(np.clip(rng.normal(1.63, 0.10), 1.4, 1.95))
            length = float(np.clip(rng.normal(3.88, 0.43), 3.0, 5.2))
        return {
            "kind": kind,
            "is_other": int(other),
            "h": h,
            "w": w,
            "l": length,
            "th": rng.uniform(1.0, 1.8),
            "s0": rng.uniform(2.0, 3.0),
            "amax": rng.uniform(1.0, 2.0),
            "b": rng.uniform(1.5, 2.5),
            "range": self.draw_range(1)[0],
        }

    def draw_range(self, n: int) -> FloatArray:
        lo, hi = self.cfg.min_range, self.cfg.max_range
        return lo + (hi - lo) * self.rng.random(n) ** 2

    def draw_v0(self) -> float:
        return max(3.0, float(self.rng.normal(self.lay.speed, 0.15 * self.lay.speed)))

    def spawn_road(self, e: _Entry, s: float, v0: float, v_lead: float) -> None:
        rng = self.rng
        attrs = self._new_vehicle_attrs(e.kind)
        v = min(v0, v_lead) if np.isfinite(v_lead) else v0
        j = self.cars.add(
            **attrs, v0=v0, v=v, s=s, dirn=e.dirn, d=e.d, d_from=e.d, d_to=e.d, lane=e.lane,
            fam=self.fam_fwd if e.dirn > 0 else self.fam_rev, seq=self.idx,
        )  # fmt: skip
        cars = self.cars
        # a few cars pull up for a while (parking manoeuvre, drop-off)
        if rng.random() < 0.05:
            cars.f["stop_q"][j] = e.dirn * s + rng.uniform(40.0, 200.0)
            cars.f["stop_dur"][j] = rng.uniform(3.0, 12.0)
        # turn off the road at the next straight signalised intersection with cross traffic
        if rng.random() < 0.3 and len(self.road.inter_s):
            ks = self.road.inter_s
            ahead = np.flatnonzero((ks - s) * e.dirn > _STOP_BACK + 5.0)
            if len(ahead):
                k = int(ahead[0] if e.dirn > 0 else ahead[-1])
                has_cross = self.road.signal[k] and not self.road.inter_turn[k] and self.lay.cross_gap > 0
                lanes = self.same if e.dirn > 0 else self.onc
                outer, inner = (lanes[0], lanes[-1]) if e.dirn > 0 else (lanes[-1], lanes[0])
                options = []
                if e.d == outer:
                    options.append(-e.dirn)  # right turn
                if e.d == inner:
                    options.append(e.dirn)  # left turn
                if has_cross and options:
                    c = float(rng.choice(options))
                    cars.i["turn_k"][j] = k
                    cars.i["turn_c"][j] = int(c)
                    cars.i["kind"][j] = KIND_TURNING
                    q_sw = e.dirn * (ks[k] - e.dirn * _STOP_BACK)
                    cars.f["switch_q"][j] = q_sw
                    cars.f["cap_q"][j] = q_sw + 6.0
                    cars.f["cap_v"][j] = rng.uniform(3.5, 5.0)

    def spawn_cross(self, e: _Entry, v_lead: float) -> None:
        rng = self.rng
        turn = rng.random() < 0.3
        p = e.paths[1 + int(rng.integers(2))] if turn else e.paths[0]
        attrs = self._new_vehicle_attrs(KIND_TURNING if turn else KIND_CROSSING)
        v0 = max(4.0, rng.normal(11.0, 1.5))
        v = min(v0, v_lead) if np.isfinite(v_lead) else v0
        fam = self.world.fam_path0 + p
        j = self.cars.add(**attrs, v0=v0, v=v, mode=1, path=p, sig=0.0, lane=e.lane, fam=fam, seq=self.idx)
        if p in self.turn_on:
            self.cars.f["switch_q"][j] = self.turn_on[p][0]

    def switch(self, j: int) -> None:
        """Road → turn path (at the stop line) or turn path → road (at the end of the arc)."""
        cars, road, rng = self.cars, self.road, self.rng
        f, i = cars.f, cars.i
        if i["mode"][j] == 0:
            k, c, dirn = int(i["turn_k"][j]), float(i["turn_c"][j]), float(f["dirn"][j])
            s_sw = f["switch_q"][j] * dirn
            over = f["s"][j] * dirn - f["switch_q"][j]
            sk = road.inter_s[k]
            s_c = sk + c * _CROSS_HALF
            radius = rng.uniform(5.5, 7.5) if c * dirn < 0 else rng.uniform(8.0, 10.0)
            lead = max(dirn * (s_c - dirn * radius - s_sw), 0.0)
            d0 = f["d"][j]
            x0, y0, psi0, _ = road.at(np.array([s_sw]))
            px = x0[0] - d0 * np.sin(psi0[0])
            py = y0[0] + d0 * np.cos(psi0[0])
            heading = psi0[0] + (0.0 if dirn > 0 else np.pi)
            n_l, n_arc, n_out = round(lead / _PATH_DS), round(0.5 * np.pi * radius / _PATH_DS), 480
            tau = c * dirn
            kap = np.concatenate(
                [np.zeros(n_l), np.full(n_arc, tau * 0.5 * np.pi / (n_arc * _PATH_DS)), np.zeros(n_out)]
            )
            xs, ys, psis = _integrate_path(px, py, heading, kap, _PATH_DS)
            p = self.paths.add(xs, ys, psis, kap)
            i["mode"][j] = 1
            i["path"][j] = p
            f["sig"][j] = over
            i["lane"][j] = self._new_lane()
            i["fam"][j] = self.world.fam_path0 + p
            f["switch_q"][j] = _INF
        else:
            p = int(i["path"][j])
            _, s_end, dirn, d_t = self.turn_on[p]
            # project the car's position onto the (straight) road near the intersection and
            # blend the few-cm grid mismatch away with a short lateral move
            px, py, _, _ = self.paths.at(np.array([p]), np.array([f["sig"][j]]))
            cx, cy, cpsi, _ = road.at(np.array([s_end]))
            ddx, ddy = px[0] - cx[0], py[0] - cy[0]
            along = np.cos(cpsi[0]) * ddx + np.sin(cpsi[0]) * ddy
            lat = -np.sin(cpsi[0]) * ddx + np.cos(cpsi[0]) * ddy
            i["mode"][j] = 0
            f["s"][j] = s_end + along
            f["dirn"][j] = dirn
            f["d"][j] = f["d_from"][j] = lat
            f["d_to"][j] = d_t
            i["in_lc"][j] = 1
            f["lc_p"][j] = 0.0
            f["lc_len"][j] = 15.0
            lanes = self.same if dirn > 0 else self.onc
            i["lane"][j] = self.lane_base + lanes.index(d_t) + (0 if dirn > 0 else 10)
            i["fam"][j] = self.fam_fwd if dirn > 0 else self.fam_rev
            i["path"][j] = -1
            f["switch_q"][j] = _INF

    def initial_traffic(self) -> None:
        """Fill the bubble with cars at headway spacing before the warm-up starts."""
        s_e = self.s_start
        for e in self.entries:
            if not e.road_edge or (e.road_edge == "rear" and e.dirn > 0):
                continue
            pos = s_e - 110.0 + self.headway() * self.rng.random()
            while pos < s_e + 250.0:
                if not (e.d == 0.0 and e.dirn > 0 and abs(pos - s_e) < 12.0):
                    self.spawn_road(e, pos, self.draw_v0(), _INF)
                pos += self.headway() + 5.0


class _World:
    """All scenes of one call, simulated in lock-step: one numpy operation advances every car of
    every scene, so the cost per frame is paid once, not once per scene. Scenes never interact
    (lanes, stop lines and paths carry scene-unique keys) and each draws only from its own
    generator, so a scene's result does not depend on which other scenes are simulated with it.
    """

    def __init__(self, n_scenes: int) -> None:
        self.cars = _Cars()
        self.paths = _Paths()
        self.fam_path0 = 2 * n_scenes
        self.scenes: list[_Scene] = []
        self.entries: list[_Entry] = []
        self.rec = _Record([], [], [], [], [], [], [])
        self._stops: list[tuple[float, float, int, bool]] = []
        self._roads: list[_Road] = []
        self._inter: list[FloatArray] = []
        self.n_inter = 0

    # -- registration by scenes -----------------------------------------------------------
    def add_intersections(self, road: _Road) -> int:
        base = self.n_inter
        self._roads.append(road)
        k = len(road.inter_s)
        self._inter.append(
            np.stack([road.cycle, road.green, road.offset, road.signal.astype(np.float64)], 1)
            if k
            else np.zeros((0, 4))
        )
        self.n_inter += k
        return base

    def add_stop(self, fam: int, q: float, inter: int, cross: bool) -> None:
        self._stops.append((float(fam), q, inter, cross))

    def finalize(self) -> None:
        """Freeze the banks once every scene is set up (roads, intersections, stop lines)."""
        roads = self._roads
        self.r_start = np.cumsum([0] + [len(r.x) for r in roads])[:-1].astype(np.int64)
        self.r_n = np.array([len(r.x) for r in roads], dtype=np.int64)
        self.rx = np.concatenate([r.x for r in roads])
        self.ry = np.concatenate([r.y for r in roads])
        self.rpsi = np.concatenate([r.psi for r in roads])
        self.rvf = np.concatenate([r.vlim_fwd for r in roads])
        self.rvr = np.concatenate([r.vlim_rev for r in roads])
        inter = np.concatenate(self._inter) if self._inter else np.zeros((0, 4))
        self.i_cycle, self.i_green = inter[:, 0], inter[:, 1] * inter[:, 0]
        self.i_off, self.i_signal = inter[:, 2], inter[:, 3] > 0
        st = sorted(self._stops, key=lambda r: r[0] * _FAM_BIG + r[1])
        self.stop_fam = np.array([r[0] for r in st], dtype=np.int64)
        self.stop_q = np.array([r[1] for r in st])
        self.stop_inter = np.array([r[2] for r in st], dtype=np.int64)
        self.stop_cross = np.array([r[3] for r in st], dtype=bool)
        self.stop_key = self.stop_fam * _FAM_BIG + self.stop_q
        sc = self.scenes
        n_t = max(s.n_total for s in sc)
        self.n_total = np.array([s.n_total for s in sc])
        self.ego_slot = np.array([s.ego for s in sc], dtype=np.int64)
        self.ego_v0 = np.zeros((len(sc), n_t))
        for s in sc:
            self.ego_v0[s.idx, : s.n_total] = s.ego_v0
        self.ego_acc = np.zeros((len(sc), n_t))
        self.ego_pose = np.zeros((len(sc), n_t, 4))  # X, Y, psi, v
        self.ego_s = np.zeros((len(sc), n_t))
        en = self.entries
        self.e_seq = np.array([e.seq for e in en], dtype=np.int64)
        self.e_edge = np.array([{"": 0, "rear": 1, "front": 2}[e.road_edge] for e in en])
        self.e_dirn = np.array([e.dirn for e in en])
        self.e_lane = np.array([e.lane for e in en], dtype=np.int64)
        self.e_side = np.array([e.side for e in en])
        self.e_inter_s = np.array([sc[e.seq].road.inter_s[e.inter] if e.inter >= 0 else 0.0 for e in en])
        self.e_rlen = np.array([sc[e.seq].road.length for e in en])
        self._cur: tuple[IntArray, FloatArray, IntArray, FloatArray] = (
            np.zeros(0, dtype=np.int64),
            np.zeros(0),
            np.zeros(0, dtype=np.int64),
            np.zeros(0),
        )

    def road_at(self, s: FloatArray, seq: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Centre line x, y, heading of each car's own road at arc length ``s``."""
        fi = np.minimum(np.maximum(s * (1.0 / _ROAD_DS), 0.0), self.r_n[seq] - 1.000001)
        i0 = fi.astype(np.int64)
        a = fi - i0
        i = self.r_start[seq] + i0
        x = self.rx[i] + a * (self.rx[i + 1] - self.rx[i])
        y = self.ry[i] + a * (self.ry[i + 1] - self.ry[i])
        return x, y, self.rpsi[i] + a * (self.rpsi[i + 1] - self.rpsi[i])

    def _red(self, js: IntArray, tsec: float) -> BoolArray:
        """Whether stop lines ``js`` show red at ``tsec`` (road and cross phases, 2 s all-red)."""
        k = self.stop_inter[js]
        cyc = self.i_cycle[k]
        ph = np.mod(tsec + self.i_off[k], cyc)
        g = self.i_green[k]
        sig = self.i_signal[k]
        road_red = sig & (ph >= g)
        cross_red = ~(sig & (ph >= g + 2.0) & (ph < cyc - 2.0))
        return np.where(self.stop_cross[js], cross_red, road_red)

    # -- one time step ---------------------------------------------------------------------
    def step(self, t: int) -> None:
        """Advance every active vehicle of every scene by one frame (IDM, lane changes, turns)."""
        cars, F, I, fi, ii = self.cars, self.cars.F, self.cars.I, _FI, _II
        tsec = t * DT
        live = np.flatnonzero(t < self.n_total)
        for sc in self.scenes:
            if t == sc.n_total:  # scene over: retire its vehicles
                I[ii["active"], : cars.n] *= cars.I[ii["seq"], : cars.n] != sc.idx
            elif t < sc.n_total and t in sc.ego_stop_at:
                e = sc.ego
                v_e = F[fi["v"], e]
                F[fi["stop_q"], e] = F[fi["s"], e] + max(v_e * v_e / 3.0, 3.0) + 3.0
                F[fi["stop_dur"], e] = sc.ego_stop_at[t]
                F[fi["stop_rel"], e] = _INF
        egos = self.ego_slot[live]
        F[fi["v0"], egos] = self.ego_v0[live, t]
        ids = np.flatnonzero(I[ii["active"], : cars.n])
        ego_pos = np.searchsorted(ids, egos)
        G, H = F[:, ids], I[:, ids]
        seq = H[ii["seq"]]
        ego_of = np.zeros(len(self.scenes), dtype=np.int64)
        ego_of[live] = ego_pos
        ego_of = ego_of[seq]  # position (in ids) of each car's own ego
        road_m = H[ii["mode"]] == 0
        s, dirn, sig, v, length = G[fi["s"]], G[fi["dirn"]], G[fi["sig"]], G[fi["v"]], G[fi["l"]]
        q = np.where(road_m, dirn * s, sig)
        lane = H[ii["lane"]]
        half = 0.5 * length
        # leader in the same lane: the next car along q
        order = np.lexsort((q, lane))
        gap = np.full(len(ids), _INF)
        dv = np.zeros(len(ids))
        lo, hi = order[:-1], order[1:]
        same = lane[lo] == lane[hi]
        lo, hi = lo[same], hi[same]
        gap[lo] = q[hi] - q[lo] - half[lo] - half[hi]
        dv[lo] = v[lo] - v[hi]
        # red lights: the next stop line of the car's family is a standing obstacle
        fam = H[ii["fam"]]
        n_stop = len(self.stop_key)
        if n_stop:
            front = q + half - 0.5
            js = np.minimum(np.searchsorted(self.stop_key, fam * _FAM_BIG + front), n_stop - 1)
            has = (self.stop_fam[js] == fam) & (self.stop_q[js] >= front)
            if has.any():
                dist = self.stop_q[js] - q - half
                stoppable = v * v < 10.0 * np.maximum(dist, 0.0) + 1.0
                use = has & stoppable & (dist < gap) & self._red(js, tsec)
                gap = np.where(use, dist, gap)
                dv = np.where(use, v, dv)
        # pull-up stops: an obstacle at stop_q until stop_dur seconds after arriving there
        sq, rel = G[fi["stop_q"]], G[fi["stop_rel"]]
        pending = sq < _INF
        if pending.any():
            dist = sq - q - half
            arrived = pending & (rel == _INF) & (dist < 4.0) & (v < 0.3)
            rel = np.where(arrived, tsec + G[fi["stop_dur"]], rel)
            done = rel <= tsec
            sq = np.where(done, _INF, sq)
            rel = np.where(done, _INF, rel)
            G[fi["stop_q"]], G[fi["stop_rel"]] = sq, rel
            use = (sq < _INF) & (dist < gap)
            gap = np.where(use, np.maximum(dist, 0.0), gap)
            dv = np.where(use, v, dv)
        # desired speed: own, curve limit of the path, approach to a turn
        si = np.minimum(np.maximum(s * (1.0 / _ROAD_DS), 0.0), self.r_n[seq] - 1).astype(np.int64)
        si += self.r_start[seq]
        vlim = np.where(dirn > 0, self.rvf[si], self.rvr[si])
        any_path = not road_m.all()
        if any_path:
            p = np.maximum(H[ii["path"]], 0)
            vlim = np.where(road_m, vlim, self.paths.at(p, sig)[3])
        v0e = np.minimum(G[fi["v0"]], vlim)
        to_cap = G[fi["cap_q"]] - q
        capped = (to_cap > 0) & (to_cap < 200.0)
        if capped.any():
            vcap = np.sqrt(np.minimum(G[fi["cap_v"]], 50.0) ** 2 + 3.0 * np.maximum(to_cap, 0.0))
            v0e = np.where(capped, np.minimum(v0e, vcap), v0e)
        v0e = np.maximum(v0e, 0.5)
        # IDM
        amax, b = G[fi["amax"]], G[fi["b"]]
        s_star = G[fi["s0"]] + np.maximum(0.0, v * G[fi["th"]] + v * dv / (2.0 * np.sqrt(amax * b)))
        acc = amax * (1.0 - (v / v0e) ** 4 - (s_star / np.maximum(gap, 0.1)) ** 2)
        acc = np.minimum(np.maximum(acc, -9.0), amax)
        v_new = np.maximum(v + acc * DT, 0.0)
        dq = 0.5 * (v + v_new) * DT
        G[fi["v"]] = v_new
        self.ego_acc[live, t] = acc[ego_pos]
        # lane changes progress with distance travelled
        in_lc = H[ii["in_lc"]] == 1
        slope = np.zeros(len(ids))
        if in_lc.any():
            lc_len = np.where(in_lc, G[fi["lc_len"]], 1.0)
            lc_p = np.minimum(G[fi["lc_p"]] + dq / lc_len, 1.0)
            dd = G[fi["d_to"]] - G[fi["d_from"]]
            d_new = G[fi["d_from"]] + dd * 0.5 * (1.0 - np.cos(np.pi * lc_p))
            slope = np.where(in_lc, dd * 0.5 * np.pi * np.sin(np.pi * lc_p) / lc_len, 0.0)
            G[fi["lc_p"]] = np.where(in_lc, lc_p, G[fi["lc_p"]])
            G[fi["d"]] = np.where(in_lc, d_new, G[fi["d"]])
            H[ii["in_lc"]] = np.where(in_lc & (lc_p >= 1.0), 0, H[ii["in_lc"]])
        s_new = np.where(road_m, s + dirn * dq, s)
        sig_new = np.where(road_m, sig, sig + dq)
        G[fi["s"]], G[fi["sig"]] = s_new, sig_new
        F[:, ids], I[:, ids] = G, H
        # switches (turns off / onto the road)
        q_new = np.where(road_m, dirn * s_new, sig_new)
        sw = q_new >= G[fi["switch_q"]]
        if sw.any():
            for j in ids[sw]:
                self.scenes[int(I[ii["seq"], j])].switch(int(j))
            G, H = F[:, ids], I[:, ids]
            road_m = H[ii["mode"]] == 0
            s_new, sig_new, dirn = G[fi["s"]], G[fi["sig"]], G[fi["dirn"]]
            q_new = np.where(road_m, dirn * s_new, sig_new)
            any_path = not road_m.all()
        # world poses
        d = G[fi["d"]]
        rx, ry, rpsi = self.road_at(s_new, seq)
        x = rx - d * np.sin(rpsi)
        y = ry + d * np.cos(rpsi)
        psi = rpsi + np.where(dirn > 0, 0.0, np.pi) + dirn * np.arctan(slope)
        if any_path:
            p = np.maximum(H[ii["path"]], 0)
            px, py, ppsi, _ = self.paths.at(p, sig_new)
            x = np.where(road_m, x, px)
            y = np.where(road_m, y, py)
            psi = np.where(road_m, psi, ppsi)
        self.ego_pose[live, t] = np.stack([x[ego_pos], y[ego_pos], psi[ego_pos], v_new[ego_pos]], 1)
        self.ego_s[live, t] = s_new[ego_pos]
        warm = self.scenes[0].cfg.warmup_frames
        if t >= warm:
            self.rec.t.append(np.full(len(ids), t - warm, dtype=np.int64))
            self.rec.car.append(ids)
            self.rec.x.append(x)
            self.rec.y.append(y)
            self.rec.psi.append(psi)
            self.rec.v.append(v_new)
            self.rec.lc.append(in_lc.astype(np.float64))
        # despawn: out of the bubble around the own ego, or at the end of a path
        s_e = s_new[ego_of]
        out = road_m & ((s_new < s_e - 140.0) | (s_new > s_e + 290.0) | (s_new < 1.0))
        out |= road_m & (s_new > (self.r_n[seq] - 2) * _ROAD_DS)
        if any_path:
            plen = (self.paths.count_arr[p] - 1) * _PATH_DS
            far = (x - x[ego_of]) ** 2 + (y - y[ego_of]) ** 2 > 350.0**2
            out |= ~road_m & ((sig_new > plen - 0.5) | far)
        out[ego_pos] = False
        if out.any():
            I[ii["active"], ids[out]] = 0
            keep = ~out
            self._cur = (ids[keep], q_new[keep], H[ii["lane"]][keep], v_new[keep])
        else:
            self._cur = (ids, q_new, H[ii["lane"]], v_new)

    def spawn(self, t: int) -> None:
        """Spawn a vehicle at every entry whose lane has more room than its next headway."""
        ids, q, lane, v = self._cur
        live = t < self.n_total[self.e_seq]
        s_e = self.ego_s[self.e_seq, t]
        edge_s = np.where(self.e_edge == 1, s_e - 120.0, s_e + 260.0)
        road_ok = (edge_s > 5.0) & (edge_s < self.e_rlen - 5.0)
        cross_ok = np.abs(self.e_inter_s - s_e) <= 250.0
        live &= np.where(self.e_edge > 0, road_ok, cross_ok)
        q_entry = np.where(self.e_edge > 0, self.e_dirn * edge_s, 0.0)
        en = np.flatnonzero(live)
        if len(en) == 0 or len(ids) == 0:
            return
        keys = lane * _FAM_BIG + q
        order = np.argsort(keys)
        keys, lanes_sorted, vs = keys[order], lane[order], v[order]
        e_lane = self.e_lane[en]
        e_key = e_lane * _FAM_BIG + q_entry[en]
        pos = np.searchsorted(keys, e_key)
        nxt = np.minimum(pos, len(keys) - 1)
        prv = np.maximum(pos - 1, 0)
        has_next = (pos < len(keys)) & (lanes_sorted[nxt] == e_lane)
        has_prev = (pos > 0) & (lanes_sorted[prv] == e_lane)
        room = np.where(
            self.e_side[en] > 0,
            np.where(has_next, keys[nxt] - e_key, _INF),
            np.where(has_prev, e_key - keys[prv], _INF),
        )
        v_lead = np.where((self.e_side[en] > 0) & has_next, vs[nxt], _INF)
        gaps = np.array([self.entries[n].next_gap for n in en])
        for m in np.flatnonzero(room >= gaps):
            e = self.entries[en[m]]
            sc = self.scenes[e.seq]
            if e.road_edge:
                v_e = float(self.ego_pose[e.seq, t, 3])
                v0 = sc.draw_v0()
                e.next_gap = sc.headway()
                if e.road_edge == "rear" and v0 < v_e + 1.0:
                    continue  # would only fall further behind
                if e.road_edge == "front" and e.dirn > 0 and v0 > v_e + 1.0 and sc.rng.random() < 0.7:
                    continue  # would drive away out of sight
                sc.spawn_road(e, float(q_entry[en[m]]) * e.dirn, v0, float(v_lead[m]))
            else:
                sc.spawn_cross(e, float(v_lead[m]))
                e.next_gap = sc.headway(True)

    def lane_changes(self) -> None:
        """Start lane changes (multi-lane roads) where the target lane has room."""
        ids, q, lane, v = self._cur
        f, i = self.cars.f, self.cars.i
        ok = (i["mode"][ids] == 0) & (i["in_lc"][ids] == 0) & (i["turn_c"][ids] == 0) & (v > 3.0)
        cand_all = ids[ok]
        seq_all = i["seq"][cand_all]
        for sc in self.scenes:
            if len(sc.same) < 2:
                continue
            cand = cand_all[seq_all == sc.idx]
            if len(cand) == 0:
                continue
            rng = sc.rng
            cand = cand[rng.random(len(cand)) < np.where(cand == sc.ego, 0.01, 0.04)]
            for j in cand:
                key = int(i["lane"][j])
                dirn = sc.lane_dir[key]
                lanes = sc.same if dirn > 0 else sc.onc
                tgt = lanes.index(sc.lane_d[key]) + int(rng.choice([-1, 1]))
                if tgt < 0 or tgt >= len(lanes):
                    continue
                new_key = sc.lane_base + tgt + (0 if dirn > 0 else 10)
                qj = dirn * f["s"][j]
                if np.any((lane == new_key) & (np.abs(q - qj) < max(15.0, 1.5 * f["v"][j]))):
                    continue
                i["lane"][j] = new_key
                i["in_lc"][j] = 1
                f["lc_p"][j] = 0.0
                f["lc_len"][j] = rng.uniform(30.0, 60.0)
                f["d_from"][j] = f["d"][j]
                f["d_to"][j] = lanes[tgt]

    def run(self) -> None:
        """Initial traffic, then every frame: step, spawn (every 3rd), lane changes (every 10th)."""
        for sc in self.scenes:
            sc.initial_traffic()
        for t in range(int(self.n_total.max())):
            self.step(t)
            if t % 3 == 0:
                self.spawn(t)
            if t % 10 == 5:
                self.lane_changes()


# ------------------------------------------------------------------------------------------
# observing the scene with the camera


def _parked_cars(scene: _Scene) -> dict[str, FloatArray]:
    """Static cars along the kerbs: world pose and box, sorted by road s."""
    rng, road, lay = scene.rng, scene.road, scene.lay
    occ = np.clip(lay.parked_occupancy * scene.cfg.parked_density, 0.0, 1.0)
    out: dict[str, list[FloatArray]] = {
        k: [] for k in ("s", "x", "y", "psi", "h", "w", "l", "other", "range")
    }
    for side_d in lay.parking:
        n = int(road.length / 5.0) + 10
        length = np.clip(rng.normal(3.88, 0.43, n), 3.0, 5.2)
        other = rng.random(n) < scene.cfg.other_vehicle_share
        length = np.where(other, rng.uniform(5.0, 7.5, n), length)
        gaps = length + 0.6 + rng.exponential(1.5, n)
        s = 2.0 + np.cumsum(gaps)
        keep = s < road.length - 2.0
        block = (s // 40.0).astype(np.int64)
        block_occ = rng.random(block.max() + 1 if len(block) else 1) < occ
        keep &= block_occ[block]
        if len(road.inter_s):
            keep &= np.min(np.abs(s[:, None] - road.inter_s[None, :]), axis=1) > 22.0
        m = int(keep.sum())
        s, length, other = s[keep], length[keep], other[keep]
        rx, ry, rpsi, _ = road.at(s)
        d = side_d + rng.normal(0.0, 0.12, m)
        h = np.where(other, rng.uniform(1.9, 2.8, m), np.clip(rng.normal(1.53, 0.14, m), 1.25, 2.0))
        w = np.where(other, rng.uniform(1.9, 2.3, m), np.clip(rng.normal(1.63, 0.10, m), 1.4, 1.95))
        facing = 0.0 if side_d < scene.d_axis else np.pi
        out["s"].append(s)
        out["x"].append(rx - d * np.sin(rpsi))
        out["y"].append(ry + d * np.cos(rpsi))
        out["psi"].append(rpsi + facing + rng.normal(0.0, 0.04, m))
        out["h"].append(h)
        out["w"].append(w)
        out["l"].append(length)
        out["other"].append(other.astype(np.float64))
        out["range"].append(scene.draw_range(m))
    res = {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}
    order = np.argsort(res["s"], kind="stable")
    return {k: v[order] for k, v in res.items()}


def _elevation(x: FloatArray, y: FloatArray, waves: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Ground height ``e = Σ A sin(kx x + ky y + φ)`` and its gradient at world points."""
    arg = waves[:, 1:2] * x[None] + waves[:, 2:3] * y[None] + waves[:, 3:4]
    amp = waves[:, 0:1]
    e = (amp * np.sin(arg)).sum(0)
    c = amp * np.cos(arg)
    return e, (c * waves[:, 1:2]).sum(0), (c * waves[:, 2:3]).sum(0)


def _make_scene(world: _World, idx: int, sequence: int, seed: int, cfg: SceneConfig) -> _Scene:
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), SEED_TAG, int(sequence)]))
    n_frames = round(float(np.exp(rng.uniform(np.log(cfg.min_frames), np.log(cfg.max_frames)))))
    if cfg.layout is not None:
        layout = LAYOUTS[cfg.layout][0]
    else:
        names = list(LAYOUTS)
        w = np.array([LAYOUTS[k][1] for k in names])
        layout = LAYOUTS[names[int(rng.choice(len(names), p=w / w.sum()))]][0]
    scene = _Scene(world, idx, rng, layout, n_frames, cfg)
    scene.sequence = sequence
    world.scenes.append(scene)
    return scene


def _observe(scene: _Scene, world: _World, rec: dict[str, npt.NDArray[Any]]) -> list[Track]:
    """Turn one scene's simulated vehicles into tracks as the ego camera sees them."""
    cfg, rng, sequence, n_frames = scene.cfg, scene.rng, scene.sequence, scene.n_frames
    parked = _parked_cars(scene)
    warm = cfg.warmup_frames
    ego = world.ego_pose[scene.idx, warm : scene.n_total]
    ego_acc = world.ego_acc[scene.idx, warm : scene.n_total]
    wob = scene.wobble[warm:]
    cars = world.cars
    # moving records (not the ego)
    keep = rec["car"] != scene.ego
    t, car = rec["t"][keep], rec["car"][keep]
    wx, wy, wpsi, speed, lc = (rec[k][keep] for k in ("x", "y", "psi", "v", "lc"))
    # ids local to the scene: rank of the slot among the scene's slots (creation order)
    own = np.flatnonzero(cars.i["seq"][: cars.n] == scene.idx)
    local_id = np.searchsorted(own, car)
    dims = np.stack([cars.f["h"][car], cars.f["w"][car], cars.f["l"][car]], 1)
    other = cars.i["is_other"][car] == 1
    rng_lim = cars.f["range"][car]
    kind = cars.i["kind"][car].astype(np.float64)
    # parked records: cars within the ego's neighbourhood each frame
    ps = parked["s"]
    ego_track_s = world.ego_s[scene.idx, warm : scene.n_total]
    lo = np.searchsorted(ps, ego_track_s - 25.0)
    hi = np.searchsorted(ps, ego_track_s + 110.0)
    cnt = hi - lo
    pt = np.repeat(np.arange(n_frames), cnt)
    ptr = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    pidx = np.repeat(lo, cnt) + (np.arange(cnt.sum()) - np.repeat(ptr, cnt))
    base_id = len(own)
    t = np.concatenate([t, pt])
    car = np.concatenate([local_id, base_id + pidx])
    wx = np.concatenate([wx, parked["x"][pidx]])
    wy = np.concatenate([wy, parked["y"][pidx]])
    wpsi = np.concatenate([wpsi, parked["psi"][pidx]])
    speed = np.concatenate([speed, np.zeros(len(pidx))])
    lc = np.concatenate([lc, np.zeros(len(pidx))])
    dims = np.concatenate([dims, np.stack([parked["h"], parked["w"], parked["l"]], 1)[pidx]])
    other = np.concatenate([other, parked["other"][pidx] > 0])
    rng_lim = np.concatenate([rng_lim, parked["range"][pidx]])
    kind = np.concatenate([kind, np.full(len(pidx), float(KIND_PARKED))])
    # camera frame
    cpsi = ego[t, 2] + wob[t]
    dx, dy = wx - ego[t, 0], wy - ego[t, 1]
    fwd = np.cos(cpsi) * dx + np.sin(cpsi) * dy
    left = -np.sin(cpsi) * dx + np.cos(cpsi) * dy
    waves = scene.waves
    e_car, _, _ = _elevation(wx, wy, waves)
    e_ego, gx, gy = _elevation(ego[:, 0], ego[:, 1], waves)
    g_f = np.cos(ego[:, 2]) * gx + np.sin(ego[:, 2]) * gy
    g_l = -np.sin(ego[:, 2]) * gx + np.cos(ego[:, 2]) * gy
    pitch = 0.0015 * ego_acc
    rel_h = e_car - e_ego[t] - g_f[t] * fwd - g_l[t] * left
    gt = np.empty((len(t), POSE_DIM))
    gt[:, 0] = -left
    gt[:, 2] = fwd
    gt[:, 1] = cfg.camera_height - rel_h + pitch[t] * fwd
    gt[:, YAW] = wrap_angle(-0.5 * np.pi - (wpsi - cpsi))
    # visibility
    near = (fwd > cfg.min_depth) & (fwd < 120.0)
    idx = np.flatnonzero(near)
    _, clipped, trunc = project_boxes(gt[idx], dims[idx])
    wv = clipped[:, 2] - clipped[:, 0]
    hv = clipped[:, 3] - clipped[:, 1]
    vis_local = (wv >= 2.0) & (hv >= 2.0) & (fwd[idx] < rng_lim[idx])
    # occluders: everything in the image (also beyond the labelling range, trucks, parked)
    occ_local = (wv >= 2.0) & (hv >= 2.0)
    oi = idx[occ_local]
    frac_all = occluded_fraction(t[oi], clipped[occ_local], np.hypot(gt[oi, 0], gt[oi, 2]))
    frac = np.zeros(len(idx))
    frac[occ_local] = frac_all
    sel = vis_local & ~other[idx]
    r = idx[sel]
    r_box, r_trunc, r_frac = clipped[sel], trunc[sel], frac[sel]
    level = occlusion_level(r_frac)
    # group into tracks
    order = np.lexsort((t[r], car[r]))
    r, r_box, r_trunc, r_frac, level = r[order], r_box[order], r_trunc[order], r_frac[order], level[order]
    # occluder events
    n_ev = rng.poisson(cfg.occluder_event_rate * len(r))
    ev_at = np.sort(rng.integers(0, max(len(r), 1), n_ev))
    for a in ev_at:
        dur = int(rng.integers(3, 16))
        lvl = 2 if rng.random() < 0.7 else 3
        seg = slice(int(a), min(int(a) + dur, len(r)))
        same = car[r[seg]] == car[r[a]]
        level[seg] = np.where(same, np.maximum(level[seg], lvl), level[seg])
    ego_world = _ego_world_pose(ego, wob)
    tracks: list[Track] = []
    ids, starts = np.unique(car[r], return_index=True)
    ends = np.append(starts[1:], len(r))
    for cid, a, b in zip(ids, starts, ends, strict=True):
        rr = r[a:b]
        fr = t[rr]
        pieces = split_at_gaps(sequence, int(cid), fr, gt[rr], level[a:b], r_trunc[a:b], dims[rr], KITTI_FX)
        yaw_u = np.unwrap(wpsi[rr])
        for pc in pieces:
            o = int(np.searchsorted(fr, pc.frames[0]))
            sl = slice(o, o + len(pc))
            tf = pc.frames
            yr = np.gradient(yaw_u[sl], DT) if len(pc) > 1 else np.zeros(1)
            extra = {
                "kind": kind[rr[sl]],
                "speed": speed[rr[sl]],
                "yaw_rate": yr,
                "lane_change": lc[rr[sl]],
                "ego_speed": ego[tf, 3],
                "ego_pose": ego_world[tf],
                "bbox": r_box[a:b][sl],
                "occluded_fraction": r_frac[a:b][sl],
            }
            tracks.append(replace(pc, extra=extra))
    return tracks


def _ego_world_pose(ego: FloatArray, wobble: FloatArray) -> FloatArray:
    """Camera pose ``[x, z, rotation_y]`` in the camera frame of frame 0 (KITTI-style world).

    A camera-frame point ``(x, z)`` maps to ``world = (xₑ, zₑ) + R(a) (x, z)`` with
    ``R(a) = [[cos a, sin a], [-sin a, cos a]]``; a yaw becomes ``ry + a``.
    """
    psi = ego[:, 2] + wobble
    dx, dy = ego[:, 0] - ego[0, 0], ego[:, 1] - ego[0, 1]
    f0 = np.cos(psi[0]) * dx + np.sin(psi[0]) * dy
    l0 = -np.sin(psi[0]) * dx + np.cos(psi[0]) * dy
    return np.stack([-l0, f0, wrap_angle(-(psi - psi[0]))], axis=1)


def synthetic_tracks(sequences: Sequence[int], seed: int, **kwargs: Any) -> list[Track]:
    """Ground-truth car tracks of the synthetic scenes ``sequences`` (see the module docstring).

    Args:
        sequences: scene indices (0–20 mirror KITTI's 21 sequences; any non-negative int works).
        seed: master seed; scene ``k`` draws only from ``SeedSequence([seed, 5003, k])``.
        **kwargs: overrides of :class:`SceneConfig` fields (e.g. ``traffic_density=1.5``).

    Returns:
        Tracks ordered by sequence (as given), then track id and first frame. Frames are
        consecutive within a track; ``Track.extra`` carries per-frame metadata (module docstring).
    """
    names = {f.name for f in fields(SceneConfig)}
    unknown = set(kwargs) - names
    if unknown:
        raise TypeError(f"unknown scene options {sorted(unknown)}; valid: {sorted(names)}")
    cfg = SceneConfig(**kwargs)
    if cfg.layout is not None and cfg.layout not in LAYOUTS:
        raise ValueError(f"unknown layout {cfg.layout!r}; valid: {', '.join(LAYOUTS)}")
    seqs = [int(k) for k in sequences]
    if not seqs:
        return []
    world = _World(len(seqs))
    for n, k in enumerate(seqs):
        _make_scene(world, n, k, int(seed), cfg)
    world.finalize()
    world.run()
    r = world.rec
    if r.t:
        rec = {k: np.concatenate(getattr(r, k)) for k in ("t", "car", "x", "y", "psi", "v", "lc")}
    else:
        rec = {k: np.zeros(0) for k in ("x", "y", "psi", "v", "lc")}
        rec["t"] = rec["car"] = np.zeros(0, dtype=np.int64)
    owner = world.cars.i["seq"][rec["car"]]
    order = np.argsort(owner, kind="stable")
    bounds = np.searchsorted(owner[order], np.arange(len(seqs) + 1))
    out: list[Track] = []
    for sc in world.scenes:
        sel = order[bounds[sc.idx] : bounds[sc.idx + 1]]
        out.extend(_observe(sc, world, {k: a[sel] for k, a in rec.items()}))
    return out


def scene_stats(tracks: Sequence[Track]) -> dict[str, float]:
    """Summary statistics of a list of tracks (depth, track length, occlusion, truncation).

    Keys: ``tracks``, ``boxes``, ``depth_median``/``p90``/``max``, ``length_mean``/``median``/
    ``p10``/``p90``, ``occlusion_0`` … ``occlusion_3`` (fractions of boxes), ``truncated`` (share
    of boxes with truncation > 0) and ``kind_<name>`` (share of tracks of each kind, when known).
    """
    if not tracks:
        return {"tracks": 0.0, "boxes": 0.0}
    z = np.concatenate([tr.gt[:, Z] for tr in tracks])
    lengths = np.array([len(tr) for tr in tracks], dtype=np.float64)
    occ = np.concatenate([tr.occlusion for tr in tracks])
    trunc = np.concatenate([tr.truncation for tr in tracks])
    out = {
        "tracks": float(len(tracks)),
        "boxes": float(len(z)),
        "depth_median": float(np.median(z)),
        "depth_p90": float(np.percentile(z, 90)),
        "depth_max": float(z.max()),
        "length_mean": float(lengths.mean()),
        "length_median": float(np.median(lengths)),
        "length_p10": float(np.percentile(lengths, 10)),
        "length_p90": float(np.percentile(lengths, 90)),
        "truncated": float(np.mean(trunc > 0)),
    }
    for lvl in range(4):
        out[f"occlusion_{lvl}"] = float(np.mean(occ == lvl))
    if all("kind" in tr.extra for tr in tracks):
        kinds = np.array([tr.extra["kind"][0] for tr in tracks])
        for code, name in KIND_NAMES.items():
            out[f"kind_{name}"] = float(np.mean(kinds == code))
    return out


__all__ = [
    "KIND_CROSSING",
    "KIND_NAMES",
    "KIND_ONCOMING",
    "KIND_PARKED",
    "KIND_SAME",
    "KIND_TURNING",
    "LAYOUTS",
    "SEED_TAG",
    "Layout",
    "SceneConfig",
    "occluded_fraction",
    "occlusion_level",
    "project_boxes",
    "scene_stats",
    "synthetic_tracks",
]
