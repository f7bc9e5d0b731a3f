"""Small-matrix linear algebra of the batched Kalman filter: PSD checks, Cholesky inverses, row maps.

* :func:`check_psd` — the validation every noise matrix passes (finite, symmetric, PSD / PD).
* :func:`chol_inv` — ``(S⁻¹, log det S)`` for many tiny SPD matrices, element-wise Cholesky.
* :func:`selection_dim` — detects ``H = [I_m | 0]`` (the pose is the first m states), the fast
  path of every product with H.
* :class:`RowMap` — maps N tracks to U ≤ N shared covariance rows (tracks with the same pattern of
  valid measurements share P, S and K when R is fixed), so products stay plain GEMMs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


def check_psd(name: str, a: FloatArray, *, strict: bool) -> None:
    """Raise ValueError unless ``a`` (..., n, n) is finite, symmetric and PSD (PD if strict)."""
    a = np.asarray(a, dtype=np.float64)
    if a.ndim < 2 or a.shape[-1] != a.shape[-2]:
        raise ValueError(f"{name} must be a square matrix (..., n, n), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite entries")
    scale = max(float(np.max(np.abs(a))), 1e-300)
    if not np.allclose(a, np.swapaxes(a, -1, -2), rtol=1e-9, atol=1e-12 * scale):
        raise ValueError(f"{name} is not symmetric")
    w = np.linalg.eigvalsh(a)
    lo = float(w.min())
    if strict and lo <= 1e-14 * scale:
        raise ValueError(f"{name} is not positive definite (smallest eigenvalue {lo:.3g})")
    if not strict and lo < -1e-10 * scale:
        raise ValueError(f"{name} is not positive semi-definite (smallest eigenvalue {lo:.3g})")


def selection_dim(H: FloatArray) -> int | None:
    """m if ``H == [I_m | 0]`` (a pure selection of the first m states: fast path), else None."""
    m, d = H.shape
    if m <= d and np.array_equal(H[:, :m], np.eye(m)) and not np.any(H[:, m:]):
        return m
    return None


def chol_inv(S: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(S⁻¹, log det S)`` for a batch of small SPD matrices S (N, m, m), via Cholesky.

    Vectorised over N element by element (m is 4 here): several times faster than
    ``np.linalg.inv`` on many tiny matrices. Raises ValueError if some S is not PD.
    """
    m = S.shape[-1]
    s = np.moveaxis(S, (-2, -1), (0, 1))  # (m, m, N) views
    L: list[list[FloatArray]] = [[np.zeros(0)] * m for _ in range(m)]
    for j in range(m):
        v = s[j, j].copy()
        for k in range(j):
            v -= L[j][k] ** 2
        if not np.all(v > 0):
            raise ValueError("innovation covariance S = H P Hᵀ + R is not positive definite (check R)")
        L[j][j] = np.sqrt(v)
        for i in range(j + 1, m):
            v = s[i, j].copy()
            for k in range(j):
                v -= L[i][k] * L[j][k]
            L[i][j] = v / L[j][j]
    Li: list[list[FloatArray]] = [[np.zeros(0)] * m for _ in range(m)]
    for i in range(m):
        Li[i][i] = 1.0 / L[i][i]
        for j in range(i):
            v = L[i][j] * Li[j][j]
            for k in range(j + 1, i):
                v = v + L[i][k] * Li[k][j]
            Li[i][j] = -v * Li[i][i]
    out = np.empty(S.shape)
    for i in range(m):
        for j in range(i, m):
            v = Li[j][i] * Li[j][j]
            for k in range(j + 1, m):
                v = v + Li[k][i] * Li[k][j]
            out[..., i, j] = v
            out[..., j, i] = v
    logdet = 2.0 * sum(np.log(L[j][j]) for j in range(m))
    return out, np.asarray(logdet)


@dataclass(frozen=True)
class RowMap:
    """Maps N tracks to U covariance rows: ``index`` (N,) or None (identity, U = N), and for
    few rows (U ≤ 8) the tracks of each row (``groups``) so that products are plain GEMMs."""

    index: npt.NDArray[np.intp] | None
    groups: tuple[npt.NDArray[np.intp], ...] | None = None

    @classmethod
    def identity(cls, n: int) -> RowMap:
        return cls(None)

    @classmethod
    def from_index(cls, index: npt.NDArray[np.intp], n_rows: int) -> RowMap:
        if n_rows == len(index) and np.array_equal(index, np.arange(n_rows)):
            return cls(None)
        groups = None
        if n_rows <= 8:
            groups = tuple(np.flatnonzero(index == u) for u in range(n_rows))
        return cls(index, groups)

    def take(self, a: FloatArray) -> FloatArray:
        """Per-track rows of ``a`` (U, …) → (N, …) (broadcast when U = 1)."""
        if self.index is None:
            return a
        if len(a) == 1:
            return a[0]
        return a[self.index]

    def matvec(self, A: FloatArray, v: FloatArray) -> FloatArray:
        """``A[row(n)] @ v[n]`` for every track n: A (U, p, q), v (N, q) → (N, p)."""
        if self.index is None:
            return np.einsum("npq,nq->np", A, v)
        if len(A) == 1:
            return v @ A[0].T
        if self.groups is not None:
            out = np.empty((len(v), A.shape[1]))
            for u, idx in enumerate(self.groups):
                out[idx] = v[idx] @ A[u].T
            return out
        return np.einsum("npq,nq->np", A[self.index], v)
