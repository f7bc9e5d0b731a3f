"""The robust smoother's model and its pose estimates (fitted by :mod:`agents.kalman.robust_fit`).

:class:`RobustSwitches` turns each piece of :mod:`agents.kalman.robust` on or off (the ablation):

* ``ar1`` — AR(1) measurement-error states (coloured detector noise);
* ``heavy_tail`` — the two-state scale mixture of the errors (a tail state shared by the axes);
* ``tail_em`` — with ``heavy_tail``: the tail state estimated by EM over the whole window
  (:func:`~agents.kalman.tail_hmm.tail_posterior` on the smoothed residuals, the smoother re-run
  with the posterior weights, :data:`EM_ITERS` times); off, or in the causal filter: estimated
  inside the forward pass from the innovations (IRLS weights, :func:`~agents.kalman.robust.axis_filter`);
* ``motion`` — ``"ca"``: constant acceleration for x, y, z and constant yaw rate, ``"cv"``:
  constant velocity and a yaw random walk (the plain model's), ``"cv-yaw-rate"``: constant
  velocity and constant yaw rate (:data:`MOTIONS`);
* ``prior_mix`` — the smoother averages, per window and axis, over three motion priors
  ``q / f, q, q · f`` weighted by their likelihoods of the window (Bayesian averaging over the
  prior's scale; ``f = q_spread`` fitted per axis from 1, 2, 4); off: one prior;
* ``bias`` — depth-dependent relative depth bias removed at the estimated depth,
  ``z ← ẑ / (1 + b(z̄))``;
* ``yaw_clean`` — flips and yaw outliers resolved by consistency with the neighbouring frames
  (:func:`~agents.kalman.robust.clean_yaw`) before smoothing; off: AB3DMOT's flip turn.

Every switch off is the plain model-based smoother with the scenario's fitted CV noise
(:class:`~agents.kalman.robust.PlainR`: identical to ``rts-cv-tuned`` / ``kf-cv-tuned``).

Estimates run two passes (``1 + EM_ITERS`` with the EM): the error stds are read at the measured
depth first, then at the smoothed depth; with ``T_world_cam`` the smoother runs in the world
frame (:class:`WorldMap`), the error model staying in the camera frame.

The oracle (:mod:`agents.kalman.oracle`) passes the detector's true per-frame error model
through ``known`` (:class:`KnownErrors`) instead of the fitted one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from agents.inputs import check_windows
from agents.kalman.models import KFNoise
from agents.kalman.robust import AxisResult, PlainR, TailModel, axis_filter, clean_yaw, motion_blocks
from agents.kalman.tail_hmm import tail_posterior
from kalpose_env.ego import relative_to_first, yaw_to_world
from kalpose_env.geometry import POSE_DIM, YAW, Z, wrap_angle

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
#: Default white share of the error variance (the fit picks one per axis).
_WHITE: Final[float] = 0.1
#: Motion priors: the polynomial order of each axis (x, y, z, yaw).
MOTIONS: Final[dict[str, tuple[int, ...]]] = {
    "cv": (1, 1, 1, 0),
    "cv-yaw-rate": (1, 1, 1, 1),
    "ca": (2, 2, 2, 1),
}
#: E-steps of the tail-state EM (each followed by a smoother pass; a third changes ARED < 0.1 %).
EM_ITERS: Final[int] = 2


@dataclass(frozen=True)
class RobustSwitches:
    """Which pieces are on (module docstring)."""

    ar1: bool = True
    heavy_tail: bool = True
    tail_em: bool = True
    motion: str = "cv"
    prior_mix: bool = True
    bias: bool = True
    yaw_clean: bool = True

    @property
    def plain(self) -> bool:
        on = self.ar1 or self.heavy_tail or self.prior_mix or self.bias or self.yaw_clean
        return not on and self.motion == "cv"

    def orders(self) -> tuple[int, ...]:
        if self.motion not in MOTIONS:
            raise ValueError(f"unknown motion {self.motion!r}; valid: {', '.join(MOTIONS)}")
        return MOTIONS[self.motion]


@dataclass(frozen=True)
class RobustModel:
    """A fitted robust smoother. Profiles are values at the depth-bin centres.

    ``sigma`` (4, B): core error std per axis (x, y in m; z relative to depth; yaw in rad),
    ``bias`` (B,): relative depth bias, ``rho`` (4,), ``q`` (4,) process noise, ``init_var``
    (4, 2) prior variance of (velocity, acceleration), ``tail``; ``plain`` the CV noise of the
    every-switch-off model.
    """

    switches: RobustSwitches
    centres: FloatArray
    sigma: FloatArray
    bias: FloatArray
    rho: FloatArray
    q: FloatArray
    init_var: FloatArray
    tail: TailModel
    plain: KFNoise | None = None
    info: dict[str, Any] = field(default_factory=dict)
    #: White share ``f_w`` (4,) of each axis's error variance (the rest is the AR(1) part).
    white: FloatArray | float = _WHITE
    #: Per axis, the smoother averages over the motion priors ``q / spread``, ``q``, ``q · spread``
    #: (:func:`_prior_mix`); 1: one prior.
    q_spread: FloatArray | float = 1.0

    def sigma_at(self, depth: FloatArray) -> FloatArray:
        """(…, 4) absolute error stds at depths (…): z's relative std times the depth."""
        d = np.clip(np.nan_to_num(depth, nan=20.0), 1.0, None)
        out = np.stack([np.interp(d, self.centres, self.sigma[a]) for a in range(POSE_DIM)], axis=-1)
        out[..., Z] *= d
        return out

    def bias_at(self, depth: FloatArray) -> FloatArray:
        return np.interp(np.clip(np.nan_to_num(depth, nan=20.0), 1.0, None), self.centres, self.bias)


@dataclass(frozen=True)
class KnownErrors:
    """The detector's true error model and hidden per-frame states (:mod:`agents.kalman.oracle`).

    ``error_model(pose (N, T, 4), box_height, fx, error_scale) -> (mean, std)`` (N, T, 4) is
    the detector's per-axis error mean (bias) and std at a pose
    (:meth:`~kalpose_env.detectors.MonoDetector.error_model`), evaluated at the *estimated* pose;
    ``error_scale`` (N, T) the frame's error multiplier (occlusion, truncation and the heavy-tail
    state), ``yaw_offset`` (N, T) the flip / outlier offset, ``fx`` and ``box_height`` (N, T) the
    camera's focal length and the box height the model needs; ``rho`` the true AR(1) coefficient
    of every axis.
    """

    error_model: Callable[..., tuple[FloatArray, FloatArray]]
    error_scale: FloatArray
    yaw_offset: FloatArray
    fx: FloatArray
    box_height: FloatArray
    rho: float


#: The oracle's white share of the error variance: the detector's errors are pure AR(1); a tiny
#: white part keeps every innovation variance positive.
_ORACLE_WHITE: Final[float] = 1e-4


def _ffill(a: FloatArray, ok: BoolArray) -> FloatArray:
    """Along T: values where ``ok``, else the last (or, before the first, the next) ok value."""
    t = ok.shape[1]
    idx = np.where(ok, np.arange(t), 0)
    idx = np.maximum.accumulate(idx, axis=1)
    first = np.argmax(ok, axis=1)
    idx = np.where(np.arange(t)[None, :] < first[:, None], first[:, None], idx)
    return np.take_along_axis(a, idx, axis=1)


def estimate_robust(
    model: RobustModel,
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    *,
    smoother: bool = True,
    known: KnownErrors | None = None,
    T_world_cam: npt.ArrayLike | None = None,
    scale: npt.ArrayLike | None = None,
) -> FloatArray:
    """Poses (N, T, 4) of the robust smoother (``smoother=False``: the causal filter).

    ``T_world_cam`` (N, T, 4, 4): filter in the world frame of each window's first camera
    (:class:`WorldMap`: the ego motion removed from the motion prior); the error model — bias,
    stds, tail residuals — stays in the camera frame, where the detector errs, and the poses come
    back in the camera frame.

    ``scale`` (N, T): a per-frame multiplier of the fitted error stds (every axis), e.g. a learned
    error model's (:mod:`agents.hybrid.noise`); the tail EM then works on errors normalised by
    the scaled stds. Not with ``known`` (the oracle has its own scales) nor the plain model."""
    z, valid = check_windows(meas, detected)
    ext: FloatArray | None = None
    if scale is not None:
        ext = np.asarray(scale, dtype=np.float64)
        if ext.shape != valid.shape or not np.all(np.isfinite(ext)) or np.any(ext <= 0):
            raise ValueError(f"scale must be positive and finite with shape {valid.shape}, got {ext.shape}")
    sw = model.switches
    if T_world_cam is not None and sw.plain and known is None:
        raise ValueError("the plain model (every switch off) runs in the camera frame only")
    if ext is not None and (known is not None or sw.plain):
        raise ValueError("scale needs a robust model (not the plain one) and no known errors")
    if sw.plain and known is None:
        assert model.plain is not None
        nz = model.plain
        F, Q, _ = motion_blocks((1, 1, 1, 0), np.asarray(nz.q_std), None)
        iv = np.ones((POSE_DIM, 2))
        iv[:3, 1] = np.asarray(nz.init_vel_std[:3]) ** 2
        res0 = axis_filter(
            z,
            np.repeat(valid[..., None], POSE_DIM, axis=2),
            F,
            Q,
            iv,
            plain=PlainR(np.asarray(nz.r_std), np.asarray(nz.r_depth)),
            wrap_yaw=True,
            heading_flip=True,
            smoother=smoother,
        )
        return _poses(res0.xs if smoother else res0.x, res0.started, smoother)
    v4 = np.repeat(valid[..., None], POSE_DIM, axis=2)
    zc = z.copy()
    # yaw: flips and outliers
    if known is not None:
        zc[..., YAW] = np.unwrap(np.where(valid, wrap_angle(z[..., YAW] - known.yaw_offset), 0.0), axis=1)
        zc[..., YAW] = _ffill(zc[..., YAW], valid)
        zc[..., YAW] = np.unwrap(zc[..., YAW], axis=1)
        wrap_yaw, flip = False, False
    elif sw.yaw_clean:
        yc, good, _ = clean_yaw(z[..., YAW], valid, causal=not smoother)
        zc[..., YAW] = yc
        v4[..., YAW] = good
        wrap_yaw, flip = False, False
    else:
        wrap_yaw, flip = True, True
    world = None if T_world_cam is None else WorldMap.from_poses(T_world_cam, zc[..., YAW], valid)
    orders = sw.orders()
    F, Q, s = motion_blocks(orders, model.q, model.rho if (sw.ar1 or known is not None) else None)
    iv = np.ones((POSE_DIM, s))
    for a, p in enumerate(orders):
        for j in range(1, p + 1):
            iv[a, j] = model.init_var[a, j - 1]
    ar = sw.ar1 or known is not None
    depth = np.where(valid, z[..., Z], np.nan)
    depth = _ffill(np.nan_to_num(depth, nan=20.0), valid)
    res: AxisResult | None = None
    pose = np.stack([_ffill(np.where(valid, z[..., a], 0.0), valid) for a in range(3)], axis=-1)
    pose[..., Z] = depth
    em = known is None and sw.heavy_tail and sw.tail_em and smoother
    mult: FloatArray | None = None
    n_pass = 1 + EM_ITERS if em else 2
    for k in range(n_pass):
        zz = zc.copy()
        if known is not None:
            at = np.concatenate([pose, np.zeros_like(pose[..., :1])], axis=-1)
            mean, sig = known.error_model(at, known.box_height, known.fx, known.error_scale)
            zz[..., :3] = z[..., :3] - mean[..., :3]
            white: FloatArray | float = _ORACLE_WHITE
        else:
            if sw.bias:
                zz[..., Z] = z[..., Z] / (1.0 + model.bias_at(depth))
            sig = model.sigma_at(depth)
            if ext is not None:
                sig = sig * ext[..., None]
            if mult is not None:
                sig = sig * mult[..., None]
            white = model.white if ar else 1.0
        zf = zz if world is None else world.to_world(zz)
        sf = sig if world is None else world.std(sig)
        if ar:
            c = sf * np.sqrt(1.0 - white)
            r = sf**2 * white
        else:
            c, r = None, sf**2
        tail = model.tail if (sw.heavy_tail and known is None and not em) else None
        res = axis_filter(
            zf,
            v4,
            F,
            Q,
            iv,
            c=c,
            r=r,
            ar=ar,
            tail=tail,
            wrap_yaw=wrap_yaw,
            heading_flip=flip,
            smoother=smoother,
        )
        spread = np.broadcast_to(np.asarray(model.q_spread, dtype=np.float64), (POSE_DIM,))
        if k == n_pass - 1 and smoother and np.any(spread > 1.0):
            res = _prior_mix(res, spread, orders, model, zf, v4, iv, c, r, ar, wrap_yaw, flip)
        xs = res.xs if smoother else res.x
        assert xs is not None
        est = xs[..., 0] if world is None else world.to_camera(xs[..., 0])
        depth = np.where(res.started[..., Z], np.clip(est[..., Z], 1.0, None), depth)
        pose = np.where(res.started[..., :3], est[..., :3], pose)
        pose[..., Z] = depth
        if em and k < EM_ITERS:  # E-step: tail posteriors from the residuals at the new depth
            zr = zz.copy()
            if sw.bias:
                zr[..., Z] = z[..., Z] / (1.0 + model.bias_at(depth))
            resid = zr - est
            sd = model.sigma_at(depth) if ext is None else model.sigma_at(depth) * ext[..., None]
            post = tail_posterior(resid, sd, v4, model.rho, model.tail)
            mult = 1.0 / np.sqrt((1.0 - post) + post / model.tail.scale**2)
    assert res is not None
    out = _poses(res.xs if smoother else res.x, res.started, smoother)
    if world is None:
        return out
    out = world.to_camera(out)
    out[..., YAW] = wrap_angle(out[..., YAW])
    has: BoolArray = np.any(res.started, axis=1)  # (N, 4): axes never started stay 0
    return np.where(has[:, None, :], out, 0.0)


@dataclass(frozen=True)
class WorldMap:
    """Camera-frame poses of N windows ↔ the world frame of each window's first camera.

    ``A`` (N, T, 3, 3), ``t`` (N, T, 3): the camera of frame k in the frame-0 camera
    (:func:`~kalpose_env.ego.relative_to_first`); ``dyaw`` (N, T) the yaw it adds
    (:func:`~kalpose_env.ego.yaw_to_world` at the measured yaw: a turn about the vertical adds
    the same to every heading). Positions ``p_w = A p + t`` (back: ``A⁻¹ (p_w − t)``; the
    recorded ego rotations are not exactly orthonormal), yaw ``θ_w = θ + dyaw`` (continuous in,
    continuous out). A camera-frame error std becomes ``sqrt(diag(A diag(σ²) Aᵀ))`` per
    world axis (the per-axis smoother drops the correlations a rotation adds: the ego turns a
    few degrees within a window)."""

    A: FloatArray
    t: FloatArray
    dyaw: FloatArray
    A_inv: FloatArray

    @classmethod
    def from_poses(cls, T_world_cam: npt.ArrayLike, yaw: FloatArray, valid: BoolArray) -> WorldMap:
        rel = relative_to_first(T_world_cam)
        if rel.shape[:2] != yaw.shape:
            raise ValueError(f"T_world_cam must have shape {(*yaw.shape, 4, 4)}, got {rel.shape}")
        th = np.where(valid, yaw, 0.0)
        dyaw = np.asarray(wrap_angle(yaw_to_world(th, rel) - th), dtype=np.float64)
        A = rel[..., :3, :3]
        return cls(A, rel[..., :3, 3], dyaw, np.asarray(np.linalg.inv(A), dtype=np.float64))

    def to_world(self, pose: FloatArray) -> FloatArray:
        out = np.empty_like(pose)
        out[..., :3] = np.einsum("ntij,ntj->nti", self.A, pose[..., :3]) + self.t
        out[..., YAW] = pose[..., YAW] + self.dyaw
        return out

    def to_camera(self, pose_w: FloatArray) -> FloatArray:
        out = np.empty_like(pose_w)
        out[..., :3] = np.einsum("ntij,ntj->nti", self.A_inv, pose_w[..., :3] - self.t)
        out[..., YAW] = pose_w[..., YAW] - self.dyaw
        return out

    def std(self, sigma: FloatArray) -> FloatArray:
        out = sigma.copy()
        out[..., :3] = np.sqrt(np.einsum("ntij,ntj->nti", self.A**2, sigma[..., :3] ** 2))
        return out


def _prior_mix(
    res: AxisResult,
    spread: FloatArray,
    orders: tuple[int, ...],
    model: RobustModel,
    zz: FloatArray,
    v4: BoolArray,
    iv: FloatArray,
    c: FloatArray | None,
    r: FloatArray,
    ar: bool,
    wrap_yaw: bool,
    flip: bool,
) -> AxisResult:
    """The smoothed means averaged over motion priors ``q · spread^j`` (j = −1, 0, 1; ``res`` is
    j = 0), each weighted per window and axis by its likelihood ``exp(ℓ_j)`` of the window's
    measurements (equal prior weights): Bayesian averaging over the prior's scale, so a window
    of a braking or turning car takes a looser prior and a steady one a stiffer one. A wrapped
    yaw (no clean-up) is not averaged."""
    assert res.xs is not None
    runs = [res]
    for j in (-1.0, 1.0):
        F, Q, _ = motion_blocks(orders, model.q * spread**j, model.rho if ar else None)
        runs.append(
            axis_filter(
                zz, v4, F, Q, iv, c=c, r=r, ar=ar, wrap_yaw=wrap_yaw, heading_flip=flip, smoother=True
            )
        )
    ll = np.stack([x.loglik for x in runs])  # (3, N, 4)
    w = np.exp(ll - ll.max(axis=0, keepdims=True))
    w = w / w.sum(axis=0, keepdims=True)
    if wrap_yaw:
        w[:, :, YAW] = np.array([1.0, 0.0, 0.0])[:, None]
    xs = sum(w[i][:, None, :, None] * x.xs for i, x in enumerate(runs) if x.xs is not None)
    return replace(res, xs=np.asarray(xs))


def _poses(x: FloatArray | None, started: BoolArray, smoother: bool) -> FloatArray:
    """Poses (N, T, 4) from per-axis means: position states, yaw wrapped; frames before an axis
    starts take its first estimate (filter) or the backward prediction (smoother); axes never
    started give 0."""
    assert x is not None
    pose = x[..., 0].copy()
    n, t, _ = pose.shape
    if not smoother:
        for a in range(POSE_DIM):
            st = started[..., a]
            has = st.any(1)
            first = np.argmax(st, axis=1)
            fp = pose[np.arange(n), first, a]
            pre = np.arange(t)[None, :] < first[:, None]
            pose[..., a] = np.where(pre, fp[:, None], pose[..., a])
            pose[~has, :, a] = 0.0
    else:
        for a in range(POSE_DIM):
            has = started[..., a].any(1)
            pose[~has, :, a] = 0.0
    pose[..., YAW] = wrap_angle(pose[..., YAW])
    return np.nan_to_num(pose)
