"""Motion and noise models over the pose [x, y, z, yaw]: CV / CA per axis, fixed or depth-dependent R.

State layout: the pose first (so ``H = [I_4 | 0]``), then the first derivatives of the axes that
have one, then the second derivatives, each group in pose order. With the default
``yaw_order=0`` (yaw a random walk, as in AB3DMOT):

* CV (``order=1``): ``[x, y, z, yaw, vx, vy, vz]`` (7) — the linear-gaussian source's layout;
* CA (``order=2``): ``[x, y, z, yaw, vx, vy, vz, ax, ay, az]`` (10).

Process noise per axis is the discrete white-noise form of filterpy's ``Q_discrete_white_noise``
with variance ``q²`` (``q`` = :attr:`KFNoise.q_std` of the axis)::

    order 0 (random walk):  Q = q²                          (q: std per step)
    order 1 (CV):           Q = q² [dt⁴/4  dt³/2; dt³/2  dt²]  (q: piecewise-constant accel std)
    order 2 (CA):           Q = q² g gᵀ, g = [dt²/2, dt, 1]    (q: accel increment std per step)

Measurement noise ``R = diag(σ²)`` with ``σ_i = r_std_i + r_depth_i · z`` (``r_depth = 0``: fixed
R; a monocular detector's depth error grows ~linearly with depth, so σ_z ≈ a + b z).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from agents.kalman.flip import FlipMode
from agents.kalman.spec import KFSpec
from kalpose_env.geometry import DT, POSE_DIM, POSE_FIELDS
from kalpose_env.serial import config_from_dict, config_to_dict

FloatArray = npt.NDArray[np.float64]
MODELS: Final[dict[str, int]] = {"cv": 1, "ca": 2}


@dataclass(frozen=True)
class MotionModel:
    """Polynomial motion model: translation derivative ``order`` (1 CV, 2 CA), yaw ``yaw_order``."""

    order: int = 1
    yaw_order: int = 0
    dt: float = DT

    def __post_init__(self) -> None:
        if self.order not in (0, 1, 2) or self.yaw_order not in (0, 1, 2):
            raise ValueError(f"orders must be 0, 1 or 2, got {self.order}, {self.yaw_order}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be positive, got {self.dt}")

    @classmethod
    def named(cls, name: str, yaw_order: int = 0, dt: float = DT) -> MotionModel:
        """``"cv"`` or ``"ca"``."""
        if name not in MODELS:
            raise ValueError(f"unknown motion model {name!r}; valid: {', '.join(MODELS)}")
        return cls(MODELS[name], yaw_order, dt)

    @property
    def axis_orders(self) -> tuple[int, ...]:
        return (self.order, self.order, self.order, self.yaw_order)

    @property
    def layout(self) -> list[tuple[int, int]]:
        """``(axis, derivative)`` of every state component, in state order."""
        out = [(a, 0) for a in range(POSE_DIM)]
        for j in range(1, max(self.axis_orders) + 1):
            out += [(a, j) for a in range(POSE_DIM) if self.axis_orders[a] >= j]
        return out

    @property
    def state_dim(self) -> int:
        return len(self.layout)

    def state_names(self) -> list[str]:
        pre = ("", "d", "dd")
        return [pre[j] + POSE_FIELDS[a] for a, j in self.layout]

    def _axis_index(self, axis: int) -> list[int]:
        return [i for i, (a, _) in enumerate(self.layout) if a == axis]

    def F(self) -> FloatArray:
        """(d, d) transition: per axis the Taylor block ``F[i, j] = dt^(j-i) / (j-i)!``."""
        d = self.state_dim
        F = np.eye(d)
        dt = self.dt
        fact = (1.0, 1.0, 2.0)
        for axis in range(POSE_DIM):
            idx = self._axis_index(axis)
            for i, ii in enumerate(idx):
                for j in range(i + 1, len(idx)):
                    F[ii, idx[j]] = dt ** (j - i) / fact[j - i]
        return F

    def Q(self, q_std: npt.ArrayLike) -> FloatArray:
        """(d, d) process noise for per-axis stds ``q_std`` (4,) (module docstring)."""
        q = np.asarray(q_std, dtype=np.float64)
        if q.shape != (POSE_DIM,) or not np.all(np.isfinite(q)) or np.any(q < 0):
            raise ValueError(f"q_std must be {POSE_DIM} finite non-negative values, got {q}")
        d = self.state_dim
        Q = np.zeros((d, d))
        dt = self.dt
        for axis in range(POSE_DIM):
            p = self.axis_orders[axis]
            g = {0: [1.0], 1: [dt**2 / 2, dt], 2: [dt**2 / 2, dt, 1.0]}[p]
            gv = np.asarray(g)
            idx = np.asarray(self._axis_index(axis))
            Q[np.ix_(idx, idx)] = q[axis] ** 2 * np.outer(gv, gv)
        return Q

    def H(self) -> FloatArray:
        """(4, d) = ``[I_4 | 0]``."""
        H = np.zeros((POSE_DIM, self.state_dim))
        H[:, :POSE_DIM] = np.eye(POSE_DIM)
        return H

    def init_std(self, vel_std: npt.ArrayLike, acc_std: npt.ArrayLike) -> FloatArray:
        """(d − 4,) prior std of the derivative states at initialisation from a measurement."""
        v = np.asarray(vel_std, dtype=np.float64)
        a = np.asarray(acc_std, dtype=np.float64)
        return np.asarray([(v if j == 1 else a)[ax] for ax, j in self.layout[POSE_DIM:]])


@dataclass(frozen=True)
class KFNoise:
    """Noise scales of a model-based KF (all per pose axis [x, y, z, yaw], stds).

    Attributes:
        q_std: process noise std per axis (meaning by axis order: see the module docstring).
        r_std: measurement noise std at depth 0 (the fixed std when ``r_depth`` is 0).
        r_depth: growth of the measurement std per metre of (predicted) depth.
        init_vel_std: prior std of the velocities when a track starts from a measurement.
        init_acc_std: prior std of the accelerations (CA) at initialisation.
    """

    q_std: tuple[float, ...] = (2.0, 0.3, 2.0, 0.05)
    r_std: tuple[float, ...] = (0.5, 0.1, 1.5, 0.08)
    r_depth: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    init_vel_std: tuple[float, ...] = (10.0, 2.0, 10.0, 0.5)
    init_acc_std: tuple[float, ...] = (3.0, 1.0, 3.0, 0.2)

    def __post_init__(self) -> None:
        for name in ("q_std", "r_std", "r_depth", "init_vel_std", "init_acc_std"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (POSE_DIM,) or not np.all(np.isfinite(v)) or np.any(v < 0):
                raise ValueError(f"{name} must be {POSE_DIM} finite non-negative values, got {v}")
            object.__setattr__(self, name, tuple(float(a) for a in v))
        if any(a <= 0 for a in self.r_std):
            raise ValueError(f"r_std must be positive (R positive definite), got {self.r_std}")
        if any(a <= 0 for a in (*self.init_vel_std, *self.init_acc_std)):
            raise ValueError("init_vel_std and init_acc_std must be positive")

    @property
    def depth_dependent(self) -> bool:
        return any(b > 0 for b in self.r_depth)

    def to_dict(self) -> dict[str, list[float]]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "KF noise") -> KFNoise:
        return config_from_dict(cls, d, source)


#: Generic defaults for real (monocular) detectors, calibrated loosely on
#: ``mono_detector_stats.md``: σ_x ≈ 0.2 + 0.011 z, σ_y ≈ 0.05 + 0.002 z, σ_z ≈ 0.2 + 0.053 z.
MONO_NOISE: Final[KFNoise] = KFNoise(
    q_std=(2.0, 0.3, 2.0, 0.05),
    r_std=(0.2, 0.05, 0.2, 0.08),
    r_depth=(0.011, 0.002, 0.053, 0.0),
)
#: Generic fixed-R defaults (a deliberately untuned guess, used for the linear-gaussian source).
FIXED_NOISE: Final[KFNoise] = KFNoise()


def make_spec(
    motion: MotionModel,
    noise: KFNoise,
    *,
    wrap_yaw: bool = True,
    heading_flip: bool = True,
    flip_mode: FlipMode = "prediction",
    depth_dependent: bool | None = None,
) -> KFSpec:
    """A :class:`KFSpec` for a motion model and noise scales (initialised from measurements).

    ``depth_dependent=False`` ignores ``noise.r_depth`` (fixed R); None uses it if nonzero.
    """
    use_depth = noise.depth_dependent if depth_dependent is None else depth_dependent
    return KFSpec(
        F=motion.F(),
        H=motion.H(),
        Q=motion.Q(noise.q_std),
        R=np.diag(np.asarray(noise.r_std) ** 2),
        r_depth=np.asarray(noise.r_depth) if use_depth else None,
        init_std=motion.init_std(noise.init_vel_std, noise.init_acc_std),
        wrap_yaw=wrap_yaw,
        heading_flip=heading_flip,
        flip_mode=flip_mode,
    )


def spec_from_linear_gaussian(model: Any, *, with_prior: bool = True) -> KFSpec:
    """The exact spec of a :class:`~kalpose_env.linear_gaussian.LinearGaussianModel` (F, H, Q,
    R, m0, P0; state ``[x, y, z, yaw, vx, vy, vz]``; no wrapping, no flips)."""
    return KFSpec(
        F=np.asarray(model.F),
        H=np.asarray(model.H),
        Q=np.asarray(model.Q),
        R=np.asarray(model.R),
        m0=np.asarray(model.m0) if with_prior else None,
        P0=np.asarray(model.P0) if with_prior else None,
        wrap_yaw=False,
        heading_flip=False,
    )
