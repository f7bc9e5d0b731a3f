"""The Rauch–Tung–Striebel smoother over a batched :class:`~agents.kalman.filter.FilterResult`.

The smoother runs backward over the filter's output (it needs the filtered and the predicted
means and covariances of every frame), angle-aware and with the filter's shared covariance rows;
:func:`rts_smooth` states its equations.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt

from agents.kalman.filter import FilterResult
from agents.kalman.spec import KFSpec
from kalpose_env.geometry import wrap_angle

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SmoothResult:
    """RTS smoother output: means ``x`` (N, T, d) and covariances ``P`` (N, T, d, d) (NaN for
    windows without any valid measurement); stored per covariance row like
    :class:`FilterResult` (``P_u``, ``cov_index``), with the smoother gains ``G_u``."""

    x: FloatArray
    P_u: FloatArray
    G_u: FloatArray
    cov_index: npt.NDArray[np.intp]

    @cached_property
    def P(self) -> FloatArray:
        return self.P_u[self.cov_index] if len(self.P_u) != len(self.x) else self.P_u


def rts_smooth(result: FilterResult, spec: KFSpec) -> SmoothResult:
    """Rauch–Tung–Striebel smoother over a batched :class:`FilterResult` (angle-aware).

    Backward pass, k = T−2 … 0, for frames where the track had started::

        G_k   = P_k Fᵀ (P⁻_{k+1})⁻¹                       (N, d, d)
        x^s_k = x_k + G_k (x^s_{k+1} − x⁻_{k+1})          yaw difference wrapped, result wrapped
        P^s_k = P_k + G_k (P^s_{k+1} − P⁻_{k+1}) G_kᵀ

    ``x⁻_{k+1}`` is the prior the filter actually used (a heading-flip turn included).
    Frames before a track's initialisation (no estimate yet) get the diffuse-prior limit of
    the smoother, the backward prediction ``x^s_k = F⁻¹ x^s_{k+1}``, ``P^s_k = F⁻¹ (P^s_{k+1}
    + Q) F⁻ᵀ``. Covariance rows are shared as in the filter result.
    """
    n, t, d = result.x.shape
    F, Q, Finv = spec.F, spec.Q, spec._finv
    shared = result.shared
    ci = result.cov_index
    u = len(result.P_u)
    if shared:
        rep = np.zeros(u, dtype=np.intp)
        rep[ci] = np.arange(n)
        st_u = result.started[rep]
    else:
        st_u = result.started
    xs = result.x.copy()
    Ps = result.P_u.copy()
    G = np.zeros((u, t, d, d))
    yi = spec.yaw_index
    any_started = result.started.any(axis=1)
    any_u = st_u.any(axis=1)
    for k in range(t - 2, -1, -1):
        # covariance part (U rows)
        a_u = st_u[:, k]  # a started track stays started
        Gk = np.zeros((u, d, d))
        if np.any(a_u):
            Pk = result.P_u[a_u, k]
            Pp = result.P_prior_u[a_u, k + 1]
            # G = P Fᵀ Pp⁻¹  ⇔  Gᵀ = Pp⁻¹ F P   (P, Pp symmetric)
            Ga = np.swapaxes(np.linalg.solve(Pp, F @ Pk), -1, -2)
            Pk_s = Pk + Ga @ (Ps[a_u, k + 1] - Pp) @ np.swapaxes(Ga, -1, -2)
            Ps[a_u, k] = 0.5 * (Pk_s + np.swapaxes(Pk_s, -1, -2))
            Gk[a_u] = Ga
            G[:, k] = Gk
        b_u = ~st_u[:, k] & any_u
        if np.any(b_u):
            Ps[b_u, k] = Finv @ (Ps[b_u, k + 1] + Q) @ Finv.T
        # mean part (N rows)
        a = result.started[:, k]
        if np.any(a):
            dx = xs[a, k + 1] - result.x_prior[a, k + 1]
            if spec.wrap_yaw:
                dx[:, yi] = wrap_angle(dx[:, yi])
            Gn = Gk[ci[a]] if shared else Gk[a]
            xk = result.x[a, k] + np.einsum("nij,nj->ni", Gn, dx)
            if spec.wrap_yaw:
                xk[:, yi] = wrap_angle(xk[:, yi])
            xs[a, k] = xk
        b = ~a & any_started
        if np.any(b):
            xk = xs[b, k + 1] @ Finv.T
            if spec.wrap_yaw:
                xk[:, yi] = wrap_angle(xk[:, yi])
            xs[b, k] = xk
    return SmoothResult(xs, Ps, G, ci)
