"""Uncertainty of a scored table: a bootstrap over tracks, and paired differences to a reference.

The windows of a split are cut with stride 1 from a few hundred tracks, so neighbouring windows
share almost all their frames and their errors are far from independent: a bootstrap over windows
(or frames) would understate the spread many times over. The unit that *is* independent is the
track (each has its own car, its own scene geometry and, for the simulated detector, its own
noise draws), so the resampling unit here is the track, identified by ``(sequence, track)``.

Statistic. Every mean metric of :mod:`kalpose_env.metrics` (ARED, Acc(δ)) is a mean over the
scored frames ``f`` of a per-frame value ``v_f`` (relative translation error, ``d_f < δ``). With
``S_c = Σ_{f ∈ c} v_f`` and ``N_c = #{f ∈ c}`` per track ``c``, a resample that draws track ``c``
``w_c`` times (``w ~ Multinomial(C, 1/C)``, ``C`` tracks) has the value

    m(w) = Σ_c w_c S_c / Σ_c w_c N_c,

and ``w = 1`` gives the table's own number. For an agent with several training seeds ``s`` and
several detector-noise draws ``k`` of the split (the same tracks measured afresh) the value is the
average ``m(w) = mean_{k,s} m_{k,s}(w)`` with one ``w`` for all of them: the tracks are resampled,
the seeds and draws are averaged inside each resample.

Interval: the 2.5 and 97.5 % percentiles of ``m(w_b)`` over ``B`` resamples (the percentile
bootstrap). Paired difference to a reference agent: ``m_agent(w_b) − m_ref(w_b)`` with the same
``w_b``, so the track-to-track variation both agents share cancels; its percentile interval is the
one to read when asking whether an agent beats the reference. Deterministic: the resamples are
drawn by ``numpy.random.default_rng(seed)``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from kalpose_env.metrics import protocol_mask, relative_translation_error, yaw_error

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: The mean metrics that get an interval (key, per-frame value), in the order of the tables.
INTERVAL_KEYS: Final[tuple[str, ...]] = ("ared_pct", "acc_pi6_pct", "acc_pi18_pct")
#: Resamples per interval by default, and the default seed of the resamples.
N_BOOT: Final[int] = 1000
BOOT_SEED: Final[int] = 0
LEVEL: Final[float] = 0.95


@dataclass(frozen=True)
class Interval:
    """A point estimate and its two-sided percentile interval ``[low, high]``."""

    estimate: float
    low: float
    high: float

    def as_list(self) -> list[float]:
        """``[estimate, low, high]`` (the JSON form)."""
        return [self.estimate, self.low, self.high]


def cluster_index(sequence: npt.ArrayLike, track: npt.ArrayLike) -> tuple[IntArray, list[tuple[int, int]]]:
    """The track of every window as an index ``0 … C-1`` into the sorted distinct
    ``(sequence, track)`` pairs, and those pairs (the bootstrap's units)."""
    seq = np.asarray(sequence, dtype=np.int64).reshape(-1)
    trk = np.asarray(track, dtype=np.int64).reshape(-1)
    if seq.shape != trk.shape:
        raise ValueError(f"sequence and track must have the same length, got {seq.shape} and {trk.shape}")
    pairs, inverse = np.unique(np.stack([seq, trk], axis=1), axis=0, return_inverse=True)
    return inverse.reshape(-1).astype(np.int64), [(int(a), int(b)) for a, b in pairs]


def resample_weights(n_clusters: int, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> FloatArray:
    """``(n_boot, n_clusters)`` counts: row ``b`` says how often resample ``b`` draws each track
    (``Multinomial(C, 1/C)``: ``C`` tracks drawn with replacement). Deterministic by ``seed``."""
    if n_clusters < 1:
        raise ValueError(f"the bootstrap needs at least one track, got n_clusters={n_clusters}")
    if n_boot < 1:
        raise ValueError(f"n_boot must be positive, got {n_boot}")
    rng = np.random.default_rng(seed)
    return rng.multinomial(n_clusters, np.full(n_clusters, 1.0 / n_clusters), size=n_boot).astype(np.float64)


def cluster_sums(
    values: npt.ArrayLike, mask: npt.ArrayLike, window_cluster: npt.ArrayLike, n_clusters: int
) -> tuple[FloatArray, FloatArray]:
    """``(S, N)``: per track, the sum of the per-frame ``values`` over the frames ``mask`` selects,
    and their count. ``values`` and ``mask`` are (N, T); ``window_cluster`` (N,) each window's track."""
    v = np.asarray(values, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    cl = np.asarray(window_cluster, dtype=np.int64)
    if v.shape != m.shape or v.shape[:1] != cl.shape:
        raise ValueError(f"values {v.shape}, mask {m.shape} and window_cluster {cl.shape} do not match")
    per_window_sum = np.where(m, v, 0.0).sum(axis=tuple(range(1, v.ndim)))
    per_window_n = m.sum(axis=tuple(range(1, m.ndim))).astype(np.float64)
    return (
        np.bincount(cl, per_window_sum, minlength=n_clusters).astype(np.float64),
        np.bincount(cl, per_window_n, minlength=n_clusters).astype(np.float64),
    )


def ratio_replicates(sums: FloatArray, counts: FloatArray, weights: FloatArray) -> FloatArray:
    """``m(w_b) = (w_b · S) / (w_b · N)`` for every row ``w_b`` of ``weights`` (NaN where a resample
    holds no scored frame)."""
    num = weights @ sums
    den = weights @ counts
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def percentile_interval(estimate: float, replicates: FloatArray, level: float = LEVEL) -> Interval:
    """The percentile bootstrap interval of ``replicates`` around ``estimate`` (NaN replicates,
    resamples without a scored frame, are dropped)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    r = np.asarray(replicates, dtype=np.float64)
    r = r[np.isfinite(r)]
    if not len(r):
        return Interval(float(estimate), float("nan"), float("nan"))
    lo, hi = np.quantile(r, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return Interval(float(estimate), float(lo), float(hi))


def frame_values(est: npt.ArrayLike, gt: npt.ArrayLike) -> dict[str, FloatArray]:
    """The per-frame values whose frame means are :data:`INTERVAL_KEYS` (percent)."""
    rel = relative_translation_error(np.asarray(est), np.asarray(gt))
    d = yaw_error(np.asarray(est), np.asarray(gt))
    return {
        "ared_pct": np.asarray(100.0 * rel, dtype=np.float64),
        "acc_pi6_pct": np.asarray(100.0 * (d < np.pi / 6), dtype=np.float64),
        "acc_pi18_pct": np.asarray(100.0 * (d < np.pi / 18), dtype=np.float64),
    }


@dataclass(frozen=True)
class Draw:
    """One scored draw of a split: its windows' ground truth, detection mask and track of every window,
    and every agent's estimates on it (one array per training seed)."""

    gt: FloatArray
    detected: npt.NDArray[np.bool_]
    sequence: IntArray
    track: IntArray
    estimates: Mapping[str, Sequence[FloatArray]]


def agent_replicates(
    draws: Sequence[Draw],
    agent: str,
    protocol: str,
    keys: Sequence[str],
    clusters: Mapping[tuple[int, int], int],
    weights: FloatArray,
) -> dict[str, tuple[float, FloatArray]]:
    """Per key: the agent's value (mean over draws and seeds, ``w = 1``) and its ``B`` replicates."""
    n_clusters = weights.shape[1]
    ones = np.ones((1, n_clusters))
    point: dict[str, list[float]] = {k: [] for k in keys}
    reps: dict[str, list[FloatArray]] = {k: [] for k in keys}
    for d in draws:
        cl = np.array([clusters[(int(s), int(t))] for s, t in zip(d.sequence, d.track, strict=True)])
        mask = protocol_mask(d.detected, protocol)
        for est in d.estimates[agent]:
            vals = frame_values(est, d.gt)
            for k in keys:
                s, n = cluster_sums(vals[k], mask, cl, n_clusters)
                point[k].append(float(ratio_replicates(s, n, ones)[0]))
                reps[k].append(ratio_replicates(s, n, weights))
    return {k: (float(np.mean(point[k])), np.mean(np.stack(reps[k]), axis=0)) for k in keys}


def bootstrap_table(
    draws: Sequence[Draw],
    protocol: str,
    reference: str | None = "raw",
    keys: Sequence[str] = INTERVAL_KEYS,
    n_boot: int = N_BOOT,
    seed: int = BOOT_SEED,
    level: float = LEVEL,
) -> dict[str, Any]:
    """Intervals of every agent of ``draws`` (the agents of the first draw, in order).

    Returns ``{"n_tracks", "n_boot", "seed", "level", "reference", "agents": {name: {key:
    [estimate, low, high], "delta_<key>": [agent − reference, low, high]}}}``; the ``delta_`` entries
    only when ``reference`` is among the agents (None: no reference).
    """
    if not draws:
        raise ValueError("bootstrap_table needs at least one draw")
    pairs = sorted({(int(s), int(t)) for d in draws for s, t in zip(d.sequence, d.track, strict=True)})
    clusters = {p: i for i, p in enumerate(pairs)}
    weights = resample_weights(len(pairs), n_boot, seed)
    names = list(draws[0].estimates)
    for d in draws[1:]:
        if list(d.estimates) != names:
            raise ValueError("every draw must hold the same agents in the same order")
    reps = {a: agent_replicates(draws, a, protocol, keys, clusters, weights) for a in names}
    ref = reps.get(reference) if reference is not None else None
    agents: dict[str, Any] = {}
    for a in names:
        row: dict[str, Any] = {}
        for k in keys:
            est, r = reps[a][k]
            row[k] = percentile_interval(est, r, level).as_list()
            if ref is not None:
                rest, rr = ref[k]
                row["delta_" + k] = percentile_interval(est - rest, r - rr, level).as_list()
        agents[a] = row
    return {
        "n_tracks": len(pairs),
        "n_boot": int(n_boot),
        "seed": int(seed),
        "level": float(level),
        "reference": reference if ref is not None else None,
        "agents": agents,
    }


def excludes_zero(cell: Sequence[float]) -> bool:
    """True when an interval ``[estimate, low, high]`` lies wholly on one side of 0."""
    _, lo, hi = cell
    return bool(np.isfinite(lo) and np.isfinite(hi) and (lo > 0 or hi < 0))
