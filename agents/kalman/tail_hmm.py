"""The heavy-tail state of a detector's errors as a hidden Markov chain: posteriors, likelihood, fit.

A monocular detector's errors switch between a core scale and a tail scale for a few frames at a
time, on every axis at once. Per window, with ``s_t ∈ {0 (core), 1 (tail)}`` and error scale
``k_0 = 1``, ``k_1 = S``, the normalised error of axis a at frame t (error / its core std
``σ_{t,a}``) is ``v_{t,a} = k_{s_t} u_{t,a}`` with ``u`` a unit AR(1) of coefficient ρ_a. The chain
is sticky: ``P(s_t = j | s_{t−1} = i) = λ·1[i = j] + (1 − λ) π_j`` (stationary law π, persistence
λ) — exactly how :class:`~kalpose_env.detectors.MonoDetector` draws its tail state.

Because the errors are coloured, an emission depends on the previous state as well (the previous
error is unscaled by its own state)::

    e_t(i, j) = N(v_t / k_j ; ρ v_{t−1} / k_i, 1 − ρ²) / k_j     (frame t − 1 valid for the axis)
    e_t(i, j) = N(v_t / k_j ; 0, 1) / k_j                         (otherwise)

multiplied over the axes. Forward–backward over this pair emission (``T`` steps, 2 × 2 terms,
log domain, batched over windows)::

    α_0(j) = π_j e_0(·, j),   α_t(j) = Σ_i α_{t−1}(i) A_ij e_t(i, j)
    β_{T−1}(i) = 1,           β_t(i) = Σ_j A_ij e_{t+1}(i, j) β_{t+1}(j)
    P(s_t = 1 | v) = α_t(1) β_t(1) / Σ_j α_t(j) β_t(j),    p(v) = Σ_j α_{T−1}(j)

:func:`tail_posterior` gives the posteriors a smoother uses to re-weight its measurements (the
E-step of an EM over the tail states, :mod:`agents.kalman.robust_fit`); :func:`fit_tail_chain`
fits ``(π, S, λ, ρ)`` by maximum likelihood on ground-truth errors (L-BFGS-B on
:func:`tail_loglik`), which — unlike moments over "core" pairs cut at a threshold — is not biased
towards small ρ and short tail runs.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy import optimize

from agents.kalman.robust import TailModel
from kalpose_env.geometry import POSE_DIM

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def _log_emissions(v: FloatArray, ok: BoolArray, rho: FloatArray, scale: float) -> FloatArray:
    """``log e_t(i, j)`` (N, T, 2, 2) of normalised errors ``v`` (N, T, A) valid where ``ok``."""
    n, t, n_axes = v.shape
    ks = np.array([1.0, scale])
    le = np.zeros((n, t, 2, 2))
    vz = np.where(ok, v, 0.0)
    prev_ok = np.zeros_like(ok)
    prev_ok[:, 1:] = ok[:, 1:] & ok[:, :-1]
    prev = np.zeros_like(vz)
    prev[:, 1:] = vz[:, :-1]
    for a in range(n_axes):
        r = float(rho[a])
        for j in range(2):
            cur = vz[..., a] / ks[j]
            marg = -0.5 * cur**2 - np.log(ks[j])
            for i in range(2):
                cond = -0.5 * (cur - r * prev[..., a] / ks[i]) ** 2 / (1.0 - r * r)
                cond = cond - 0.5 * np.log(1.0 - r * r) - np.log(ks[j])
                le[..., i, j] += np.where(ok[..., a], np.where(prev_ok[..., a], cond, marg), 0.0)
    return le


def _log_transitions(tail: TailModel) -> tuple[FloatArray, FloatArray]:
    pi, lam = tail.prob, tail.persistence
    A = np.array([[lam + (1 - lam) * (1 - pi), (1 - lam) * pi], [(1 - lam) * (1 - pi), lam + (1 - lam) * pi]])
    return np.log(A), np.log(np.array([1.0 - pi, pi]))


def _forward(le: FloatArray, logA: FloatArray, log0: FloatArray) -> FloatArray:
    n, t = le.shape[:2]
    la = np.empty((n, t, 2))
    la[:, 0] = log0 + le[:, 0, 0, :]  # frame 0 has no previous frame: the marginal emission
    for k in range(1, t):
        m = la[:, k - 1][:, :, None] + logA[None] + le[:, k]
        la[:, k] = np.logaddexp(m[:, 0], m[:, 1])
    return la


def tail_posterior(
    err: FloatArray, sigma: FloatArray, ok: BoolArray, rho: FloatArray, tail: TailModel
) -> FloatArray:
    """``P(s_t = tail | all errors of the window)`` (N, T) by forward–backward (module docstring).

    Args:
        err: (N, T, A) error estimates (measurement − estimate) of A axes.
        sigma: (N, T, A) their core stds.  ok: (N, T, A) where an error exists.
        rho: (A,) AR(1) coefficients.  tail: the chain ``(π, S, λ)``.
    """
    v = np.asarray(err, dtype=np.float64) / np.maximum(np.asarray(sigma, dtype=np.float64), 1e-12)
    ok = np.asarray(ok, dtype=bool) & np.isfinite(v)
    le = _log_emissions(v, ok, np.asarray(rho, dtype=np.float64), tail.scale)
    logA, log0 = _log_transitions(tail)
    la = _forward(le, logA, log0)
    n, t = v.shape[:2]
    lb = np.zeros((n, t, 2))
    for k in range(t - 2, -1, -1):
        m = logA[None] + le[:, k + 1] + lb[:, k + 1][:, None, :]
        lb[:, k] = np.logaddexp(m[..., 0], m[..., 1])
    g = la + lb
    return np.asarray(np.exp(g[..., 1] - np.logaddexp(g[..., 0], g[..., 1])))


def tail_loglik(r: FloatArray, ok: BoolArray, rho: FloatArray, tail: TailModel) -> float:
    """Mean log-likelihood per window (up to a constant) of normalised errors ``r`` (N, T, A)."""
    le = _log_emissions(np.asarray(r, dtype=np.float64), np.asarray(ok, dtype=bool), rho, tail.scale)
    logA, log0 = _log_transitions(tail)
    la = _forward(le, logA, log0)
    return float(np.logaddexp(la[:, -1, 0], la[:, -1, 1]).mean())


def _unpack(th: FloatArray) -> tuple[TailModel, FloatArray]:
    sig = 1.0 / (1.0 + np.exp(-th[:3]))
    tail = TailModel(float(0.5 * sig[0]), float(1.0 + np.exp(th[1])), float(0.98 * sig[2]))
    return tail, np.tanh(th[3:]) * 0.98


def fit_tail_chain(r: FloatArray) -> tuple[TailModel, FloatArray]:
    """Maximum-likelihood ``(π, S, λ)`` and ρ per axis from normalised ground-truth errors ``r``
    (N, T, 4; NaN where there is no error, e.g. a missed frame or a yaw flip)."""
    rr = np.asarray(r, dtype=np.float64)
    ok = np.isfinite(rr)
    rr = np.where(ok, rr, 0.0)
    n_axes = rr.shape[-1]
    if n_axes != POSE_DIM:
        raise ValueError(f"normalised errors need {POSE_DIM} axes, got {n_axes}")

    def nll(th: FloatArray) -> float:
        tail, rho = _unpack(th)
        return -tail_loglik(rr, ok, rho, tail)

    th0 = np.array([np.log(0.16 / 0.84), np.log(1.5), 0.0, *np.arctanh(np.full(n_axes, 0.6 / 0.98))])
    res = optimize.minimize(nll, th0, method="L-BFGS-B")
    return _unpack(np.asarray(res.x))
