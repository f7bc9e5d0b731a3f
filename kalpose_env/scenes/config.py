"""Knobs of the synthetic scenes: :class:`SceneConfig`, the street :data:`LAYOUTS`, the vehicle kinds.

Everything a caller may change about the simulator is a field of :class:`SceneConfig`
(``synthetic_tracks(..., **kwargs)`` overrides any of them). A :class:`Layout` is the cross-section
and traffic of one kind of street; each sequence draws one from :data:`LAYOUTS` by its weight
(KITTI is mostly city and residential streets). :data:`KIND_NAMES` names the codes of
``Track.extra["kind"]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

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
