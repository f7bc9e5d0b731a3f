r"""A detector that follows the self-fit's model exactly: every parameter has a known true value.

:func:`simulate_axis_model` draws N chunks of T frames from the generative model of
:mod:`agents.selffit.likelihood`, per axis ``a``::

    p_t = p_{t−1} + Δt v_{t−1} + ½Δt² q_a ξ_t,   v_t = v_{t−1} + Δt q_a ξ_t      (x, y, z)
    θ_t = θ_{t−1} + q_θ ξ_t                                                          (a random walk)
    z_t = p_t + σ_t (sqrt(1 − f_a) u_t + sqrt(f_a) w_t),   σ_t = s_a + b_a d_t
    u_t = ρ_a u_{t−1} + sqrt(1 − ρ_a²) η_t,   u_0 ~ N(0, 1)

with ``ξ, w, η`` standard normal, the depth ``d_t`` the true z position (cars from
``depth_range`` metres, driving at ``N(0, v_a)`` initial velocities; a path that comes nearer than
the range's near end is shifted away as a whole) and a miss probability per frame. The
parameter-recovery test and ``benchmarks/selffit_recovery.py`` fit it with
:func:`agents.selffit.fit.ml_fit` and compare every fitted value with the truth (:func:`recovery`,
:data:`TOLERANCES`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from agents.selffit.likelihood import AxisParams
from kalpose_env.geometry import DT, POSE_DIM, POSE_FIELDS, YAW, Z

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Simulated:
    """Measurements ``meas`` (N, T, 4), the ``detected`` mask (N, T), the true poses ``truth``
    (N, T, 4) and the true ``params``."""

    meas: FloatArray
    detected: BoolArray
    truth: FloatArray
    params: AxisParams


def default_truth(rho: float = 0.7, white: float = 0.3) -> AxisParams:
    """Mono-like true parameters: lateral noise 0.05 m + 0.4 % of depth, depth noise 4 % of depth,
    yaw 2°, the AR(1) coefficient ``rho`` and white share ``white`` on every axis."""
    return AxisParams(
        q=np.array([2.0, 0.3, 3.0, 0.03]),
        s=np.array([0.05, 0.03, 0.1, 0.035]),
        b=np.array([0.004, 0.002, 0.04, 1e-8]),
        rho=np.full(POSE_DIM, rho),
        white=np.full(POSE_DIM, white),
        init_vel=np.array([2.0, 0.2, 5.0, 0.5]),
    )


def simulate_axis_model(
    params: AxisParams,
    n: int = 300,
    t: int = 32,
    *,
    seed: int = 0,
    miss_prob: float = 0.1,
    depth_range: tuple[float, float] = (8.0, 50.0),
) -> Simulated:
    """Draw ``n`` chunks of ``t`` frames (module docstring); each chunk's first frame is detected."""
    rng = np.random.default_rng(seed)
    p = params
    truth = np.zeros((n, t, POSE_DIM))
    vel = rng.normal(size=(n, POSE_DIM)) * p.init_vel
    start = [rng.uniform(-10, 10, n), rng.uniform(1.0, 2.0, n), rng.uniform(*depth_range, n)]
    truth[:, 0] = np.stack([*start, rng.uniform(-3, 3, n)], axis=-1)
    cv = np.arange(POSE_DIM) != YAW
    for k in range(1, t):
        xi = rng.normal(size=(n, POSE_DIM)) * p.q
        step_cv = truth[:, k - 1] + DT * vel + 0.5 * DT**2 * xi
        step_rw = truth[:, k - 1] + xi
        truth[:, k] = np.where(cv, step_cv, step_rw)
        vel = np.where(cv, vel + DT * xi, 0.0)
    # a car whose depth path dips below the near end is shifted away as a whole (a constant offset
    # keeps the motion model exact; clipping would not)
    lo = depth_range[0]
    truth[..., Z] += np.maximum(lo - truth[..., Z].min(axis=1), 0.0)[:, None]
    u = np.zeros((n, t, POSE_DIM))
    u[:, 0] = rng.normal(size=(n, POSE_DIM))
    for k in range(1, t):
        u[:, k] = p.rho * u[:, k - 1] + np.sqrt(1 - p.rho**2) * rng.normal(size=(n, POSE_DIM))
    sigma = p.s + p.b * truth[..., Z : Z + 1]
    err = sigma * (np.sqrt(1 - p.white) * u + np.sqrt(p.white) * rng.normal(size=(n, t, POSE_DIM)))
    detected = rng.random((n, t)) >= miss_prob
    detected[:, 0] = True
    meas = np.where(detected[..., None], truth + err, 0.0)
    return Simulated(meas=meas, detected=detected, truth=truth, params=p)


#: Recovery tolerances of the parameter table (``benchmarks/selffit_recovery.py``, the test):
#: relative for the process noise ``q`` and the measurement std σ at 10 m and 40 m (its depth
#: dependence), absolute for the AR(1) coefficient ρ and the white share f (checked where the AR
#: part is identifiable: a true ρ > 0), and for the lag-1 error correlation ``ρ (1 − f)`` (the
#: identifiable combination, checked on every axis).
TOLERANCES: Final[dict[str, float]] = {
    "q": 0.25,
    "sigma(10 m)": 0.15,
    "sigma(40 m)": 0.15,
    "rho": 0.1,
    "white": 0.1,
    "lag-1 corr": 0.2,
}


@dataclass(frozen=True)
class RecoveryRow:
    """One line of the parameter-recovery table: ``param`` of ``axis``, true and fitted values,
    the tolerance (relative or absolute, :data:`TOLERANCES`) and whether the fit is within it."""

    param: str
    axis: str
    true: float
    fitted: float
    tol: float
    relative: bool

    @property
    def ok(self) -> bool:
        err = abs(self.fitted - self.true)
        return bool(err <= self.tol * abs(self.true) if self.relative else err <= self.tol)


def recovery(truth: AxisParams, fitted: AxisParams) -> list[RecoveryRow]:
    """The rows of the recovery table of a fit against its true parameters (:data:`TOLERANCES`)."""
    rows: list[RecoveryRow] = []
    for a, name in enumerate(POSE_FIELDS):
        rows.append(RecoveryRow("q", name, float(truth.q[a]), float(fitted.q[a]), TOLERANCES["q"], True))
        for d in (10.0, 40.0):
            key = f"sigma({d:.0f} m)"
            t_sig, f_sig = float(truth.sigma(np.array(d))[a]), float(fitted.sigma(np.array(d))[a])
            rows.append(RecoveryRow(key, name, t_sig, f_sig, TOLERANCES[key], True))
        if truth.rho[a] > 0:
            rows.append(
                RecoveryRow("rho", name, float(truth.rho[a]), float(fitted.rho[a]), TOLERANCES["rho"], False)
            )
            rows.append(
                RecoveryRow(
                    "white", name, float(truth.white[a]), float(fitted.white[a]), TOLERANCES["white"], False
                )
            )
        lag_t = float(truth.rho[a] * (1 - truth.white[a]))
        lag_f = float(fitted.rho[a] * (1 - fitted.white[a]))
        rows.append(RecoveryRow("lag-1 corr", name, lag_t, lag_f, TOLERANCES["lag-1 corr"], False))
    return rows
