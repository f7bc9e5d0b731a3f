"""The road of a synthetic scene: its centre line, intersections with their lights, and the ground.

*Centre line.* A planar curve built from a curvature profile ``κ(s)`` over arc length ``s``::

    ψ(s) = ψ₀ + ∫ κ ds,     X(s) = ∫ cos ψ ds,     Y(s) = ∫ sin ψ ds

(:func:`integrate_path`, midpoint rule, sampled every :data:`ROAD_DS` m). ``κ`` is a sum of slow
sinusoids (radius of curvature ~ 0.5–2 km), straightened near intersections, and, at
intersections where the ego turns, a 90° arc of radius 12–20 m. Lanes are offsets ``d`` along the
left normal ``n = (-sin ψ, cos ψ)``: ``p = C(s) + d n(s)``. Same-direction lanes, oncoming lanes
and parking strips depend on the street :class:`~kalpose_env.scenes.config.Layout`. Every curve
carries a speed limit (:func:`speed_limit`: lateral acceleration ≤ 2.5 m/s², anticipated with
2 m/s² braking) in both directions of travel.

*Intersections.* Every 80–400 m (not on country roads). Signalised ones run a light cycle
(period 50–90 s, green share 45–65 %, random offset); the road's stop lines are
:data:`STOP_BACK` m before the centre, the cross street's lanes at ``s ± CROSS_HALF`` reach
:data:`CROSS_REACH` m to each side. (The phases themselves are evaluated by the traffic
simulation, which also gives the cross street green while the road is red, with 2 s all-red.)

*Ground.* A gentle elevation field ``e = Σ A sin(kx x + ky y + φ)`` (:func:`elevation`, three waves
of 300–900 m and 0.1–0.4 m amplitude: grades ≲ 1 %), so a car's bottom is at ``y ≈ 1.65 m`` give
or take a few centimetres to decimetres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from kalpose_env.scenes.config import Layout, SceneConfig

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

ROAD_DS: Final[float] = 0.5  # road sampling step (m)
PATH_DS: Final[float] = 0.25  # sampling step of cross-street / turn paths (m)
CROSS_HALF: Final[float] = 1.7  # cross-street lanes at s_k ± this (m)
STOP_BACK: Final[float] = 12.0  # road stop line this far before the intersection centre (m)
CROSS_REACH: Final[float] = 110.0  # cross streets reach this far from the road (m)


def integrate_path(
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


def speed_limit(kappa: FloatArray, ds: float, reverse: bool, a_lat: float = 2.5) -> FloatArray:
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


@dataclass
class Road:
    """A scene's road sampled every :data:`ROAD_DS` m: centre line, curvature, speed limits of both
    directions, and its intersections (centre ``s``, whether the road turns there, lights)."""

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
        fi = np.minimum(np.maximum(s * (1.0 / ROAD_DS), 0.0), len(self.x) - 1.000001)
        i = fi.astype(np.int64)
        a = fi - i
        x = self.x[i] + a * (self.x[i + 1] - self.x[i])
        y = self.y[i] + a * (self.y[i + 1] - self.y[i])
        psi = self.psi[i] + a * (self.psi[i + 1] - self.psi[i])
        return x, y, psi, self.kappa[np.minimum(i, len(self.kappa) - 1)]


def build_road(
    rng: np.random.Generator, layout: Layout, length: float, s_ego: float, cfg: SceneConfig
) -> Road:
    """Draw a road of ``length`` m for ``layout``: intersections spaced by the layout's range
    (the first one near the ego's start ``s_ego``), turns, gentle curvature, light cycles."""
    n = int(np.ceil(length / ROAD_DS)) + 1
    s = np.arange(n) * ROAD_DS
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
    x, y, psi = integrate_path(0.0, 0.0, rng.uniform(-np.pi, np.pi), kappa[:-1], ROAD_DS)
    signal = rng.random(k) < layout.signal_prob
    cycle = rng.uniform(50.0, 90.0, k)
    return Road(
        x=x,
        y=y,
        psi=psi,
        kappa=kappa,
        vlim_fwd=speed_limit(kappa, ROAD_DS, reverse=False),
        vlim_rev=speed_limit(kappa, ROAD_DS, reverse=True),
        inter_s=inter_s,
        inter_turn=inter_turn,
        signal=signal,
        cycle=cycle,
        green=rng.uniform(0.45, 0.65, k),
        offset=rng.uniform(0.0, 1.0, k) * cycle,
        length=float(s[-1]),
    )


def elevation(x: FloatArray, y: FloatArray, waves: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Ground height ``e = Σ A sin(kx x + ky y + φ)`` and its gradient at world points."""
    arg = waves[:, 1:2] * x[None] + waves[:, 2:3] * y[None] + waves[:, 3:4]
    amp = waves[:, 0:1]
    e = (amp * np.sin(arg)).sum(0)
    c = amp * np.cos(arg)
    return e, (c * waves[:, 1:2]).sum(0), (c * waves[:, 2:3]).sum(0)
