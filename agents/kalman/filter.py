"""The Kalman filter over a :class:`~agents.kalman.spec.KFSpec`: one frame for N tracks
(:func:`spec_step`) and whole windows (:func:`kf_filter` → :class:`FilterResult`).

:func:`spec_step` is the one recursion that both the batched filter and the step-by-step agents
call. Per frame, for tracks that have started: predict ``x⁻ = F x``, ``P⁻ = F P Fᵀ + Q`` (skipped
while ``fresh``), then update where a valid measurement was detected (the equations of
:mod:`agents.kalman.equations`, R evaluated at the predicted depth when depth-dependent). A track
without an estimate yet is initialised from its first valid measurement
(:meth:`~agents.kalman.spec.KFSpec.init_from`).

:func:`kf_filter` loops over the T frames only; every frame is vectorised over the N windows.
With a fixed R the covariances depend only on each window's pattern of valid measurements, so
they are computed once per distinct pattern and shared (exact, and much faster on many windows).

**Another frame than the detector's** (the world frame of :mod:`agents.frame`): the measurement
noise is a property of the detector, in the camera frame. Given the camera's pose in the filter's
frame at every frame (``T_filter_cam``), :class:`MeasurementFrame` evaluates a depth-dependent R at
the *camera* depth of the prediction and moves it into the filter's frame, ``R_f = J R(z_cam) Jᵀ``
(``J`` the pose Jacobian, :func:`kalpose_env.ego.pose_jacobian`); an initialisation from a
measurement uses the same ``R_f``. Covariances are then per window (never shared).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import numpy.typing as npt

from agents.inputs import check_windows
from agents.kalman.equations import kf_gain, kf_mean_update
from agents.kalman.linalg import RowMap
from agents.kalman.spec import KFSpec, KFState
from kalpose_env.ego import check_poses, invert_poses, pose_jacobian
from kalpose_env.geometry import POSE_DIM, Z, wrap_angle

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class MeasurementFrame:
    """Where the detector's camera is, for N tracks at one frame, when the filter runs in another
    frame (module docstring).

    ``J`` (N, m, m): Jacobian of the camera → filter map of a measurement (``R_f = J R Jᵀ``);
    ``depth`` (N, m + 1): the camera depth of a filter-frame measurement vector ``h`` (N, m) is
    ``depth[:, :m] · h + depth[:, m]``.
    """

    J: FloatArray
    depth: FloatArray

    @classmethod
    def from_poses(cls, T_filter_cam: npt.ArrayLike) -> MeasurementFrame:
        """From the camera poses (..., 4, 4) in the filter's frame, for pose measurements
        ``[x, y, z, yaw]`` (``m = 4``)."""
        T = check_poses(T_filter_cam, "T_filter_cam")
        inv = invert_poses(T)
        depth = np.zeros((*T.shape[:-2], POSE_DIM + 1))
        depth[..., :3] = inv[..., Z, :3]
        depth[..., POSE_DIM] = inv[..., Z, 3]
        return cls(pose_jacobian(T), depth)

    def at(self, index: Any) -> MeasurementFrame:
        """The rows selected by ``index`` (for (N, T, …) arrays, frame k: ``(slice(None), k)``)."""
        return MeasurementFrame(self.J[index], self.depth[index])

    def noise(self, spec: KFSpec, h: FloatArray) -> FloatArray:
        """``J R(z_cam) Jᵀ`` (N, m, m) for filter-frame measurement vectors ``h`` (N, m)."""
        m = self.J.shape[-1]
        z_cam = np.einsum("nm,nm->n", self.depth[:, :m], h) + self.depth[:, m]
        R = spec.R_at(z_cam)
        return np.asarray(self.J @ R @ np.swapaxes(self.J, -1, -2))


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
    frame: MeasurementFrame | None = None,
) -> StepOutput:
    """Advance N tracks by one frame in place (the one recursion of filter and agents).

    Started tracks predict (unless ``fresh``) and update where ``detected``; tracks not started
    yet are initialised from a valid measurement (:meth:`KFSpec.init_from`), otherwise stay
    without estimate. ``z`` (N, m), ``detected`` (N,) bool (NaN/inf ``z`` rows count as missed;
    ``checked=True`` skips that test when the caller zeroed them already).

    ``rows`` and ``rep`` (U,) share covariances between tracks with the same pattern of valid
    measurements (fixed R only): track n uses ``state.P[rows.index[n]]``, and ``rep[u]`` is one
    track of pattern u. None: U = N, one covariance per track.

    ``frame`` (N rows): the filter runs in another frame than the detector's; R is moved into it
    (:class:`MeasurementFrame`; needs U = N).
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
    if shared and frame is not None:
        raise ValueError("shared covariances need the detector's frame (no measurement frame)")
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
    if frame is not None:
        R = frame.noise(spec, spec.pose(xp))
    else:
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
        if frame is not None:
            m = spec.meas_dim
            Pi[:, :m, :m] = frame.at(init).noise(spec, z[init])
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
    T_filter_cam: npt.ArrayLike | None = None,
) -> FilterResult:
    """Filter N windows at once: ``meas`` (N, T, m), ``detected`` (N, T) → :class:`FilterResult`.

    A Python loop over the T frames calls :func:`spec_step`; every frame is vectorised over
    the N windows. NaN/inf measurement entries are treated as missed detections.

    ``share_cov`` (default: whenever R is fixed) runs the covariance recursion once per distinct
    pattern of valid measurements instead of once per window — exact, because with fixed F, Q,
    H, R the covariances P, P⁻, S and the gains K do not depend on the measured values (heading
    flips and angle wrapping change only means). A depth-dependent R makes them data-dependent.

    ``T_filter_cam`` (N, T, 4, 4): the measurements are poses in another frame than the camera
    that detected them, with the camera's pose in that frame per frame; R is moved into it
    (:class:`MeasurementFrame`, module docstring). Covariances are then per window.
    """
    z, valid = check_windows(meas, detected, spec.meas_dim)
    n, t, m = z.shape
    d = spec.state_dim
    frames = None
    if T_filter_cam is not None:
        frames = MeasurementFrame.from_poses(T_filter_cam)
        if frames.J.shape != (n, t, m, m):
            raise ValueError(f"T_filter_cam must have shape ({n}, {t}, 4, 4) for pose measurements")
    share = (spec.r_depth is None and frames is None) if share_cov is None else bool(share_cov)
    if share and spec.r_depth is not None:
        raise ValueError("share_cov=True needs a fixed R (no r_depth)")
    if share and frames is not None:
        raise ValueError("share_cov=True needs the detector's frame (no T_filter_cam)")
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
        fk = None if frames is None else frames.at((slice(None), k))
        out = spec_step(spec, state, zt[k], vt[k], rows, rep, checked=True, frame=fk)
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
