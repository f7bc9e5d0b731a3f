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
step below performs the same floating-point operations as :func:`agents.kalman.filter.spec_step`).

One frame of the scaled filter (N tracks, state d, measurement m = 4)::

    x⁻ = F x                              (N, d)   independent of the action
    P⁻ = F P Fᵀ + Q ⊙ (σ_q σ_qᵀ)          (N, d, d) σ_q (N, d): per-state std multipliers
    R  = R(x⁻_z) ⊙ (σ_r σ_rᵀ)             (N, m, m)
    S, K, x, P: the usual update (yaw innovation wrapped, heading flip gated)

The *observation* of frame k is computed before the action is chosen, from the measurement z_k
and the filter state after frame k−1, with the **base** noise (so it does not depend on the action
being chosen): normalised innovation ``y_i / √S_ii`` (4), innovation log-std ``½ log S_ii`` (4),
depth (measured, else predicted) / 50 m, detected flag, track-started flag, step fraction
k / (T−1), and ``cos y_θ`` (−1 for a heading flip). A filter may know all of it; none of it is
ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from agents.kalman.agent import make_tuned
from agents.kalman.equations import kf_gain, kf_mean_update
from agents.kalman.flip import correct_heading_flip
from agents.kalman.spec import KFSpec, KFState
from kalpose_env.geometry import POSE_DIM, YAW, Z, angle_diff, wrap_angle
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


@dataclass(frozen=True)
class Probe:
    """Frame k before the action: the action-independent part of predict for N tracks."""

    z: FloatArray  # (N, m) measurement (0 where missed)
    det: BoolArray  # (N,) valid detection
    xp: FloatArray  # (N, d) predicted mean F x (x where no prediction happens)
    FPF: FloatArray  # (N, d, d) F P Fᵀ (P where no prediction happens)
    pm: BoolArray  # (N,) a prediction happens (track started)


class NoiseTuner:
    """A batched KF over ``spec`` whose Q and R are scaled per track and frame by an action.

    Use: ``state = tuner.reset(n)``; per frame ``probe = tuner.probe(state, z, det)``,
    ``obs = tuner.features(state, probe, k, T)``, ``pose = tuner.step(state, probe, action)``.
    """

    def __init__(self, spec: KFSpec, config: TunerConfig | None = None) -> None:
        if spec.has_prior:
            raise ValueError("the tuner's base filter must be initialised from measurements")
        if spec.meas_dim != POSE_DIM:
            raise ValueError(f"the tuner measures the pose ({POSE_DIM},), H has {spec.meas_dim} rows")
        self.spec = spec
        self.config = config or TunerConfig()
        axes = state_axes(spec)
        self._yaw_state = axes == spec.yaw_index  # (d,) states scaled by the yaw components
        self._yaw_meas = np.arange(spec.meas_dim) == spec.yaw_index

    @property
    def action_dim(self) -> int:
        return self.config.action_dim

    def reset(self, n: int) -> KFState:
        """The filter state of ``n`` tracks before their first frame."""
        return self.spec.reset(n)

    def probe(self, state: KFState, z: npt.ArrayLike, detected: npt.ArrayLike) -> Probe:
        """Predict the means of frame k and ``F P Fᵀ`` (no noise yet) for measurements z (N, m)."""
        spec = self.spec
        zz = np.asarray(z, dtype=np.float64)
        det = np.asarray(detected, dtype=bool).reshape(len(zz)) & np.all(np.isfinite(zz), axis=-1)
        zz = np.where(det[:, None], zz, 0.0)
        pm = state.started & ~state.fresh
        xp = state.x @ spec.F.T
        if spec.wrap_yaw:
            xp[:, spec.yaw_index] = wrap_angle(xp[:, spec.yaw_index])
        FPF = spec.F @ state.P @ spec.F.T
        if not pm.all():
            xp = np.where(pm[:, None], xp, state.x)
            FPF = np.where(pm[:, None, None], FPF, state.P)
        return Probe(zz, det, xp, FPF, pm)

    def features(self, state: KFState, probe: Probe, k: npt.ArrayLike, t: int) -> npt.NDArray[np.float32]:
        """Observation (N, OBS_DIM) float32 of frame ``k`` (scalar or (N,)) of ``t`` (module doc)."""
        spec = self.spec
        m = spec.meas_dim
        n = len(probe.z)
        started = state.started
        Pp = np.where(probe.pm[:, None, None], probe.FPF + spec.Q, probe.FPF)
        s_diag = np.diagonal(Pp[:, :m, :m], axis1=-2, axis2=-1) + np.diagonal(
            spec.R_at(probe.xp[:, spec.depth_index]), axis1=-2, axis2=-1
        )
        s_diag = np.maximum(s_diag, 1e-12)
        y = probe.z - probe.xp[:, :m]
        y[:, spec.yaw_index] = angle_diff(probe.z[:, spec.yaw_index], probe.xp[:, spec.yaw_index])
        have = probe.det & started
        nu = np.where(have[:, None], y / np.sqrt(s_diag), 0.0)
        logstd = np.where(started[:, None], 0.5 * np.log(s_diag), 0.0)
        depth = np.where(probe.det, probe.z[:, Z], np.where(started, probe.xp[:, Z], 0.0))
        frac = np.broadcast_to(np.asarray(k, dtype=np.float64), (n,)) / max(t - 1, 1)
        cos_y = np.where(have, np.cos(y[:, YAW]), 1.0)
        out = np.concatenate(
            [
                nu,
                logstd,
                (depth / DEPTH_SCALE)[:, None],
                probe.det[:, None].astype(np.float64),
                started[:, None].astype(np.float64),
                frac[:, None],
                cos_y[:, None],
            ],
            axis=1,
        )
        return np.clip(out, -OBS_CLIP, OBS_CLIP).astype(np.float32)

    def scales(self, action: npt.ArrayLike, n: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per-state Q std multipliers (N, d), per-measurement R std multipliers (N, m) and the
        flip gates (N,) of an action (N, A) (clipped to [-1, 1])."""
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(n, -1), -1.0, 1.0)
        if a.shape[1] != self.action_dim:
            raise ValueError(f"action must have {self.action_dim} components, got {a.shape[1]}")
        s = self.config.action_scale
        e = np.exp(s * a[:, :N_NOISE_ACTIONS])  # exp(0.0) == 1.0 exactly
        q = np.where(self._yaw_state[None, :], e[:, 1:2], e[:, 0:1])
        r = np.where(self._yaw_meas[None, :], e[:, 3:4], e[:, 2:3])
        gate = np.pi / 2 * (1.0 + a[:, N_NOISE_ACTIONS]) if self.config.flip_gate else np.full(n, np.pi / 2)
        return q, r, gate

    def step(self, state: KFState, probe: Probe, action: npt.ArrayLike) -> FloatArray:
        """Finish frame k in place with the noise set by ``action`` (N, A); returns H x (N, m).

        Tracks not started yet (no valid measurement so far) return zeros; the callers substitute
        the first valid measurement of the window (as :class:`~agents.kalman.KalmanAgent` does).
        """
        spec = self.spec
        n = len(probe.z)
        qs, rs, gate = self.scales(action, n)
        z, det, pm = probe.z, probe.det, probe.pm
        started = state.started
        upd = det & started
        init = det & ~started
        Pp = probe.FPF + spec.Q * (qs[:, :, None] * qs[:, None, :])
        if not pm.all():
            Pp = np.where(pm[:, None, None], Pp, state.P)
        rr = rs[:, :, None] * rs[:, None, :]
        R = (spec.R if spec.r_depth is None else spec.R_at(probe.xp[:, spec.depth_index])) * rr
        g = kf_gain(Pp, spec.H, R)
        xp = probe.xp
        yi = spec.yaw_index
        if spec.heading_flip:
            xp, z, _ = correct_heading_flip(xp, z, upd, flip_mode=spec.flip_mode, gate=gate, yaw_index=yi)
        xn, x_prior, _, _, _ = kf_mean_update(
            xp, z, upd, spec.H, g, wrap_yaw=spec.wrap_yaw, heading_flip=False, yaw_index=yi
        )
        if upd.all():
            x, P = xn, g.P
        else:
            x = np.where(upd[:, None], xn, x_prior)
            P = np.where(upd[:, None, None], g.P, Pp)
        if init.any():
            xi, Pi = spec.init_from(z[init])
            if spec.wrap_yaw:
                xi[:, yi] = wrap_angle(xi[:, yi])
            m = spec.meas_dim
            Pi[:, :m, :m] = Pi[:, :m, :m] * rr[init]
            x[init] = xi
            P[init] = Pi
        state.x, state.P = x, P
        state.started = started | init
        state.fresh = np.zeros_like(state.fresh)
        return np.where(state.started[:, None], spec.pose(x), 0.0)
