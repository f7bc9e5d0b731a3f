"""State of the traffic simulation: vehicle slots, the path bank, entries, stop lines, the record.

All scenes of one call share these banks (see :mod:`kalpose_env.scenes.traffic`), so one numpy
operation reaches every vehicle of every scene. Keys that scenes register (lanes, stop-line
families, paths, intersections) are unique per scene, so scenes never interact.

A vehicle is a slot of :class:`Cars`, a struct of arrays. Its position along its lane is
``q = dirn · s`` on the road (``s`` road arc length, ``dirn`` = ±1) or ``q = σ`` on a path (arc
length along a cross street or turn of the :class:`Paths` bank). Float fields (:data:`FLOAT_FIELDS`):

* box ``h, w, l`` (m); labelling ``range`` (m); IDM parameters ``v0`` (desired speed), ``th`` (time
  headway T), ``s0`` (jam gap), ``amax`` (a), ``b`` (comfortable braking); speed ``v``;
* on the road ``s, dirn`` and lane offset ``d``; a lane change goes from ``d_from`` to ``d_to``
  with progress ``lc_p`` over ``lc_len`` m; on a path ``sig`` (σ);
* a pull-up stop at ``stop_q`` for ``stop_dur`` s, released at time ``stop_rel``; a speed cap
  ``cap_v`` towards ``cap_q`` (a turn ahead); ``switch_q``: where it leaves the road for a turn
  path or a turn path for the road (``INF``: never).

Integer fields (:data:`INT_FIELDS`): ``kind`` (:data:`~kalpose_env.scenes.config.KIND_NAMES`,
-1 for the ego), ``mode`` (0 road, 1 path), ``lane`` (key of the lane it follows), ``fam`` (its
stop-line family), ``path``, ``turn_k``/``turn_c`` (intersection and side of a planned turn),
``is_other`` (van, truck or the ego: makes no track), ``in_lc``, ``active``, ``seq`` (its scene).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from kalpose_env.scenes.road import PATH_DS, Road, speed_limit

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

INF: Final[float] = float("inf")
FAM_BIG: Final[float] = 1.0e6  # separates stop-line families (and lanes) in one sorted key

FLOAT_FIELDS: Final[tuple[str, ...]] = (
    "h", "w", "l", "v0", "th", "s0", "amax", "b", "range", "s", "dirn", "d", "d_from", "d_to",
    "lc_p", "lc_len", "sig", "v", "stop_q", "stop_dur", "stop_rel", "cap_q", "cap_v",
    "switch_q",
)  # fmt: skip
INT_FIELDS: Final[tuple[str, ...]] = (
    "kind", "mode", "lane", "fam", "path", "turn_k", "turn_c", "is_other", "in_lc", "active",
    "seq",
)  # fmt: skip


FLOAT_ROW: Final[dict[str, int]] = {k: n for n, k in enumerate(FLOAT_FIELDS)}
INT_ROW: Final[dict[str, int]] = {k: n for n, k in enumerate(INT_FIELDS)}


class Cars:
    """Struct-of-arrays of vehicle slots (grown on demand).

    ``F`` (float fields × slots) and ``I`` (int fields × slots) hold everything, so one step
    gathers all active cars with one fancy index; ``f`` and ``i`` are per-field row views.
    """

    def __init__(self, cap: int = 512) -> None:
        self.n = 0
        self._alloc(np.zeros((len(FLOAT_FIELDS), cap)), np.zeros((len(INT_FIELDS), cap), np.int64))

    def _alloc(self, F: FloatArray, I: IntArray) -> None:
        self.F, self.I = F, I
        self.f: dict[str, FloatArray] = {k: F[n] for k, n in FLOAT_ROW.items()}
        self.i: dict[str, IntArray] = {k: I[n] for k, n in INT_ROW.items()}

    def add(self, **attrs: float) -> int:
        if self.n == self.F.shape[1]:
            self._alloc(
                np.concatenate([self.F, np.zeros_like(self.F)], 1),
                np.concatenate([self.I, np.zeros_like(self.I)], 1),
            )
        j = self.n
        self.n += 1
        for k in ("stop_q", "stop_rel", "cap_q", "switch_q", "cap_v"):
            self.f[k][j] = INF
        self.i["path"][j] = -1
        self.i["active"][j] = 1
        for k, val in attrs.items():
            if k in self.f:
                self.f[k][j] = val
            else:
                self.i[k][j] = int(val)
        return j


class Paths:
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
        """Add a path sampled every ``PATH_DS`` m (``kappa`` per step); returns its id."""
        vlim = speed_limit(np.append(kappa, 0.0), PATH_DS, False)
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
        fi = np.minimum(np.maximum(sig * (1.0 / PATH_DS), 0.0), self.count_arr[p] - 1.000001)
        i0 = fi.astype(np.int64)
        a = fi - i0
        i = self.start_arr[p] + i0
        x = self.x[i] + a * (self.x[i + 1] - self.x[i])
        y = self.y[i] + a * (self.y[i + 1] - self.y[i])
        psi = self.psi[i] + a * (self.psi[i + 1] - self.psi[i])
        return x, y, psi, self.vlim[i]


@dataclass
class Entry:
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
class Record:
    """Per-frame states of moving vehicles (flat arrays, appended frame by frame)."""

    t: list[IntArray]
    car: list[IntArray]
    x: list[FloatArray]
    y: list[FloatArray]
    psi: list[FloatArray]
    v: list[FloatArray]
    lc: list[FloatArray]


class Banks:
    """What every scene of one call registers into: vehicle slots, paths, entries, intersections
    (light cycles) and stop lines. The traffic simulation (:class:`~kalpose_env.scenes.traffic.World`)
    is a ``Banks`` that also advances the vehicles."""

    def __init__(self, n_scenes: int) -> None:
        self.cars = Cars()
        self.paths = Paths()
        #: stop-line family of path ``p`` is ``fam_path0 + p`` (road families are 2 per scene)
        self.fam_path0 = 2 * n_scenes
        self.entries: list[Entry] = []
        self._stops: list[tuple[float, float, int, bool]] = []
        self._roads: list[Road] = []
        self._inter: list[FloatArray] = []
        self.n_inter = 0

    def add_intersections(self, road: Road) -> int:
        """Register a scene's road and its intersections; returns the index of its first intersection."""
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
        """A stop line of family ``fam`` at lane position ``q``, governed by intersection ``inter``
        (``cross``: it shows the cross-street phase)."""
        self._stops.append((float(fam), q, inter, cross))
