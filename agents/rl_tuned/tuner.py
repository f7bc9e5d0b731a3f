r"""The noise-tuned Kalman filter that an RL policy drives: observation features and one scaled step.

A model-based KF with *fitted* noise (``kf-cv-tuned``) uses the same Q and R(depth) at every frame.
Here a policy sets, per track and per frame, multiplicative log-scales of the noise:

=========== ========================================================================================
action      meaning (each component in [-1, 1], times ``action_scale`` = a log-scale s)
=========== ========================================================================================
``q_trans`` process noise std of x, y, z and their velocities × e^s   (Q block scaled by e^{2s})
``q_yaw``   process noise std of the yaw × e^s
``r_trans`` measurement noise std of x, y, z × e^s (R block scaled by e^{2s}, also the initial P)
``r_yaw``   measurement noise std of the yaw × e^s
``gate``    (optional) heading-flip gate: flip when |wrap(z_θ − x⁻_θ)| > π/2 · (1 + a), a ∈ [-1, 1]
=========== ========================================================================================

Action 0 gives scale 1 everywhere and gate π/2: exactly the base filter (bit for bit — the scaled
step performs the floating-point operations of :func:`agents.kalman.peraxis.axis_filter`, the
filter ``kf-cv-tuned`` runs).

The filter is per axis (:mod:`agents.kalman.axis_step`): F, Q are block-diagonal over the pose
axes and R is diagonal, so each axis a (its position and derivatives) is its own small filter with
a scalar update. One frame of axis a (translation axes scaled by ``q_trans`` / ``r_trans``, the yaw
axis by ``q_yaw`` / ``r_yaw``; ``e_q = e^{s_q}``, ``e_r = e^{s_r}``)::

    x⁻ = F_a x                      P⁻ = F_a P F_aᵀ + e_q² Q_a       (independent of the action: F P Fᵀ)
    S  = P⁻_00 + e_r² r_a(x⁻_z)     K = P⁻_{:,0} / S                 r_a(z) = (√R_aa + r_depth_a max(z, 0))²
    x  = x⁻ + K y                   P = P⁻ − K P⁻_{0,:}              (yaw innovation wrapped, flip gated)

The *observation* of frame k is computed before the action is chosen, from the measurement z_k
and the filter state after frame k−1, with the **base** noise (so it does not depend on the action
being chosen): normalised innovation ``y_i / √S_ii`` (4), innovation log-std ``½ log S_ii`` (4),
depth (measured, else predicted) / 50 m, detected flag, track-started flag, step fraction
k / (T−1), and ``cos y_θ`` (−1 for a heading flip). A filter may know all of it; none of it is
ground truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from agents.kalman.agent import make_tuned
from agents.kalman.axis_step import AxisProbe, AxisState, AxisStepper, wrap
from agents.kalman.peraxis import axis_blocks
from agents.kalman.spec import KFSpec
from kalpose_env.geometry import POSE_DIM, YAW, Z
from kalpose_env.serial import config_from_dict, config_to_dict

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: Names of the observation features, in order (see the module docstring).
OBS_FEATURES: Final[tuple[str, ...]] = (
    "nu_x",
    "nu_y",
    "nu_z",
    "nu_yaw",
    "logstd_x",
    "logstd_y",
    "logstd_z",
    "logstd_yaw",
    "depth",
    "detected",
    "started",
    "step_fraction",
    "cos_yaw_innovation",
)
OBS_DIM: Final[int] = len(OBS_FEATURES)
#: Observation features are clipped to ±OBS_CLIP (the Box bound of the tuning env).
OBS_CLIP: Final[float] = 10.0
#: Depth normalisation of the depth feature, metres.
DEPTH_SCALE: Final[float] = 50.0
#: Names of the action components (the gate only with ``flip_gate=True``).
ACTION_NAMES: Final[tuple[str, ...]] = ("q_trans", "q_yaw", "r_trans", "r_yaw", "gate")
N_NOISE_ACTIONS: Final[int] = 4
#: Default maximal |log-scale| of a noise std (e² ≈ 7.4× up or down).
DEFAULT_ACTION_SCALE: Final[float] = 2.0


@dataclass(frozen=True)
class TunerConfig:
    """What the action means: ``action_scale`` (log-scale of a std at action ±1) and whether a
    fifth component gates the heading-flip correction."""

    action_scale: float = DEFAULT_ACTION_SCALE
    flip_gate: bool = False

    @property
    def action_dim(self) -> int:
        return N_NOISE_ACTIONS + int(self.flip_gate)

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "RL tuner config") -> TunerConfig:
        return config_from_dict(cls, d, source)


# --------------------------------------------------------------------------------------------
# KFSpec ⇄ JSON (a trained policy stores the exact base filter it was trained on)
# --------------------------------------------------------------------------------------------

_ARRAY_FIELDS: Final[tuple[str, ...]] = ("F", "H", "Q", "R", "r_depth", "init_std")


def spec_to_dict(spec: KFSpec) -> dict[str, Any]:
    """A JSON-ready dict of a measurement-initialised :class:`KFSpec` (floats round-trip exactly)."""
    if spec.has_prior:
        raise ValueError("the tuner's base filter is initialised from measurements (no m0, P0)")
    out: dict[str, Any] = {}
    for name in _ARRAY_FIELDS:
        v = getattr(spec, name)
        out[name] = None if v is None else np.asarray(v).tolist()
    out.update(
        wrap_yaw=spec.wrap_yaw,
        heading_flip=spec.heading_flip,
        flip_mode=spec.flip_mode,
        yaw_index=spec.yaw_index,
        depth_index=spec.depth_index,
    )
    return out


def spec_from_dict(d: dict[str, Any]) -> KFSpec:
    """Inverse of :func:`spec_to_dict` (validated by :class:`KFSpec`)."""
    arrays = {k: None if d.get(k) is None else np.asarray(d[k], dtype=np.float64) for k in _ARRAY_FIELDS}
    return KFSpec(
        F=arrays["F"],  # type: ignore[arg-type]
        H=arrays["H"],  # type: ignore[arg-type]
        Q=arrays["Q"],  # type: ignore[arg-type]
        R=arrays["R"],  # type: ignore[arg-type]
        r_depth=arrays["r_depth"],
        init_std=arrays["init_std"],
        wrap_yaw=bool(d["wrap_yaw"]),
        heading_flip=bool(d["heading_flip"]),
        flip_mode=d["flip_mode"],
        yaw_index=int(d["yaw_index"]),
        depth_index=int(d["depth_index"]),
    )


def tuned_base_spec(scenario: str | None, train: Any = None) -> KFSpec:
    """The base filter of the tuner: ``kf-cv-tuned``'s spec for ``scenario`` (stored fit, else a fit
    on ``train``, else the generic noise with a warning — see :func:`agents.kalman.make_tuned`)."""
    return make_tuned("cv", scenario=scenario, train=train).spec


def state_axes(spec: KFSpec) -> npt.NDArray[np.intp]:
    """Pose axis (0…3) of every state component: the pose comes first, a derivative state feeds
    (through F) the state of its axis one order lower."""
    m, d = spec.meas_dim, spec.state_dim
    axes = np.full(d, -1, dtype=np.intp)
    axes[:m] = np.arange(m)
    for _ in range(d):
        for i in range(m, d):
            if axes[i] < 0:
                feeds = [j for j in range(d) if j != i and spec.F[j, i] != 0 and axes[j] >= 0]
                if feeds:
                    axes[i] = axes[feeds[0]]
    if np.any(axes < 0):
        raise ValueError("cannot assign every state of F to a pose axis")
    return axes


# --------------------------------------------------------------------------------------------
# the tuner
# --------------------------------------------------------------------------------------------

#: What :meth:`NoiseTuner.probe` returns: frame k before the action (the per-axis prediction).
Probe = AxisProbe


class NoiseTuner:
    """A KF over ``spec`` whose Q and R are scaled per track and frame by an action.

    Use: ``state = tuner.reset(n)``; per frame ``probe = tuner.probe(state, z, det)``,
    ``obs = tuner.features(state, probe, k, T)``, ``pose = tuner.step(state, probe, action)``.

    The filter is the exact per-axis one (:class:`~agents.kalman.axis_step.AxisStepper`: four
    independent blocks with a scalar update each), so the base spec must split per axis (every
    KalPose motion model does; ``ValueError`` otherwise). ``reset(n)`` with an integer batches n
    tracks ((N, …) arrays in and out); ``reset(None)`` is one track in plain floats, the
    single-window step of ``KalPoseTuning-v0`` (``z`` (m,), a bool ``detected``, observation
    (OBS_DIM,), action (A,), pose (m,)). An all-zero action is bit for bit the per-axis filter
    of ``kf-cv-tuned`` (:func:`agents.kalman.peraxis.axis_filter`), both ways.
    """

    def __init__(self, spec: KFSpec, config: TunerConfig | None = None) -> None:
        if spec.has_prior:
            raise ValueError("the tuner's base filter must be initialised from measurements")
        if spec.meas_dim != POSE_DIM:
            raise ValueError(f"the tuner measures the pose ({POSE_DIM},), H has {spec.meas_dim} rows")
        self.spec = spec
        self.config = config or TunerConfig()
        blocks = axis_blocks(spec)
        if blocks is None:
            raise ValueError(
                "the tuner's base filter must split into independent per-axis blocks (block-diagonal "
                "F, Q, diagonal R: agents.kalman.peraxis.axis_blocks)"
            )
        axes = state_axes(spec)
        if any(set(axes[blocks.index[a][blocks.index[a] >= 0]]) != {a} for a in range(blocks.axes)):
            raise ValueError("the per-axis blocks of the tuner's base filter do not match its pose axes")
        self.stepper = AxisStepper(spec, blocks)
        #: Action component scaling each axis's Q (q_trans / q_yaw) and R (r_trans / r_yaw).
        self._q_comp = [1 if a == spec.yaw_index else 0 for a in range(POSE_DIM)]
        self._r_comp = [3 if a == spec.yaw_index else 2 for a in range(POSE_DIM)]

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    def reset(self, n: int | None) -> AxisState:
        """The filter state of ``n`` tracks (None: one track in floats) before their first frame."""
        return self.stepper.reset(n)

    def reset_where(self, state: AxisState, mask: BoolArray) -> None:
        """Restart the tracks of ``state`` selected by ``mask`` (N,)."""
        self.stepper.reset_where(state, mask)

    def probe(self, state: AxisState, z: npt.ArrayLike, detected: npt.ArrayLike) -> Probe:
        """Predict the means of frame k and ``F P Fᵀ`` (no noise yet) for measurements z (N, m)
        (one track: (m,) and a bool); a non-finite measurement counts as missed."""
        zz = np.asarray(z, dtype=np.float64)
        if state.n is None:
            flat = zz.reshape(-1)
            det = bool(np.asarray(detected).reshape(-1)[0]) and bool(np.isfinite(flat).all())
            zl = flat.tolist() if det else [0.0] * POSE_DIM
            return self.stepper.probe(state, zl, det)
        det_a = np.asarray(detected, dtype=bool).reshape(len(zz)) & np.all(np.isfinite(zz), axis=-1)
        zz = np.where(det_a[:, None], zz, 0.0)
        return self.stepper.probe(state, [zz[:, a] for a in range(POSE_DIM)], det_a)

    def features(self, state: AxisState, probe: Probe, k: npt.ArrayLike, t: int) -> npt.NDArray[np.float32]:
        """Observation (N, OBS_DIM) float32 of frame ``k`` (scalar or (N,)) of ``t`` (module doc);
        (OBS_DIM,) for a one-track state."""
        started, det = state.started, probe.det
        var = self.stepper.base_variances(probe)
        y = [probe.z[a] - probe.xp[a][0] for a in range(POSE_DIM)]
        y[YAW] = wrap(probe.z[YAW] - probe.xp[YAW][0])
        frac_den = max(t - 1, 1)
        if state.n is None:
            # one track: floats, numpy only for log and cos (the batched path's functions)
            s = [max(v, 1e-12) for v in var]
            have = det and started
            nu = [y[a] / math.sqrt(s[a]) for a in range(POSE_DIM)] if have else [0.0] * POSE_DIM
            logstd = (0.5 * np.log(s)).tolist() if started else [0.0] * POSE_DIM
            dz = probe.z[Z] if det else (probe.xp[Z][0] if started else 0.0)
            cos_y = float(np.cos(y[YAW])) if have else 1.0
            kk = float(np.asarray(k, dtype=np.float64).reshape(-1)[0])
            row = [*nu, *logstd, dz / DEPTH_SCALE, float(det), float(started), kk / frac_den, cos_y]
            lo, hi = -OBS_CLIP, OBS_CLIP
            return np.array([lo if v < lo else hi if v > hi else v for v in row], dtype=np.float32)
        s = [np.maximum(v, 1e-12) for v in var]
        n = len(det)
        have = det & started
        S = np.stack(s, axis=1)
        Y = np.stack(y, axis=1)
        nu_a = np.where(have[:, None], Y / np.sqrt(S), 0.0)
        logstd_a = np.where(started[:, None], 0.5 * np.log(S), 0.0)
        dz_a = np.where(det, probe.z[Z], np.where(started, probe.xp[Z][0], 0.0))
        frac = np.broadcast_to(np.asarray(k, dtype=np.float64), (n,)) / frac_den
        cos_a = np.where(have, np.cos(Y[:, YAW]), 1.0)
        out = np.concatenate(
            [
                nu_a,
                logstd_a,
                (dz_a / DEPTH_SCALE)[:, None],
                det[:, None].astype(np.float64),
                started[:, None].astype(np.float64),
                frac[:, None],
                cos_a[:, None],
            ],
            axis=1,
        )
        return np.clip(out, -OBS_CLIP, OBS_CLIP).astype(np.float32)

    def scales(self, action: npt.ArrayLike, n: int | None) -> tuple[list[Any] | None, list[Any] | None, Any]:
        """Per-axis multipliers of the Q variances and of the R variances (``e^{2 s a}``, floats or
        (N,) arrays) and the flip gate (None: π/2) of an action (N, A) or (A,) (clipped to [-1, 1]);
        for one track an all-zero noise action gives None, None (no multiplier: the same bits)."""
        raw = np.asarray(action, dtype=np.float64).reshape(1 if n is None else n, -1)
        if raw.shape[1] != self.action_dim:
            raise ValueError(f"action must have {self.action_dim} components, got {raw.shape[1]}")
        a = np.minimum(np.maximum(raw, -1.0), 1.0)
        if n is None and not a[0, :N_NOISE_ACTIONS].any() and not self.config.flip_gate:
            return None, None, None  # exp(0) == 1: the base noise itself, no multiplier
        e = np.exp(self.config.action_scale * a[:, :N_NOISE_ACTIONS])  # exp(0.0) == 1.0 exactly
        ee = e * e
        cols: list[Any] = ee[0].tolist() if n is None else [ee[:, c] for c in range(N_NOISE_ACTIONS)]
        q = [cols[c] for c in self._q_comp]
        r = [cols[c] for c in self._r_comp]
        gate: Any = None
        if self.config.flip_gate:
            g = np.pi / 2 * (1.0 + a[:, N_NOISE_ACTIONS])
            gate = float(g[0]) if n is None else g
        return q, r, gate

    def step(self, state: AxisState, probe: Probe, action: npt.ArrayLike) -> Any:
        """Finish frame k in place with the noise set by ``action`` (N, A); returns H x (N, m)
        ((m,) for a one-track state).

        Tracks not started yet (no valid measurement so far) return zeros; the callers substitute
        the first valid measurement of the window (as :class:`~agents.kalman.KalmanAgent` does).
        """
        q, r, gate = self.scales(action, state.n)
        pose = self.stepper.step(state, probe, q, r, gate)
        if state.n is None:
            return np.asarray(pose)
        return np.stack(pose, axis=1)
