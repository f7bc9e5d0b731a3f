"""Detector models: turn ground-truth tracks into noisy per-frame measurements.

Every detector maps one :class:`~kalpose_env.tracks.Track` to ``(meas, detected)``: ``meas`` (L, 4)
is the detected pose [x, y, z, yaw] per frame (0 where missed) and ``detected`` (L,) the mask.
Randomness is per track, from ``numpy.random.SeedSequence([seed, sequence, track_id, first_frame,
tag])``, so a track gets the same measurements whatever subset of tracks is built with it.

* ``gaussian`` — fixed per-axis additive Gaussian noise, every frame detected (the
  linear-gaussian source's measurement model).
* ``mono`` — a monocular 3D detector calibrated to real errors (``mono_detector_stats.md``).
* ``file`` — real detections read from KITTI tracking result files (:mod:`kalpose_env.kitti`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import ClassVar, Protocol

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import POSE_DIM, YAW, wrap_angle
from kalpose_env.tracks import Track

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Detection = tuple[FloatArray, BoolArray]


def track_rng(seed: int, track: Track, tag: int) -> np.random.Generator:
    """The generator of one track for one purpose (``tag``), independent of every other track."""
    ss = np.random.SeedSequence(
        [int(seed), int(track.sequence), int(track.track_id) + 1, int(track.frames[0]), int(tag)]
    )
    return np.random.default_rng(ss)


class Detector(Protocol):
    """Anything that measures a list of tracks."""

    @property
    def name(self) -> str:
        """Short name of the model (``gaussian``, ``mono``, ``file``)."""
        ...

    def detect(self, tracks: Sequence[Track], seed: int) -> list[Detection]:
        """Return ``(meas (L,4), detected (L,))`` for every track, in order."""
        ...


@dataclass(frozen=True)
class GaussianDetector:
    """Additive white Gaussian noise ``v ~ N(0, diag(std²))`` on [x, y, z, yaw]; never misses.

    ``z_k = r_k + v_k``. The yaw measurement is wrapped to [-π, π) unless ``wrap_yaw`` is False
    (the linear-gaussian source keeps angles unwrapped so the model stays exactly linear).
    """

    std: tuple[float, float, float, float] = (0.3, 0.1, 1.0, 0.05)
    wrap_yaw: bool = True
    name: str = "gaussian"
    TAG = 11

    def detect(self, tracks: Sequence[Track], seed: int) -> list[Detection]:
        out: list[Detection] = []
        std = np.asarray(self.std, dtype=np.float64)
        if std.shape != (POSE_DIM,) or np.any(std < 0) or not np.all(np.isfinite(std)):
            raise ValueError(f"gaussian detector std must be 4 finite non-negative values: {std}")
        for tr in tracks:
            rng = track_rng(seed, tr, self.TAG)
            meas = tr.gt + rng.standard_normal(tr.gt.shape) * std
            if self.wrap_yaw:
                meas[:, YAW] = wrap_angle(meas[:, YAW])
            out.append((meas, np.ones(len(tr), dtype=bool)))
        return out


# --------------------------------------------------------------------------------------------
# mono: a calibrated monocular 3D detector
# --------------------------------------------------------------------------------------------

#: Depth knots (metres) of the piecewise-linear depth profiles of :class:`MonoDetector`.
MONO_DEPTH_KNOTS: tuple[float, ...] = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0)


def ar1_unit(w: FloatArray, rho: float) -> FloatArray:
    """Stationary unit-variance AR(1) processes along axis 0 of white noise ``w`` (L, ...).

    ``e_0 = w_0``, ``e_t = rho e_{t-1} + sqrt(1 - rho²) w_t``, so every ``e_t ~ N(0, 1)`` when
    ``w`` is standard normal and ``corr(e_t, e_{t-1}) = rho``. Computed as a log-depth prefix
    scan (``ceil(log2 L)`` vectorised steps, each multiplying by ``rho^k`` with ``|rho^k| < 1``:
    stable for any length) instead of a Python loop over frames.
    """
    if not -1.0 < rho < 1.0:
        raise ValueError(f"AR(1) coefficient must lie in (-1, 1), got {rho}")
    a = np.array(w, dtype=np.float64, copy=True)
    n = a.shape[0]
    if n <= 1 or rho == 0.0:
        return a
    a[1:] *= np.sqrt(1.0 - rho * rho)
    step, coef = 1, float(rho)
    while step < n:
        a[step:] = a[step:] + coef * a[:-step]
        step *= 2
        coef *= coef
    return a


def renewal_index(keep_uniform: FloatArray, persistence: float) -> npt.NDArray[np.intp]:
    """Index of the last renewal frame of a sticky chain, per frame.

    Frame ``t > 0`` repeats the previous state when ``keep_uniform[t] < persistence`` and renews
    otherwise; frame 0 always renews. ``fresh[renewal_index(...)]`` is then the sticky chain of
    the independent draws ``fresh``: ``s_t = s_{t-1}`` with probability ``λ = persistence``,
    else ``s_t = fresh_t``. Vectorised (a running maximum), no loop over frames.
    """
    n = len(keep_uniform)
    renew = np.asarray(keep_uniform) >= persistence
    if n:
        renew[0] = True
    return np.maximum.accumulate(np.where(renew, np.arange(n), 0))


def _profile(values: Sequence[float], depth: FloatArray) -> FloatArray:
    """Piecewise-linear profile over :data:`MONO_DEPTH_KNOTS`, constant beyond the end knots."""
    return np.interp(depth, MONO_DEPTH_KNOTS, np.asarray(values, dtype=np.float64))


#: Yaw modes of :class:`MonoHidden` (``yaw_mode``).
YAW_CORE, YAW_FLIP, YAW_OUTLIER = 0, 1, 2


@dataclass(frozen=True)
class MonoHidden:
    """The hidden per-frame states of one track's mono measurements (arrays (L,)).

    ``tail`` the heavy-tail state ``s_t = tail_scale``; ``error_scale`` the frame's error
    multiplier ``k_t`` (occlusion × truncation × tail); ``yaw_mode`` :data:`YAW_CORE`,
    :data:`YAW_FLIP` or :data:`YAW_OUTLIER` and ``yaw_offset`` its yaw offset (π, the outlier's
    ``a_t``, or 0); ``fx`` the track's focal length (pixels). Not the unit AR(1) draws ``e_t``:
    knowing them would be knowing the errors themselves.
    """

    tail: BoolArray
    error_scale: FloatArray
    yaw_mode: npt.NDArray[np.int8]
    yaw_offset: FloatArray
    fx: FloatArray


@dataclass(frozen=True)
class MonoDetector:
    r"""A monocular (image-based) 3D car detector, calibrated to real MonoDLE errors on KITTI.

    The defaults reproduce ``data/mono_detector_stats.md`` on the 581 KITTI tracking Car
    tracks (``kalpose calibrate`` / :mod:`kalpose_env.calibration` prints the comparison). For
    frame ``t`` of a track with ground truth ``(x, y, z, θ)``, box height ``h``, occlusion level
    ``o`` and truncation ``τ``, with ``f(z)`` a profile piecewise linear over
    :data:`MONO_DEPTH_KNOTS` (constant beyond its ends):

    **Error scale** — occluded or truncated cars are measured worse, and a heavy-tail state
    ``s_t ∈ {1, tail_scale}`` (stationary ``P(s_t = tail_scale) = tail_prob``) makes every
    continuous error a Gaussian scale mixture (heavy tails: a few % of ``|dz|/z > 0.1``)::

        k_t = occlusion_error_scale[o_t] · (1 + truncation_error_scale · τ_t) · s_t

    **Position** — a relative depth error ``ε_t``, of which the fraction ``γ = ray_coupling``
    also moves the box centre ``c = (x, y − h/2, z)`` along its viewing ray, plus image-plane
    centre noise (``fx`` is the track's focal length)::

        ε_t = depth_bias(z_t) + depth_rel_std(z_t) · k_t · e^z_t
        ẑ_t = z_t (1 + ε_t)
        x̂_t = x_t + γ ε_t x_t         + k_t σ_x(z_t) e^x_t,  σ_x² = lateral_std_m² + (z σ_u/fx)²
        ŷ_t = y_t + γ ε_t (y_t − h_t/2) + k_t σ_y(z_t) e^y_t,  σ_y² = vertical_std_m² + (z σ_v/fx)²

    with ``σ_u = lateral_std_px`` and ``σ_v = vertical_std_px``. ``depth_bias`` carries the
    far-range underestimate (≈ −3 % of z beyond 40 m).

    **Yaw** — a mode ``m_t ∈ {core, flip, outlier}`` with probabilities
    ``(1 − f_t − q_t, f_t, q_t)``, ``f_t = flip_prob · c[o_t]``, ``q_t = outlier_prob · c[o_t]``,
    ``c = yaw_mode_occlusion_scale``::

        θ̂_t = wrap(θ_t + yaw_std · k_t · e^θ_t + π·1[m_t = flip] + a_t·1[m_t = outlier])

    where ``a_t = ±U(outlier_range_deg)`` is drawn when an outlier episode starts and kept for
    the episode.

    **Detection** — per-frame recall::

        p_t = recall_depth(z_t) · recall_occlusion[o_t] · (1 − recall_truncation_drop · τ_t)

    Missed frames have ``detected = False`` and ``meas = 0``.

    **Temporal correlation** — ``e^z, e^x, e^y, e^θ`` are independent stationary unit AR(1)
    processes ``e_t = ρ e_{t−1} + sqrt(1 − ρ²) w_t``, ``e_0 = w_0``, ``ρ = error_correlation``.
    Each discrete state thresholds its own latent *sticky uniform* ``U_t``: ``U_t = U_{t−1}``
    with probability ``λ`` (``state_persistence`` for detection and tail,
    ``yaw_mode_persistence`` for the yaw mode), else a fresh ``U(0, 1)`` draw, and::

        detected_t = [U^d_t < p_t],   s_t = tail_scale iff U^s_t < tail_prob,
        m_t = flip iff U^m_t < f_t,   m_t = outlier iff f_t ≤ U^m_t < f_t + q_t.

    ``U_t`` is uniform at every frame, so every state has exactly its marginal probability at
    every frame even as ``p_t`` changes (e.g. a car becoming truncated), and for a constant
    marginal ``π`` the state is the Markov chain ``P(s_t = j | s_{t−1} = i) = λ·1[i = j] +
    (1 − λ)·π_j``: stationary law ``π``, runs of state ``j`` lasting ``1 / ((1 − λ)(1 − π_j))``
    frames on average.

    Randomness: one ``track_rng(seed, track, MonoDetector.TAG)`` per track, so a track's
    measurements depend only on the seed and the track, never on the other tracks passed.

    Args:
        depth_rel_std: core 1σ of the relative depth error ε at each depth knot.
        depth_bias: mean relative depth error at each depth knot (negative: too near).
        tail_prob: stationary fraction of frames in the heavy-tail state.
        tail_scale: error multiplier in the heavy-tail state.
        ray_coupling: fraction γ ∈ [0, 1] of the relative depth error that also scales x and
            y (1: the error lies along the viewing ray; 0: only z moves). The real median |dx|
            stays ≈ 0.1 m at every depth, which only a weak coupling reproduces.
        lateral_std_m: metric floor of the lateral (x) centre noise, metres.
        lateral_std_px: lateral centre noise in pixels (scaled by z / fx).
        vertical_std_m: metric floor of the vertical (y) centre noise, metres.
        vertical_std_px: vertical centre noise in pixels (scaled by z / fx).
        yaw_std: core 1σ of the yaw error, radians.
        flip_prob: stationary fraction of heading flips (θ + π) of an unoccluded car.
        outlier_prob: stationary fraction of yaw outliers with |Δθ| in ``outlier_range_deg``
            of an unoccluded car.
        outlier_range_deg: (low, high) range of the outliers' |Δθ|, degrees.
        yaw_mode_occlusion_scale: multiplier of ``flip_prob`` and ``outlier_prob`` per
            occlusion level 0, 1, 2, 3 (an occluded car's heading is more ambiguous).
        occlusion_error_scale: error multiplier per KITTI occlusion level 0, 1, 2, 3.
        truncation_error_scale: extra relative error per unit of truncation.
        recall_depth: detection probability of a visible, untruncated car at each depth knot.
        recall_occlusion: recall multiplier per occlusion level 0, 1, 2, 3.
        recall_truncation_drop: recall lost per unit of truncation (1: a fully truncated car is
            never detected).
        error_correlation: AR(1) coefficient ρ ∈ (−1, 1) of the continuous errors; 0 gives
            errors independent from frame to frame.
        state_persistence: probability λ ∈ [0, 1) that the detection and tail states repeat
            from the previous frame; 0 gives independent frames.
        yaw_mode_persistence: the same λ for the yaw mode (flip, outlier); a flip lasts
            ``1/((1 − λ)(1 − flip_prob))`` frames on average (2 at the default).
        name: detector name (``"mono"``).
    """

    depth_rel_std: tuple[float, ...] = (0.070, 0.034, 0.038, 0.040, 0.036, 0.034, 0.036, 0.040)
    depth_bias: tuple[float, ...] = (0.020, 0.008, 0.004, 0.0, -0.015, -0.030, -0.035, -0.040)
    tail_prob: float = 0.07
    tail_scale: float = 2.8
    ray_coupling: float = 0.2
    lateral_std_m: float = 0.115
    lateral_std_px: float = 0.4
    vertical_std_m: float = 0.05
    vertical_std_px: float = 1.3
    yaw_std: float = 0.029
    flip_prob: float = 0.030
    outlier_prob: float = 0.015
    outlier_range_deg: tuple[float, float] = (20.0, 160.0)
    yaw_mode_occlusion_scale: tuple[float, float, float, float] = (1.0, 1.25, 1.5, 1.5)
    occlusion_error_scale: tuple[float, float, float, float] = (1.0, 1.3, 1.8, 2.0)
    truncation_error_scale: float = 1.0
    recall_depth: tuple[float, ...] = (0.85, 0.99, 0.99, 0.97, 0.90, 0.60, 0.35, 0.10)
    recall_occlusion: tuple[float, float, float, float] = (1.0, 0.96, 0.6, 0.3)
    recall_truncation_drop: float = 0.9
    error_correlation: float = 0.7
    state_persistence: float = 0.7
    yaw_mode_persistence: float = 0.5
    name: str = "mono"
    TAG: ClassVar[int] = 23

    def __post_init__(self) -> None:
        # accept lists (JSON / detector_kwargs) but store tuples, so the detector stays hashable
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, list):
                object.__setattr__(self, f.name, tuple(float(x) for x in v))
        n_knots = len(MONO_DEPTH_KNOTS)
        for key in ("depth_rel_std", "depth_bias", "recall_depth"):
            if len(getattr(self, key)) != n_knots:
                raise ValueError(f"{key} needs one value per depth knot ({n_knots} values)")
        for key in ("occlusion_error_scale", "recall_occlusion", "yaw_mode_occlusion_scale"):
            if len(getattr(self, key)) != 4:
                raise ValueError(f"{key} needs one value per occlusion level 0..3")
        if len(self.outlier_range_deg) != 2:
            raise ValueError("outlier_range_deg must be (low, high) in degrees")
        probs = (
            *self.recall_depth,
            *self.recall_occlusion,
            self.tail_prob,
            self.flip_prob,
            self.outlier_prob,
            self.ray_coupling,
            self.recall_truncation_drop,
        )
        if not all(0.0 <= p <= 1.0 for p in probs):
            raise ValueError(
                "recall_*, tail_prob, flip_prob, outlier_prob, ray_coupling and "
                "recall_truncation_drop must lie in [0, 1]"
            )
        if (self.flip_prob + self.outlier_prob) * max(self.yaw_mode_occlusion_scale) > 1.0:
            raise ValueError("(flip_prob + outlier_prob) * max(yaw_mode_occlusion_scale) must not exceed 1")
        if not -1.0 < self.error_correlation < 1.0:
            raise ValueError(f"error_correlation must lie in (-1, 1), got {self.error_correlation}")
        for key in ("state_persistence", "yaw_mode_persistence"):
            if not 0.0 <= getattr(self, key) < 1.0:
                raise ValueError(f"{key} must lie in [0, 1), got {getattr(self, key)}")
        lo, hi = self.outlier_range_deg
        if not 0.0 <= lo <= hi <= 180.0:
            raise ValueError(f"outlier_range_deg must satisfy 0 <= low <= high <= 180: {lo, hi}")
        scales = (
            *self.depth_rel_std,
            *self.occlusion_error_scale,
            *self.yaw_mode_occlusion_scale,
            self.tail_scale,
            self.lateral_std_m,
            self.lateral_std_px,
            self.vertical_std_m,
            self.vertical_std_px,
            self.yaw_std,
            self.truncation_error_scale,
        )
        if not all(np.isfinite(v) and v >= 0.0 for v in scales):
            raise ValueError("noise scales must be finite and non-negative")
        if not all(np.isfinite(self.depth_bias)):
            raise ValueError("depth_bias must be finite")

    def recall(self, depth: FloatArray, occlusion: npt.ArrayLike, truncation: npt.ArrayLike) -> FloatArray:
        """Detection probability ``p_t`` per frame (the marginal of the detection chain)."""
        occ = np.clip(np.asarray(occlusion, dtype=np.int64), 0, 3)
        tau = np.clip(np.asarray(truncation, dtype=np.float64), 0.0, 1.0)
        p = (
            _profile(self.recall_depth, depth)
            * np.asarray(self.recall_occlusion)[occ]
            * (1.0 - self.recall_truncation_drop * tau)
        )
        return np.clip(p, 0.0, 1.0)

    def error_scale(self, occlusion: npt.ArrayLike, truncation: npt.ArrayLike) -> FloatArray:
        """The occlusion/truncation multiplier of every continuous error (``k_t / s_t``)."""
        occ = np.clip(np.asarray(occlusion, dtype=np.int64), 0, 3)
        tau = np.clip(np.asarray(truncation, dtype=np.float64), 0.0, 1.0)
        return np.asarray(self.occlusion_error_scale)[occ] * (1.0 + self.truncation_error_scale * tau)

    def detect_track(self, track: Track, seed: int) -> Detection:
        """``(meas (L, 4), detected (L,))`` of one track (see the class docstring)."""
        meas, detected, _ = self.detect_track_with_states(track, seed)
        return meas, detected

    def hidden_track(self, track: Track, seed: int) -> MonoHidden:
        """The hidden per-frame states behind :meth:`detect_track`'s measurements of this track.

        The same draws in the same order (one shared code path), so these states belong to
        exactly the measurements ``detect_track(track, seed)`` returns. Only the oracle agent
        (``rts-oracle``, :mod:`agents.kalman.oracle`) reads them; no window array holds them.
        """
        return self.detect_track_with_states(track, seed)[2]

    def detect_track_with_states(self, track: Track, seed: int) -> tuple[FloatArray, BoolArray, MonoHidden]:
        """``(meas, detected, hidden states)`` of one track from one set of draws (class docstring):
        :meth:`detect_track` returns the first two, :meth:`hidden_track` the last."""
        n = len(track)
        rng = track_rng(seed, track, self.TAG)
        # every random number of the track, drawn in one fixed order
        w = rng.standard_normal((n, 4))  # white noise of e^z, e^x, e^y, e^θ
        u = rng.random((n, 8))  # fresh and keep uniforms of 3 chains; outlier sign and size
        lam = self.state_persistence
        u_tail = u[renewal_index(u[:, 1], lam), 0]
        mode_idx = renewal_index(u[:, 3], self.yaw_mode_persistence)
        u_mode, u_sign, u_size = u[mode_idx, 2], u[mode_idx, 4], u[mode_idx, 5]
        u_det = u[renewal_index(u[:, 7], lam), 6]

        gt = track.gt
        x, y, z = gt[:, 0], gt[:, 1], gt[:, 2]
        e = ar1_unit(w, self.error_correlation)
        k = self.error_scale(track.occlusion, track.truncation)
        tail = u_tail < self.tail_prob
        k = k * np.where(tail, self.tail_scale, 1.0)

        eps = _profile(self.depth_bias, z) + _profile(self.depth_rel_std, z) * k * e[:, 0]
        ray = self.ray_coupling * eps
        zf = np.abs(z) / float(track.fx)
        sx = np.hypot(self.lateral_std_m, zf * self.lateral_std_px)
        sy = np.hypot(self.vertical_std_m, zf * self.vertical_std_px)
        meas = np.empty((n, POSE_DIM), dtype=np.float64)
        meas[:, 0] = x + ray * x + k * sx * e[:, 1]
        meas[:, 1] = y + ray * (y - 0.5 * track.dims[:, 0]) + k * sy * e[:, 2]
        meas[:, 2] = z * (1.0 + eps)

        lo, hi = np.deg2rad(self.outlier_range_deg)
        outlier = np.where(u_sign < 0.5, -1.0, 1.0) * (lo + (hi - lo) * u_size)
        occ = np.clip(track.occlusion, 0, 3)
        p_flip = self.flip_prob * np.asarray(self.yaw_mode_occlusion_scale)[occ]
        p_out = self.outlier_prob * np.asarray(self.yaw_mode_occlusion_scale)[occ]
        is_flip = u_mode < p_flip
        is_outlier = ~is_flip & (u_mode < p_flip + p_out)
        offset = np.where(is_flip, np.pi, np.where(is_outlier, outlier, 0.0))
        meas[:, YAW] = wrap_angle(gt[:, YAW] + offset + self.yaw_std * k * e[:, 3])

        detected = u_det < self.recall(z, track.occlusion, track.truncation)
        meas[~detected] = 0.0
        hidden = MonoHidden(
            tail=tail,
            error_scale=k,
            yaw_mode=np.where(is_flip, YAW_FLIP, np.where(is_outlier, YAW_OUTLIER, YAW_CORE)).astype(np.int8),
            yaw_offset=offset,
            fx=np.full(n, float(track.fx)),
        )
        return meas, detected, hidden

    def error_model(
        self, pose: npt.ArrayLike, box_height: npt.ArrayLike, fx: npt.ArrayLike, error_scale: npt.ArrayLike
    ) -> tuple[FloatArray, FloatArray]:
        """Mean and std (..., 4) of each axis's measurement error at a pose (..., 4).

        From the class docstring, with ``b = depth_bias(z)``, ``σ_r = depth_rel_std(z)`` and the
        frame's error scale ``k`` (``error_scale``: occlusion, truncation and tail state)::

            mean = (z b,  γ b x,  γ b (y − h/2),  0)
            std  = (z σ_r k,  k sqrt(σ_x² + (γ σ_r x)²),  k sqrt(σ_y² + (γ σ_r (y − h/2))²),  yaw_std k)

        (x and y also carry the ray-coupled share of the depth error; the yaw's flip / outlier
        offset is a mode, not part of this model). Evaluated at an *estimated* pose, this is the
        error model a smoother that knows the detector can use (the true pose is not needed).
        """
        p = np.asarray(pose, dtype=np.float64)
        h = np.asarray(box_height, dtype=np.float64)
        k = np.asarray(error_scale, dtype=np.float64)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        b = _profile(self.depth_bias, z)
        sr = _profile(self.depth_rel_std, z)
        zf = np.abs(z) / np.asarray(fx, dtype=np.float64)
        sx = np.hypot(self.lateral_std_m, zf * self.lateral_std_px)
        sy = np.hypot(self.vertical_std_m, zf * self.vertical_std_px)
        g = self.ray_coupling
        yc = y - 0.5 * h
        mean = np.stack([g * b * x, g * b * yc, z * b, np.zeros_like(z)], axis=-1)
        std = np.stack(
            [
                k * np.hypot(sx, g * sr * x),
                k * np.hypot(sy, g * sr * yc),
                np.abs(z) * sr * k,
                self.yaw_std * k,
            ],
            axis=-1,
        )
        return mean, std

    def detect(self, tracks: Sequence[Track], seed: int) -> list[Detection]:
        """Measure every track independently; see the class docstring for the model."""
        return [self.detect_track(tr, seed) for tr in tracks]
