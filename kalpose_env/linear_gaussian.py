"""The ``linear-gaussian`` source: exactly the model a Kalman filter assumes.

State ``s = [x, y, z, yaw, vx, vy, vz]`` (7,). Per translation axis a constant-velocity model with
white-noise acceleration (the ``Q_discrete_white_noise`` form); yaw is a random walk::

    s_k = F s_{k-1} + w_k,   w_k ~ N(0, Q)
    z_k = H s_k + v_k,       v_k ~ N(0, R),     H = [I_4 | 0]
    s_0 ~ N(x0, P0)

Each track is exactly one window long and starts from the known prior ``N(x0, P0)``, so the
Kalman filter and the RTS smoother with these F, H, Q, R, x0, P0 are the MMSE estimators: the
physical limit any learned or tuned filter can at best reach. Yaw is small and kept unwrapped.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import DT, POSE_DIM
from kalpose_env.tracks import Track

FloatArray = npt.NDArray[np.float64]
STATE_DIM = 7
SPLIT_TAGS = {"subtrain": 0, "subval": 1}


def white_noise_accel_q(dt: float, var: float) -> FloatArray:
    """Discrete white-noise acceleration covariance of one [p, v] axis: ``var * G G^T``."""
    return var * np.array([[dt**4 / 4.0, dt**3 / 2.0], [dt**3 / 2.0, dt**2]])


@dataclass(frozen=True)
class LinearGaussianModel:
    """True F, H, Q, R and prior of the linear-gaussian source (see the module docstring)."""

    accel_std: tuple[float, float, float] = (1.0, 0.2, 1.0)
    yaw_rw_std: float = 0.02
    meas_std: tuple[float, float, float, float] = (0.3, 0.1, 1.0, 0.05)
    dt: float = DT
    x0: tuple[float, ...] = (0.0, 1.5, 30.0, 0.0, 0.0, 0.0, 5.0)
    p0_std: tuple[float, ...] = (8.0, 0.3, 12.0, 0.5, 3.0, 0.1, 5.0)
    F: FloatArray = field(init=False, repr=False)
    H: FloatArray = field(init=False, repr=False)
    Q: FloatArray = field(init=False, repr=False)
    R: FloatArray = field(init=False, repr=False)
    m0: FloatArray = field(init=False, repr=False)
    P0: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        F = np.eye(STATE_DIM)
        Q = np.zeros((STATE_DIM, STATE_DIM))
        for axis in range(3):
            v = 4 + axis
            F[axis, v] = self.dt
            q = white_noise_accel_q(self.dt, self.accel_std[axis] ** 2)
            idx = np.array([axis, v])
            Q[np.ix_(idx, idx)] = q
        Q[3, 3] = self.yaw_rw_std**2
        H = np.zeros((POSE_DIM, STATE_DIM))
        H[:, :POSE_DIM] = np.eye(POSE_DIM)
        object.__setattr__(self, "F", F)
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "Q", Q)
        object.__setattr__(self, "R", np.diag(np.asarray(self.meas_std) ** 2))
        object.__setattr__(self, "m0", np.asarray(self.x0, dtype=np.float64))
        object.__setattr__(self, "P0", np.diag(np.asarray(self.p0_std) ** 2))

    def simulate(self, n_tracks: int, length: int, rng: np.random.Generator) -> FloatArray:
        """Sample ``n_tracks`` state trajectories (n_tracks, length, 7), vectorised."""
        chol_p0 = np.linalg.cholesky(self.P0)
        q_sqrt = _psd_sqrt(self.Q)
        s = self.m0 + rng.standard_normal((n_tracks, STATE_DIM)) @ chol_p0.T
        out = np.empty((n_tracks, length, STATE_DIM))
        out[:, 0] = s
        for k in range(1, length):
            s = s @ self.F.T + rng.standard_normal((n_tracks, STATE_DIM)) @ q_sqrt.T
            out[:, k] = s
        return out


def _psd_sqrt(a: FloatArray) -> FloatArray:
    w, v = np.linalg.eigh(a)
    return np.asarray(v * np.sqrt(np.clip(w, 0.0, None)))


def linear_gaussian_tracks(
    split: str,
    seed: int,
    length: int,
    n_tracks: int = 2000,
    model: LinearGaussianModel | None = None,
) -> tuple[list[Track], LinearGaussianModel]:
    """``n_tracks`` tracks of ``length`` frames per split (``all`` = subtrain + subval)."""
    model = model or LinearGaussianModel()
    splits = ["subtrain", "subval"] if split == "all" else [split]
    tracks: list[Track] = []
    for name in splits:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 7001, SPLIT_TAGS[name]]))
        states = model.simulate(n_tracks, length, rng)
        for i in range(n_tracks):
            tracks.append(
                Track(
                    sequence=SPLIT_TAGS[name],
                    track_id=i,
                    frames=np.arange(length, dtype=np.int64),
                    gt=states[i, :, :POSE_DIM].copy(),
                    occlusion=np.zeros(length, dtype=np.int64),
                    truncation=np.zeros(length),
                    dims=np.tile([1.5, 1.6, 3.9], (length, 1)),
                )
            )
    return tracks, model
