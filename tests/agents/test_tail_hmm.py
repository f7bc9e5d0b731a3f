"""The heavy-tail chain (agents.kalman.tail_hmm): forward–backward equals brute-force enumeration of
every state sequence, and the maximum-likelihood fit recovers the detector's own parameters
where the old moment fits are biased low."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.special import logsumexp

from agents.kalman.robust import TailModel
from agents.kalman.robust_fit import fit_tail, lag1_rho
from agents.kalman.tail_hmm import fit_tail_chain, tail_loglik, tail_posterior
from kalpose_env.detectors import ar1_unit, renewal_index


def _brute(v: np.ndarray, ok: np.ndarray, rho: np.ndarray, tail: TailModel) -> tuple[np.ndarray, float]:
    """Marginals P(s_t = 1 | v) and log p(v) of one window by enumerating all 2^T sequences."""
    t, n_axes = v.shape
    ks = np.array([1.0, tail.scale])
    pi, lam = tail.prob, tail.persistence
    A = np.array([[lam + (1 - lam) * (1 - pi), (1 - lam) * pi], [(1 - lam) * (1 - pi), lam + (1 - lam) * pi]])
    logs, seqs = [], []
    for s in itertools.product((0, 1), repeat=t):
        lp = np.log([1 - pi, pi][s[0]]) + sum(np.log(A[s[k - 1], s[k]]) for k in range(1, t))
        for a in range(n_axes):
            for k in range(t):
                if not ok[k, a]:
                    continue
                x = v[k, a] / ks[s[k]]
                if k > 0 and ok[k - 1, a]:
                    m, var = rho[a] * v[k - 1, a] / ks[s[k - 1]], 1 - rho[a] ** 2
                else:
                    m, var = 0.0, 1.0
                lp += -0.5 * (x - m) ** 2 / var - 0.5 * np.log(var) - np.log(ks[s[k]])
        logs.append(lp)
        seqs.append(s)
    logs_a = np.array(logs)
    w = np.exp(logs_a - logsumexp(logs_a))
    return (w[:, None] * np.array(seqs)).sum(0), float(logsumexp(logs_a))


def test_forward_backward_equals_enumeration() -> None:
    rng = np.random.default_rng(4)
    t, n_axes = 7, 3
    rho = np.array([0.7, 0.5, 0.8])
    tail = TailModel(0.1, 3.0, 0.6)
    v = rng.normal(size=(4, t, n_axes)) * np.where(rng.random((4, t, 1)) < 0.2, 3.0, 1.0)
    ok = rng.random((4, t, n_axes)) > 0.2
    sig = rng.uniform(0.5, 2.0, size=v.shape)
    post = tail_posterior(v * sig, sig, ok, rho, tail)
    ll = tail_loglik(v, ok, rho, tail)
    lls = []
    for i in range(4):
        p_ref, ll_ref = _brute(v[i], ok[i], rho, tail)
        np.testing.assert_allclose(post[i], p_ref, rtol=0, atol=1e-10)
        lls.append(ll_ref)
    assert abs(ll - np.mean(lls)) < 1e-9


def _detector_like(n: int, t: int, rho: float, pi: float, scale: float, lam: float, seed: int) -> np.ndarray:
    """Normalised errors drawn as MonoDetector draws them: a sticky tail chain scaling unit AR(1)s."""
    rng = np.random.default_rng(seed)
    out = np.empty((n, t, 4))
    for i in range(n):
        u = rng.random((t, 2))
        tail = u[renewal_index(u[:, 1], lam), 0] < pi
        out[i] = ar1_unit(rng.standard_normal((t, 4)), rho) * np.where(tail, scale, 1.0)[:, None]
    return out


def test_chain_fit_recovers_the_detector_parameters_the_moment_fits_miss() -> None:
    r = _detector_like(3000, 20, rho=0.7, pi=0.07, scale=2.8, lam=0.7, seed=0)
    r[:, 5, 2] = np.nan  # a missing error
    tail, rho = fit_tail_chain(r)
    assert (
        abs(tail.prob - 0.07) < 0.01 and abs(tail.scale - 2.8) < 0.15 and abs(tail.persistence - 0.7) < 0.05
    )
    np.testing.assert_allclose(rho, 0.7, atol=0.02)
    # the old fits: core pairs cut at |r| < 2.5 bias ρ low, tail-posterior products the persistence
    assert np.all(lag1_rho(r) < 0.66)
    assert fit_tail(r).persistence < 0.5
