"""The robust smoother's model fitted on training windows (:mod:`agents.kalman.robust_model` holds
the model and its estimates; its names are re-exported here).

:func:`fit_robust` fits everything on training windows (the scenario's ``subtrain``) from their
ground truth: per depth bin (``DEPTH_EDGES``) the median relative depth error (the bias) and the
robust (1.4826·MAD) std of each axis's error; with ``tail_em`` the tail chain ``(π, S, λ)`` and ρ
per axis by maximum likelihood of the normalised errors under the chain with AR(1) errors
(:func:`~agents.kalman.tail_hmm.fit_tail_chain`), else the lag-1 correlation ρ of "core" pairs
and a two-scale EM on the pooled x, y, z errors (both biased low: the cut-off drops the large,
correlated pairs); the motion prior's initial velocity / acceleration spread from the
ground-truth trajectories; then per axis, by the smoother's own error on the training windows
(:func:`axis_scores`): the process noise q (a grid of factors 2 apart), the white share of the
error variance (:data:`_WHITE_GRID`), q once more (factors √2 apart) and the prior mixture's
spread (:data:`_SPREAD_GRID`). With ``T_world_cam`` the motion prior is fitted for smoothing in the
world frame.
"""

from __future__ import annotations

import logging
import time
from dataclasses import replace
from typing import Final

import numpy as np
import numpy.typing as npt

from agents.inputs import check_windows
from agents.kalman.models import KFNoise
from agents.kalman.robust import TailModel
from agents.kalman.robust_model import (
    EM_ITERS,
    MOTIONS,
    KnownErrors,
    RobustModel,
    RobustSwitches,
    WorldMap,
    estimate_robust,
)
from agents.kalman.tail_hmm import fit_tail_chain
from kalpose_env.geometry import DT, POSE_DIM, YAW, Z, wrap_angle

__all__ = [
    "EM_ITERS",
    "MOTIONS",
    "KnownErrors",
    "RobustModel",
    "RobustSwitches",
    "WorldMap",
    "axis_scores",
    "error_profiles",
    "estimate_robust",
    "fit_robust",
    "fit_tail",
    "lag1_rho",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
LOG = logging.getLogger(__name__)
#: Depth bin edges (m) of the fitted error profiles; values sit at the bin centres.
DEPTH_EDGES: Final[tuple[float, ...]] = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0, 200.0)
_Q_GRID: Final[FloatArray] = np.geomspace(1 / 4096, 4, 15)
#: Candidate white shares of the fit (per axis, by the smoother's own training error).
_WHITE_GRID: Final[tuple[float, ...]] = (0.05, 0.1, 0.2, 0.3, 0.5)
#: Candidate spreads of the mixture over motion-prior scales (1: no mixture).
_SPREAD_GRID: Final[tuple[float, ...]] = (1.0, 2.0, 4.0)


def _bins(depth: FloatArray) -> npt.NDArray[np.intp]:
    return np.clip(np.searchsorted(np.asarray(DEPTH_EDGES), depth, side="right") - 1, 0, len(DEPTH_EDGES) - 2)


def _mad(v: FloatArray) -> float:
    return float(1.4826 * np.median(np.abs(v - np.median(v)))) if len(v) else float("nan")


# --------------------------------------------------------------------------------------------
# fitting
# --------------------------------------------------------------------------------------------


def error_profiles(
    meas: FloatArray, detected: BoolArray, gt: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(centres (B,), sigma (4, B), bias (B,), normalised errors (N, T, 4))`` from GT (module doc)."""
    edges = np.asarray(DEPTH_EDGES)
    nb = len(edges) - 1
    d = gt[..., Z]
    e = meas - gt
    e[..., YAW] = wrap_angle(e[..., YAW])
    rel = e[..., Z] / np.maximum(d, 1e-3)
    b = _bins(d)
    sigma = np.full((POSE_DIM, nb), np.nan)
    bias = np.zeros(nb)
    centres = np.zeros(nb)
    core_yaw = detected & (np.abs(e[..., YAW]) < np.deg2rad(20))
    for i in range(nb):
        m = detected & (b == i)
        centres[i] = float(np.median(d[m])) if m.sum() > 20 else 0.5 * (edges[i] + edges[i + 1])
        if m.sum() > 20:
            bias[i] = float(np.median(rel[m]))
            sigma[0, i] = _mad(e[..., 0][m])
            sigma[1, i] = _mad(e[..., 1][m])
            sigma[2, i] = _mad(rel[m])
        my = core_yaw & (b == i)
        if my.sum() > 20:
            sigma[YAW, i] = _mad(e[..., YAW][my])
    for a in range(POSE_DIM):  # empty bins: nearest filled value
        ok = np.isfinite(sigma[a])
        sigma[a] = np.interp(centres, centres[ok], sigma[a][ok])
    bias = np.where(np.isfinite(bias), bias, 0.0)
    sg = np.stack([np.interp(np.clip(d, 1, None), centres, sigma[a]) for a in range(POSE_DIM)], -1)
    r = np.empty_like(e)
    r[..., 0] = e[..., 0] / sg[..., 0]
    r[..., 1] = e[..., 1] / sg[..., 1]
    r[..., Z] = (rel - np.interp(np.clip(d, 1, None), centres, bias)) / sg[..., Z]
    r[..., YAW] = np.where(core_yaw, e[..., YAW] / sg[..., YAW], np.nan)
    r[~detected] = np.nan
    return centres, sigma, bias, r


def fit_tail(r: FloatArray, iters: int = 50) -> TailModel:
    """EM of the two-scale mixture on pooled normalised x, y, z errors (core scale 1)."""
    rr = r[..., :3]
    ok = np.all(np.isfinite(rr), axis=-1)
    d2 = np.where(ok, np.sum(np.nan_to_num(rr) ** 2, axis=-1), 0.0)
    pi, s = 0.1, 3.0
    g = np.zeros_like(d2)
    for _ in range(iters):
        l1 = -0.5 * d2
        l2 = -3 * np.log(s) - 0.5 * d2 / s**2
        lr = np.log(1 - pi) + l1 - np.log(pi) - l2
        g = np.where(ok, 1.0 / (1.0 + np.exp(np.clip(lr, -700, 700))), 0.0)
        pi = float(np.clip(g[ok].mean(), 1e-3, 0.5))
        s = float(np.clip(np.sqrt((g * d2).sum() / (3 * max(g.sum(), 1e-9))), 1.2, 20.0))
    both = ok[:, 1:] & ok[:, :-1]
    joint = float((g[:, 1:] * g[:, :-1])[both].mean()) if both.any() else pi * pi
    lam = float(np.clip((joint - pi * pi) / max(pi - pi * pi, 1e-9), 0.0, 0.95))
    return TailModel(pi, s, lam)


def lag1_rho(r: FloatArray, clip: float = 2.5) -> FloatArray:
    """Lag-1 correlation per axis of normalised errors, over consecutive core pairs."""
    out = np.zeros(POSE_DIM)
    for a in range(POSE_DIM):
        u, v = r[:, :-1, a], r[:, 1:, a]
        ok = np.isfinite(u) & np.isfinite(v) & (np.abs(u) < clip) & (np.abs(v) < clip)
        den = max(float(np.sqrt(np.sum(u[ok] ** 2) * np.sum(v[ok] ** 2))), 1e-12)
        out[a] = float(np.clip(np.sum(u[ok] * v[ok]) / den, 0.0, 0.95))
    return out


def axis_scores(est: FloatArray, gt: FloatArray, detected: BoolArray) -> FloatArray:
    """Per-axis scores the grid search minimises: mean |Δ_a| / ‖t‖ (x, y, z) and the mean
    yaw error clipped at 20° over detected frames."""
    d = est - gt
    norm = np.linalg.norm(gt[..., :3], axis=-1)
    out = np.empty(POSE_DIM)
    for a in range(3):
        out[a] = float((np.abs(d[..., a]) / np.maximum(norm, 1e-3))[detected].mean())
    out[YAW] = float(np.minimum(np.abs(wrap_angle(d[..., YAW])), np.deg2rad(20))[detected].mean())
    return out


def fit_robust(
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    gt: npt.ArrayLike,
    switches: RobustSwitches,
    *,
    plain: KFNoise | None = None,
    known: KnownErrors | None = None,
    smoother: bool = True,
    grid: FloatArray = _Q_GRID,
    T_world_cam: npt.ArrayLike | None = None,
) -> RobustModel:
    """Fit a :class:`RobustModel` on training windows (module docstring); with ``T_world_cam``
    (the training windows' camera poses) the motion prior for smoothing in the world frame."""
    t0 = time.perf_counter()
    z, valid = check_windows(meas, detected)
    g = np.asarray(gt, dtype=np.float64)
    centres, sigma, bias, r = error_profiles(z, valid, g)
    if known is not None:
        rho, tail = np.full(POSE_DIM, known.rho), fit_tail(r)
    elif switches.heavy_tail and switches.tail_em:
        tail, rho = fit_tail_chain(r)
    else:
        rho, tail = lag1_rho(r), fit_tail(r)
    vel = np.diff(g, axis=1) / DT
    vel[..., YAW] = wrap_angle(np.diff(g[..., YAW], axis=1)) / DT
    acc = np.diff(vel, axis=1) / DT
    init_var = np.stack([np.var(vel.reshape(-1, 4), axis=0), np.var(acc.reshape(-1, 4), axis=0)], -1)
    init_var = np.maximum(init_var, 1e-6)
    # a starting q per axis from the ground truth's own accelerations / jerks
    orders = switches.orders()
    q0 = np.empty(POSE_DIM)
    for a, p in enumerate(orders):
        if p == 2:
            q0[a] = np.std(np.diff(acc[..., a], axis=1))  # acceleration change per step
        elif p == 1:
            q0[a] = np.std(acc[..., a]) * 1.0
        else:
            q0[a] = np.std(vel[..., a]) * DT
    q0 = np.maximum(q0, 1e-4)
    model = RobustModel(switches, centres, sigma, bias, rho, q0, init_var, tail, plain)
    if switches.plain and known is None:
        return model
    det = np.asarray(detected, dtype=bool)

    def search(candidates: list[RobustModel]) -> tuple[npt.NDArray[np.intp], FloatArray]:
        """Per axis, the candidate whose smoother scores best on the training windows."""
        sc = np.array(
            [
                axis_scores(
                    estimate_robust(m, z, valid, smoother=smoother, known=known, T_world_cam=T_world_cam),
                    g,
                    det,
                )
                for m in candidates
            ]
        )
        return np.argmin(sc, axis=0), sc.min(axis=0)

    best, _ = search([replace(model, q=q0 * f) for f in grid])
    q = q0 * grid[best]
    white = np.full(POSE_DIM, model.white)
    if switches.ar1 and known is None:
        # the white share (the AR(1) model's slack for what it misses), then q once more, finer
        opts = np.asarray(_WHITE_GRID)
        iw, _ = search([replace(model, q=q, white=np.full(POSE_DIM, w)) for w in opts])
        white = opts[iw]
        steps = np.array([2**-0.5, 1.0, 2**0.5])
        iq, _ = search([replace(model, q=q * f, white=white) for f in steps])
        q = q * steps[iq]
    spread = np.ones(POSE_DIM)
    if smoother and switches.prior_mix:  # the smoother's only: the weights use the whole window
        opts = np.asarray(_SPREAD_GRID)
        isp, _ = search([replace(model, q=q, white=white, q_spread=np.full(POSE_DIM, f)) for f in opts])
        spread = opts[isp]
    LOG.info(
        "robust fit %s: q %s (grid index %s), white %s, prior spread %s, rho %s, tail %s, %.1f s",
        switches,
        np.round(q, 4),
        best,
        np.round(white, 2),
        spread,
        np.round(rho, 3),
        tail,
        time.perf_counter() - t0,
    )
    info = {"grid_best": best.tolist(), "seconds": time.perf_counter() - t0}
    return replace(model, q=q, white=white, q_spread=spread, info=info)
