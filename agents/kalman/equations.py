"""The Kalman equations in batched form: one predict, one update, one cycle over N tracks.

Every function works on a leading batch axis N (the windows, or the vectorised envs). Textbook
symbols (filterpy's): state ``x`` (N, d), covariance ``P`` (N, d, d), transition ``F`` (d, d) or
(N, d, d), process noise ``Q`` (d, d) or (N, d, d), measurement matrix ``H`` (m, d), measurement
noise ``R`` (m, m) or (N, m, m), measurement ``z`` (N, m), gain ``K`` (N, d, m).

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

The update is computed in two halves that callers may use on their own: :func:`kf_gain` (S, K
and P, which do not depend on the measured values) and :func:`kf_mean_update` (y, x and ℓ).

Where the detector missed (or a measurement entry is NaN/inf) the update is skipped: x = x⁻,
P = P⁻, ℓ = 0. With ``wrap_yaw`` the yaw state is re-wrapped after predict and update. With
``heading_flip`` a prediction whose yaw differs from the measured yaw by more than π/2 is first
turned by π, or the measurement is turned instead (:mod:`agents.kalman.flip`).

:func:`kf_step` is one predict → update cycle, the building block of step-by-step users (the RL
noise tuner). The filter over a :class:`~agents.kalman.spec.KFSpec` and whole windows is in
:mod:`agents.kalman.filter`, the RTS smoother in :mod:`agents.kalman.smoother`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from agents.kalman.flip import FlipMode, correct_heading_flip
from agents.kalman.linalg import RowMap, chol_inv, selection_dim
from kalpose_env.geometry import YAW, wrap_angle

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
LOG_2PI: Final[float] = float(np.log(2.0 * np.pi))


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
    sel = selection_dim(H)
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
        x_prior, z, flipped = correct_heading_flip(x, z, det, flip_mode=flip_mode, yaw_index=yaw_index)
    Hx = x_prior[:, :m] if selection_dim(H) is not None else x_prior @ H.T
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
        heading_flip: AB3DMOT's correction when |wrap(z_yaw − x⁻_yaw)| > π/2 (:mod:`agents.kalman.flip`).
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
