"""Batched linear Kalman filter and RTS smoother over N windows at once (angle-aware).

Every function works on a leading batch axis N (the windows, or the vectorised envs); the
filters loop only over the T time steps. Textbook symbols (filterpy's): state ``x`` (N, d),
covariance ``P`` (N, d, d), transition ``F`` (d, d) or (N, d, d), process noise ``Q`` (d, d) or
(N, d, d), measurement matrix ``H`` (m, d), measurement noise ``R`` (m, m) or (N, m, m),
measurement ``z`` (N, m), gain ``K`` (N, d, m).

**Predict** (:func:`kf_predict`)::

    x⁻ = F x                      (N, d)
    P⁻ = F P Fᵀ + Q               (N, d, d)

**Update** (:func:`kf_update`), only where a valid measurement was detected::

    y = z − H x⁻                  (N, m)   innovation (yaw component wrapped to [−π, π))
    S = H P⁻ Hᵀ + R               (N, m, m) innovation covariance
    K = P⁻ Hᵀ S⁻¹                 (N, d, m) Kalman gain
    x = x⁻ + K y                  (N, d)
    P = (I − K H) P⁻              (N, d, d) (symmetrised)
    ℓ = −½ (yᵀ S⁻¹ y + log det S + m log 2π)   per-step log-likelihood

Where the detector missed (or a measurement entry is NaN/inf) the update is skipped: x = x⁻,
P = P⁻, ℓ = 0. With ``wrap_yaw`` the yaw state is re-wrapped after predict and update. With
``heading_flip`` (AB3DMOT) a prediction whose yaw differs from the measured yaw by more than π/2
is first turned by π (``flip_mode="prediction"``), or the measurement is turned instead
(``flip_mode="measurement"``: treat the flip as a detector error and keep the track's heading).

The whole-window filter :func:`kf_filter` and the smoother :func:`rts_smooth` take a
:class:`KFSpec` that bundles F, H, Q, R (fixed or depth-dependent), the prior or the rule that
initialises a track from its first valid measurement, and the angle options. :func:`spec_step`
is the one-step recursion that both the batched filter and the step-by-step agents call.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import YAW, Z, angle_diff, wrap_angle

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
FlipMode = Literal["prediction", "measurement"]
FLIP_MODES: Final[tuple[str, ...]] = ("prediction", "measurement")
LOG_2PI: Final[float] = float(np.log(2.0 * np.pi))


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------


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


def check_windows(meas: npt.ArrayLike, detected: npt.ArrayLike, m: int) -> tuple[FloatArray, BoolArray]:
    """Validate ``meas`` (N, T, m) and ``detected`` (N, T); return float64 / valid-mask copies.

    NaN or inf entries make a measurement invalid: the frame is treated as missed (predict only)
    and its value replaced by 0 so that nothing non-finite enters the arithmetic.
    """
    z = np.array(meas, dtype=np.float64)
    d = np.asarray(detected)
    if z.ndim != 3 or z.shape[-1] != m:
        raise ValueError(f"meas must have shape (N, T, {m}), got {z.shape}")
    if d.shape != z.shape[:2]:
        raise ValueError(f"detected must have shape {z.shape[:2]} (N, T), got {d.shape}")
    valid = d.astype(bool) & np.all(np.isfinite(z), axis=-1)
    z[~valid] = 0.0
    return z, valid


def _selection_dim(H: FloatArray) -> int | None:
    """m if ``H == [I_m | 0]`` (a pure selection of the first m states: fast path), else None."""
    m, d = H.shape
    if m <= d and np.array_equal(H[:, :m], np.eye(m)) and not np.any(H[:, m:]):
        return m
    return None


# --------------------------------------------------------------------------------------------
# one predict / update
# --------------------------------------------------------------------------------------------


def kf_predict(
    x: FloatArray,
    P: FloatArray,
    F: FloatArray,
    Q: FloatArray,
    *,
    wrap_yaw: bool = False,
    yaw_index: int = YAW,
) -> tuple[FloatArray, FloatArray]:
    """Predict step ``x⁻ = F x``, ``P⁻ = F P Fᵀ + Q``, batched over N.

    Args:
        x: (N, d) state means.  P: (N, d, d) covariances.
        F: (d, d) or (N, d, d) transition.  Q: (d, d) or (N, d, d) process noise.
        wrap_yaw: re-wrap ``x⁻[:, yaw_index]`` to [−π, π).
    Returns:
        ``(x⁻ (N, d), P⁻ (N, d, d))``.
    """
    if F.ndim == 2:
        xp = x @ F.T
        Pp = F @ P @ F.T
    else:
        xp = np.einsum("nij,nj->ni", F, x)
        Pp = F @ P @ np.swapaxes(F, -1, -2)
    Pp = Pp + Q
    if wrap_yaw:
        xp[:, yaw_index] = wrap_angle(xp[:, yaw_index])
    return xp, Pp


@dataclass(frozen=True)
class UpdateResult:
    """Output of :func:`kf_update` / :func:`kf_step` (all batched over N).

    ``x``, ``P``: posterior (prior where not updated). ``x_prior``: the prior actually used (after
    a heading-flip turn of the prediction). ``y`` (N, m) innovation, ``S`` (N, m, m) its
    covariance, ``loglik`` (N,) the innovation log-likelihood (0 where not updated), ``updated``
    (N,) whether an update happened, ``flipped`` (N,) whether a heading flip was corrected.
    """

    x: FloatArray
    P: FloatArray
    x_prior: FloatArray
    P_prior: FloatArray
    y: FloatArray
    S: FloatArray
    loglik: FloatArray
    updated: BoolArray
    flipped: BoolArray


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


@dataclass(frozen=True)
class Gain:
    """The data-independent half of an update for priors P⁻ (N, d, d): ``S`` (N, m, m),
    ``Sinv``, ``logdet`` (N,), ``K`` (N, d, m) and the posterior covariance ``P`` (N, d, d)."""

    S: FloatArray
    Sinv: FloatArray
    logdet: FloatArray
    K: FloatArray
    P: FloatArray


def kf_gain(P: FloatArray, H: FloatArray, R: FloatArray) -> Gain:
    """``S = H P Hᵀ + R``, ``K = P Hᵀ S⁻¹``, ``P⁺ = (I − K H) P`` (symmetrised), batched."""
    m = H.shape[0]
    sel = _selection_dim(H)
    if sel is not None:
        PHt = P[:, :, :m]  # P Hᵀ (N, d, m)
        S = P[:, :m, :m] + R
    else:
        PHt = P @ H.T
        S = H @ PHt + R
    Sinv, logdet = chol_inv(S)
    K = PHt @ Sinv
    Pn = P - K @ np.swapaxes(PHt, -1, -2)
    Pn = 0.5 * (Pn + np.swapaxes(Pn, -1, -2))
    return Gain(S=S, Sinv=Sinv, logdet=logdet, K=K, P=Pn)


def kf_mean_update(
    x: FloatArray,
    z: FloatArray,
    det: BoolArray,
    H: FloatArray,
    gain: Gain,
    *,
    wrap_yaw: bool = False,
    heading_flip: bool = False,
    flip_mode: FlipMode = "prediction",
    yaw_index: int = YAW,
    rows: RowMap | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, BoolArray]:
    """The data-dependent half of an update: ``(x⁺, x⁻ used, y, ℓ, flipped)`` (see kf_update).

    ``det`` must already exclude non-finite ``z`` rows. ``gain`` holds one row per track, or
    one per covariance row with ``rows`` mapping tracks to them. Rows with ``~det`` get
    ``x⁺ = x⁻``, ``y = 0`` and ``ℓ = 0``.
    """
    m = H.shape[0]
    x_prior = x
    flipped = np.zeros(len(x), dtype=bool)
    if heading_flip:
        dyaw = angle_diff(z[:, yaw_index], x[:, yaw_index])
        flipped = det & (np.abs(dyaw) > np.pi / 2)
        if np.any(flipped):
            if flip_mode == "prediction":
                x_prior = x.copy()
                x_prior[flipped, yaw_index] = wrap_angle(x[flipped, yaw_index] + np.pi)
            elif flip_mode == "measurement":
                z = z.copy()
                z[flipped, yaw_index] = wrap_angle(z[flipped, yaw_index] + np.pi)
            else:
                raise ValueError(f"unknown flip_mode {flip_mode!r}; valid: {FLIP_MODES}")
    Hx = x_prior[:, :m] if _selection_dim(H) is not None else x_prior @ H.T
    y = z - Hx
    if wrap_yaw:
        y[:, yaw_index] = wrap_angle(y[:, yaw_index])
    all_det = bool(det.all())
    if not all_det:
        y = np.where(det[:, None], y, 0.0)
    rm = rows if rows is not None else RowMap.identity(len(x))
    xn = x_prior + rm.matvec(gain.K, y)
    if wrap_yaw:
        xn[:, yaw_index] = wrap_angle(xn[:, yaw_index])
    maha = np.sum(rm.matvec(gain.Sinv, y) * y, axis=-1)
    ll = -0.5 * (maha + rm.take(gain.logdet) + m * LOG_2PI)
    if not all_det:
        ll = np.where(det, ll, 0.0)
    return xn, x_prior, y, ll, flipped


def kf_update(
    x: FloatArray,
    P: FloatArray,
    z: FloatArray,
    detected: npt.ArrayLike,
    H: FloatArray,
    R: FloatArray,
    *,
    wrap_yaw: bool = False,
    heading_flip: bool = False,
    flip_mode: FlipMode = "prediction",
    yaw_index: int = YAW,
) -> UpdateResult:
    """Update step (see the module docstring for the equations), batched over N.

    Args:
        x: (N, d) prior means x⁻.  P: (N, d, d) prior covariances P⁻.
        z: (N, m) measurements.  detected: (N,) bool; NaN/inf rows of ``z`` count as missed.
        H: (m, d).  R: (m, m) or (N, m, m), positive definite.
        wrap_yaw: wrap the yaw innovation and re-wrap the posterior yaw (``yaw_index`` is the
            index in z and x — the pose comes first in every state layout here).
        heading_flip: AB3DMOT's correction when |wrap(z_yaw − x⁻_yaw)| > π/2.
        flip_mode: ``"prediction"`` turns x⁻_yaw by π; ``"measurement"`` turns z_yaw by π.
    Raises:
        ValueError: if S is not positive definite (a non-PD R).
    """
    z = np.asarray(z, dtype=np.float64)
    det = np.asarray(detected, dtype=bool).reshape(-1) & np.all(np.isfinite(z), axis=-1)
    z = np.where(det[:, None], z, 0.0)
    g = kf_gain(P, H, np.asarray(R, dtype=np.float64))
    xn, x_prior, y, ll, flipped = kf_mean_update(
        x,
        z,
        det,
        H,
        g,
        wrap_yaw=wrap_yaw,
        heading_flip=heading_flip,
        flip_mode=flip_mode,
        yaw_index=yaw_index,
    )
    return UpdateResult(
        x=np.where(det[:, None], xn, x_prior),
        P=np.where(det[:, None, None], g.P, P),
        x_prior=x_prior,
        P_prior=P,
        y=y,
        S=g.S,
        loglik=ll,
        updated=det,
        flipped=flipped,
    )


def kf_step(
    x: FloatArray,
    P: FloatArray,
    z: FloatArray,
    detected: npt.ArrayLike,
    F: FloatArray,
    Q: FloatArray,
    H: FloatArray,
    R: FloatArray,
    *,
    predict: bool | npt.ArrayLike = True,
    wrap_yaw: bool = False,
    heading_flip: bool = False,
    flip_mode: FlipMode = "prediction",
    yaw_index: int = YAW,
) -> UpdateResult:
    """One Kalman cycle: :func:`kf_predict` (where ``predict``) then :func:`kf_update`.

    The building block for step-by-step users (the RL noise tuner sets Q and R per env and
    calls this once per env step). Shapes as in :func:`kf_predict` / :func:`kf_update`;
    ``predict`` is a bool or an (N,) mask (False where ``x, P`` already are the prior of this
    step, e.g. the first step of a track that starts from a known prior ``m0, P0``).
    """
    xp, Pp = kf_predict(x, P, F, Q, wrap_yaw=wrap_yaw, yaw_index=yaw_index)
    pm = np.broadcast_to(np.asarray(predict, dtype=bool), (len(x),))
    if not np.all(pm):
        xp = np.where(pm[:, None], xp, x)
        Pp = np.where(pm[:, None, None], Pp, P)
    return kf_update(
        xp,
        Pp,
        z,
        detected,
        H,
        R,
        wrap_yaw=wrap_yaw,
        heading_flip=heading_flip,
        flip_mode=flip_mode,
        yaw_index=yaw_index,
    )


# --------------------------------------------------------------------------------------------
# the filter specification
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class KFSpec:
    """Everything a linear KF needs, validated at construction (ValueError on bad input).

    Attributes:
        F: (d, d) transition.  H: (m, d) measurement matrix.  Q: (d, d) PSD process noise.
        R: (m, m) PD measurement noise; with ``r_depth`` it must be diagonal and gives the
            noise at depth 0: ``σ_i(z) = sqrt(R_ii) + r_depth_i · max(z, 0)``, ``R(z) =
            diag(σ(z)²)``, evaluated at the *predicted* depth ``x⁻[Z]`` (at the measured depth
            when a track is initialised).
        m0, P0: exact prior of the state at the first frame (every track starts at frame 0 from
            it; the first step is then update-only). If None, a track is initialised from its
            first valid measurement: ``x = [z, 0 …]``, ``P = blockdiag(R(z), diag(init_std²))``
            for the non-measured states (large velocity variance), and no estimate exists
            before that frame (see :attr:`FilterResult.started`).
        init_std: (d - m,) prior std of the non-measured states (velocities, accelerations)
            at initialisation from a measurement.
        wrap_yaw, heading_flip, flip_mode: angle handling (module docstring).
    """

    F: FloatArray
    H: FloatArray
    Q: FloatArray
    R: FloatArray
    r_depth: FloatArray | None = None
    m0: FloatArray | None = None
    P0: FloatArray | None = None
    init_std: FloatArray | None = None
    wrap_yaw: bool = False
    heading_flip: bool = False
    flip_mode: FlipMode = "prediction"
    yaw_index: int = YAW
    depth_index: int = Z
    _finv: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        F = np.asarray(self.F, dtype=np.float64)
        H = np.asarray(self.H, dtype=np.float64)
        Q = np.asarray(self.Q, dtype=np.float64)
        R = np.asarray(self.R, dtype=np.float64)
        if F.ndim != 2 or F.shape[0] != F.shape[1]:
            raise ValueError(f"F must be square (d, d), got {F.shape}")
        d = F.shape[0]
        if H.ndim != 2 or H.shape[1] != d:
            raise ValueError(f"H must have shape (m, {d}), got {H.shape}")
        m = H.shape[0]
        if not np.all(np.isfinite(F)) or not np.all(np.isfinite(H)):
            raise ValueError("F and H must be finite")
        if Q.shape != (d, d):
            raise ValueError(f"Q must have shape ({d}, {d}), got {Q.shape}")
        if R.shape != (m, m):
            raise ValueError(f"R must have shape ({m}, {m}), got {R.shape}")
        check_psd("Q", Q, strict=False)
        check_psd("R", R, strict=True)
        vals: dict[str, object] = {"F": F, "H": H, "Q": Q, "R": R}
        if self.r_depth is not None:
            b = np.asarray(self.r_depth, dtype=np.float64)
            if b.shape != (m,) or not np.all(np.isfinite(b)) or np.any(b < 0):
                raise ValueError(f"r_depth must be {m} finite non-negative values, got {b}")
            if np.any(R != np.diag(np.diag(R))):
                raise ValueError("a depth-dependent R must be diagonal")
            vals["r_depth"] = b
        if (self.m0 is None) != (self.P0 is None):
            raise ValueError("give both m0 and P0 (an exact prior) or neither")
        if self.m0 is not None and self.P0 is not None:
            m0 = np.asarray(self.m0, dtype=np.float64)
            P0 = np.asarray(self.P0, dtype=np.float64)
            if m0.shape != (d,) or not np.all(np.isfinite(m0)):
                raise ValueError(f"m0 must be {d} finite values, got shape {m0.shape}")
            if P0.shape != (d, d):
                raise ValueError(f"P0 must have shape ({d}, {d}), got {P0.shape}")
            check_psd("P0", P0, strict=True)
            vals["m0"], vals["P0"] = m0, P0
        else:
            if _selection_dim(H) is None:
                raise ValueError("initialising from a measurement needs H = [I_m | 0]; give m0, P0")
            s = np.full(d - m, 10.0) if self.init_std is None else self.init_std
            s = np.asarray(s, dtype=np.float64)
            if s.shape != (d - m,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
                raise ValueError(f"init_std must be {d - m} finite positive values, got {s}")
            vals["init_std"] = s
        if self.flip_mode not in FLIP_MODES:
            raise ValueError(f"unknown flip_mode {self.flip_mode!r}; valid: {FLIP_MODES}")
        for k, v in vals.items():
            if isinstance(v, np.ndarray):
                v.setflags(write=False)
            object.__setattr__(self, k, v)
        try:
            finv = np.linalg.inv(F)
        except np.linalg.LinAlgError:
            finv = np.linalg.pinv(F)
        object.__setattr__(self, "_finv", finv)

    @property
    def state_dim(self) -> int:
        return int(self.F.shape[0])

    @property
    def meas_dim(self) -> int:
        return int(self.H.shape[0])

    @property
    def has_prior(self) -> bool:
        return self.m0 is not None

    def R_at(self, depth: FloatArray) -> FloatArray:
        """Measurement noise (N, m, m) at depths (N,) (constant R broadcast if fixed)."""
        depth = np.asarray(depth, dtype=np.float64)
        if self.r_depth is None:
            return np.broadcast_to(self.R, (*depth.shape, *self.R.shape))
        z = np.where(np.isfinite(depth), np.maximum(depth, 0.0), 0.0)
        sig = np.sqrt(np.diag(self.R)) + self.r_depth * z[..., None]
        m = self.meas_dim
        out = np.zeros((*depth.shape, m, m))
        idx = np.arange(m)
        out[..., idx, idx] = sig**2
        return out

    def reset(self, n: int) -> KFState:
        """The state of ``n`` tracks before their first frame."""
        d = self.state_dim
        if self.m0 is not None and self.P0 is not None:
            return KFState(
                x=np.tile(self.m0, (n, 1)),
                P=np.tile(self.P0, (n, 1, 1)),
                started=np.ones(n, dtype=bool),
                fresh=np.ones(n, dtype=bool),
            )
        return KFState(
            x=np.zeros((n, d)),
            P=np.tile(np.eye(d), (n, 1, 1)),
            started=np.zeros(n, dtype=bool),
            fresh=np.zeros(n, dtype=bool),
        )

    def init_from(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``x = [z, 0 …]``, ``P = blockdiag(R(z_depth), diag(init_std²))`` for z (N, m)."""
        assert self.init_std is not None
        n, m = z.shape
        d = self.state_dim
        x = np.zeros((n, d))
        x[:, :m] = z
        P = np.zeros((n, d, d))
        P[:, :m, :m] = self.R_at(z[:, self.depth_index])
        idx = np.arange(m, d)
        P[:, idx, idx] = self.init_std**2
        return x, P

    def pose(self, x: FloatArray) -> FloatArray:
        """``H x`` for states (..., d)."""
        return np.asarray(x @ self.H.T)


@dataclass
class KFState:
    """Recursive state of N tracks: mean ``x`` (N, d), covariance ``P`` (U, d, d), ``started``
    (N,) whether a track has an estimate yet, ``fresh`` (N,) whether x, P already are the prior
    of the next frame (True only before the first frame of a track with a known prior).

    Usually U = N. When R is fixed the covariances depend only on each track's pattern of valid
    measurements, not on their values; :func:`kf_filter` then keeps one covariance per distinct
    pattern (U ≤ N) and ``cov_index`` (N,) maps a track to its row of ``P``.
    """

    x: FloatArray
    P: FloatArray
    started: BoolArray
    fresh: BoolArray

    def reset_where(self, mask: BoolArray, spec: KFSpec) -> None:
        """Reset the tracks selected by ``mask`` (N,) to the state before their first frame
        (U = N only)."""
        if np.any(mask):
            new = spec.reset(int(np.sum(mask)))
            self.x[mask], self.P[mask] = new.x, new.P
            self.started[mask], self.fresh[mask] = new.started, new.fresh


@dataclass(frozen=True)
class StepOutput:
    """One frame of :func:`spec_step`. Per track (N rows): ``x_prior`` (the prior used, after a
    flip turn), ``y``, ``loglik``, ``updated``, ``initialised``, ``flipped``. Per covariance row
    (U rows): ``P_prior``, ``S``."""

    x_prior: FloatArray
    P_prior: FloatArray
    y: FloatArray
    S: FloatArray
    loglik: FloatArray
    updated: BoolArray
    initialised: BoolArray
    flipped: BoolArray


def spec_step(
    spec: KFSpec,
    state: KFState,
    z: FloatArray,
    detected: BoolArray,
    rows: RowMap | None = None,
    rep: npt.NDArray[np.intp] | None = None,
    *,
    checked: bool = False,
) -> StepOutput:
    """Advance N tracks by one frame in place (the one recursion of filter and agents).

    Started tracks predict (unless ``fresh``) and update where ``detected``; tracks not started
    yet are initialised from a valid measurement (:meth:`KFSpec.init_from`), otherwise stay
    without estimate. ``z`` (N, m), ``detected`` (N,) bool (NaN/inf ``z`` rows count as missed;
    ``checked=True`` skips that test when the caller zeroed them already).

    ``rows`` and ``rep`` (U,) share covariances between tracks with the same pattern of valid
    measurements (fixed R only): track n uses ``state.P[rows.index[n]]``, and ``rep[u]`` is one
    track of pattern u. None: U = N, one covariance per track.
    """
    z = np.asarray(z, dtype=np.float64)
    if checked:
        det = np.asarray(detected, dtype=bool)
    else:
        det = np.asarray(detected, dtype=bool) & np.all(np.isfinite(z), axis=-1)
        z = np.where(det[:, None], z, 0.0)
    shared = rows is not None and rows.index is not None and rep is not None
    if shared and spec.r_depth is not None:
        raise ValueError("shared covariances need a fixed R (no r_depth)")
    started = state.started
    pm = started & ~state.fresh
    upd = det & started
    init = det & ~started
    pm_u, upd_u, init_u = (pm[rep], upd[rep], init[rep]) if shared else (pm, upd, init)
    # predict
    xp = state.x @ spec.F.T
    if spec.wrap_yaw:
        xp[:, spec.yaw_index] = wrap_angle(xp[:, spec.yaw_index])
    Pp = spec.F @ state.P @ spec.F.T + spec.Q
    if not pm.all():
        xp = np.where(pm[:, None], xp, state.x)
        Pp = np.where(pm_u[:, None, None], Pp, state.P)
    # update
    R = spec.R if spec.r_depth is None else spec.R_at(xp[:, spec.depth_index])
    g = kf_gain(Pp, spec.H, R)
    xn, x_prior, y, ll, flipped = kf_mean_update(
        xp,
        z,
        upd,
        spec.H,
        g,
        wrap_yaw=spec.wrap_yaw,
        heading_flip=spec.heading_flip,
        flip_mode=spec.flip_mode,
        yaw_index=spec.yaw_index,
        rows=rows if shared else None,
    )
    if upd.all():
        x, P = xn, g.P
    else:
        x = np.where(upd[:, None], xn, x_prior)
        P = np.where(upd_u[:, None, None], g.P, Pp)
    # initialise tracks at their first valid measurement
    if init.any():
        xi, Pi = spec.init_from(z[init])
        if spec.wrap_yaw:
            xi[:, spec.yaw_index] = wrap_angle(xi[:, spec.yaw_index])
        x[init] = xi
        if shared:
            assert rep is not None
            _, Pi = spec.init_from(z[rep[init_u]])
        P[init_u] = Pi
    state.x, state.P = x, P
    state.started = started | init
    state.fresh = np.zeros_like(state.fresh)
    return StepOutput(
        x_prior=x_prior,
        P_prior=Pp,
        y=y,
        S=g.S,
        loglik=ll,
        updated=upd,
        initialised=init,
        flipped=flipped,
    )


# --------------------------------------------------------------------------------------------
# whole windows
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FilterResult:
    """Batched filter output over N windows of T frames.

    =============== ============== ================================================
    ``x``           (N, T, d)      filtered means (NaN where ``~started``)
    ``P``           (N, T, d, d)   filtered covariances (NaN where ``~started``)
    ``x_prior``     (N, T, d)      predicted means used by the update (after a flip turn)
    ``P_prior``     (N, T, d, d)   predicted covariances
    ``y``           (N, T, m)      innovations (0 where not updated)
    ``S``           (N, T, m, m)   innovation covariances
    ``loglik``      (N, T)         innovation log-likelihoods (0 where not updated)
    ``updated``     (N, T)         a measurement update happened
    ``started``     (N, T)         the track has an estimate at this frame
    ``initialised`` (N, T)         the track was initialised from the measurement here
    ``flipped``     (N, T)         a heading flip was corrected
    =============== ============== ================================================

    Covariances are stored once per distinct row (``P_u``, ``P_prior_u``, ``S_u``, (U, T, …))
    with ``cov_index`` (N,) mapping windows to rows; ``P``, ``P_prior``, ``S`` gather them on
    first access (cached). With a fixed R, U is the number of distinct detection patterns.
    """

    x: FloatArray
    x_prior: FloatArray
    y: FloatArray
    loglik: FloatArray
    updated: BoolArray
    started: BoolArray
    initialised: BoolArray
    flipped: BoolArray
    P_u: FloatArray
    P_prior_u: FloatArray
    S_u: FloatArray
    cov_index: npt.NDArray[np.intp]

    @property
    def shared(self) -> bool:
        return len(self.P_u) != len(self.x)

    def _gather(self, a: FloatArray) -> FloatArray:
        return a[self.cov_index] if self.shared else a

    @cached_property
    def P(self) -> FloatArray:
        return self._gather(self.P_u)

    @cached_property
    def P_prior(self) -> FloatArray:
        return self._gather(self.P_prior_u)

    @cached_property
    def S(self) -> FloatArray:
        return self._gather(self.S_u)

    @property
    def total_loglik(self) -> float:
        return float(self.loglik.sum())


def _patterns(valid: BoolArray) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp]]:
    """``(rep (U,), cov_index (N,))`` of the distinct rows of ``valid`` (N, T)."""
    packed = np.packbits(valid, axis=1)
    _, rep, inv = np.unique(packed, axis=0, return_index=True, return_inverse=True)
    return rep.astype(np.intp), inv.reshape(-1).astype(np.intp)


def kf_filter(
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    spec: KFSpec,
    *,
    share_cov: bool | None = None,
) -> FilterResult:
    """Filter N windows at once: ``meas`` (N, T, m), ``detected`` (N, T) → :class:`FilterResult`.

    A Python loop over the T frames calls :func:`spec_step`; every frame is vectorised over
    the N windows. NaN/inf measurement entries are treated as missed detections.

    ``share_cov`` (default: whenever R is fixed) runs the covariance recursion once per distinct
    pattern of valid measurements instead of once per window — exact, because with fixed F, Q,
    H, R the covariances P, P⁻, S and the gains K do not depend on the measured values (heading
    flips and angle wrapping change only means). A depth-dependent R makes them data-dependent.
    """
    z, valid = check_windows(meas, detected, spec.meas_dim)
    n, t, m = z.shape
    d = spec.state_dim
    share = spec.r_depth is None if share_cov is None else bool(share_cov)
    if share and spec.r_depth is not None:
        raise ValueError("share_cov=True needs a fixed R (no r_depth)")
    if share and n > 1:
        rep, cov_index = _patterns(valid)
    if not share or n <= 1 or len(rep) == n:  # nothing shared: one covariance per window
        rep, cov_index = np.arange(n, dtype=np.intp), np.arange(n, dtype=np.intp)
    u = len(rep)
    state = spec.reset(n)
    if u != n:
        state.P = state.P[:u]
    rows = RowMap.from_index(cov_index, u)
    # time-major buffers (cheap per-frame writes); returned as (N, T, …) views
    xs = np.empty((t, n, d))
    xps = np.empty((t, n, d))
    Ps = np.empty((t, u, d, d))
    Pps = np.empty((t, u, d, d))
    ys = np.empty((t, n, m))
    Ss = np.empty((t, u, m, m))
    ll = np.empty((t, n))
    upd = np.empty((t, n), dtype=bool)
    st = np.empty((t, n), dtype=bool)
    ini = np.empty((t, n), dtype=bool)
    fl = np.empty((t, n), dtype=bool)
    zt = np.moveaxis(z, 1, 0)
    vt = np.moveaxis(valid, 1, 0)
    for k in range(t):
        out = spec_step(spec, state, zt[k], vt[k], rows, rep, checked=True)
        xs[k] = state.x
        Ps[k] = state.P
        xps[k] = out.x_prior
        Pps[k] = out.P_prior
        Ss[k] = out.S
        ys[k] = out.y
        ll[k] = out.loglik
        upd[k] = out.updated
        st[k] = state.started
        ini[k] = out.initialised
        fl[k] = out.flipped
    if not st.all():
        xs[~st] = np.nan
        Ps[~st[:, rep]] = np.nan

    def tm(a: Any) -> Any:  # (T, N, …) buffer → (N, T, …) view
        return np.moveaxis(a, 0, 1)

    return FilterResult(
        x=tm(xs),
        x_prior=tm(xps),
        y=tm(ys),
        loglik=tm(ll),
        updated=tm(upd),
        started=tm(st),
        initialised=tm(ini),
        flipped=tm(fl),
        P_u=tm(Ps),
        P_prior_u=tm(Pps),
        S_u=tm(Ss),
        cov_index=cov_index,
    )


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


def backfill_poses(x: FloatArray, started: BoolArray, spec: KFSpec, fallback: FloatArray) -> FloatArray:
    """Poses (N, T, m) from filtered states, frames before a track starts given the pose at its
    first estimated frame (= the first valid measurement for a measurement-initialised track);
    windows with no valid measurement at all get ``fallback`` (m,)."""
    pose = spec.pose(np.where(started[..., None], x, 0.0))
    n, t = started.shape
    any_st = started.any(axis=1)
    first = np.argmax(started, axis=1)
    first_pose = pose[np.arange(n), first]  # (N, m)
    pre = np.arange(t)[None, :] < first[:, None]
    out = np.where(pre[..., None], first_pose[:, None, :], pose)
    out[~any_st] = fallback
    return np.asarray(out)


def pose_fallback(spec: KFSpec) -> FloatArray:
    """The pose output for a window without any valid measurement: ``H m0`` or zeros."""
    if spec.m0 is not None:
        return spec.pose(spec.m0)
    return np.zeros(spec.meas_dim)
