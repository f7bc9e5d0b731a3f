"""The filter specification :class:`KFSpec` (validated F, H, Q, R, prior, angle options) and the
recursive state :class:`KFState` of N tracks.

A :class:`KFSpec` bundles everything a linear KF over the pose needs: the model matrices (R fixed
or depth-dependent), either an exact prior ``m0, P0`` or the rule that initialises a track from
its first valid measurement, and the angle handling (yaw wrapping, heading-flip correction). It
is checked once at construction, so the filters never re-validate it. A :class:`KFState` holds
what the recursion carries from frame to frame; :meth:`KFSpec.reset` makes the state before the
first frame. The recursion itself is :func:`agents.kalman.filter.spec_step`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from agents.kalman.flip import FLIP_MODES, FlipMode
from agents.kalman.linalg import check_psd, selection_dim
from kalpose_env.geometry import YAW, Z

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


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
            before that frame (see :attr:`agents.kalman.filter.FilterResult.started`).
        init_std: (d - m,) prior std of the non-measured states (velocities, accelerations)
            at initialisation from a measurement.
        wrap_yaw: wrap the yaw innovation and re-wrap the yaw state (:mod:`agents.kalman.equations`).
        heading_flip, flip_mode: the heading-flip correction (:mod:`agents.kalman.flip`).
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
            if selection_dim(H) is None:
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
    measurements, not on their values; :func:`~agents.kalman.filter.kf_filter` then keeps one
    covariance per distinct pattern (U ≤ N) and ``cov_index`` (N,) maps a track to its row of ``P``.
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
