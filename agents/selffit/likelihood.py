r"""The marginal likelihood of a detector's measurements alone, per pose axis, with exact gradients.

No ground truth enters here: a detector's noise is fitted by maximising the probability of the
measurements it produced, with the car's true trajectory integrated out by a Kalman filter (the
prediction-error decomposition). Per pose axis a ∈ {x, y, z, θ} the model is the robust smoother's
(:mod:`agents.kalman.robust`)::

    p_t  = polynomial motion (CV for x, y, z: [p, ṗ], white acceleration of std q_a; θ a random walk)
    z_t  = p_t + c_t u_t + w_t,      u_t = ρ_a u_{t−1} + sqrt(1 − ρ_a²) η_t      (unit AR(1))
    σ_t  = s_a + b_a · d_t           (d_t: the measured depth, carried over missed frames)
    c_t  = σ_t sqrt(1 − f_a),        w_t ~ N(0, σ_t² f_a)                        (f_a: white share)

State ``[p, ṗ, u]`` (θ: ``[p, ·, u]`` with an inert middle state); ``h_t = [1, 0, c_t]``. The
filter starts each chunk diffuse in position (variance :data:`DIFFUSE`), with the velocity prior
``N(0, v_a²)`` and the stationary ``u ~ N(0, 1)``; the log-likelihood is the sum over every update
after the first valid frame of an axis (the first one only fixes the diffuse position, its term is
left out: the diffuse likelihood)::

    ℓ_a = Σ_t −½ (y_t² / S_t + log S_t + log 2π),   y_t = z_t − h_t x⁻_t,   S_t = h_t P⁻_t h_tᵀ + σ_t² f_a

Every operation is a torch op on (N, 4, 3) tensors, so ``ℓ`` is differentiable in the parameters
(:class:`AxisParams`, unconstrained) and L-BFGS fits them by exact-gradient maximum likelihood
(:mod:`agents.selffit.fit`). With ``ρ = 0`` and ``f = 1`` it is the plain white-noise model of
``rts-cv-tuned`` (:class:`~agents.kalman.models.KFNoise`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
import torch

from kalpose_env.geometry import DT, POSE_DIM, YAW

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
#: Prior variance of the position at a chunk's first frame (diffuse).
DIFFUSE: Final[float] = 1e8
#: Largest AR(1) coefficient the fit may reach (a stated default: slow AR(1) errors and slow
#: manoeuvres are not told apart by the measurements alone; see :mod:`agents.selffit.fit`).
RHO_MAX: Final[float] = 0.9
#: Smallest white share f (keeps every innovation variance positive).
WHITE_MIN: Final[float] = 0.02
#: Smallest noise std at depth 0 (metres / radians), so that a noiseless axis stays finite.
STD_FLOOR: Final[float] = 1e-4
_LOG2PI: Final[float] = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class AxisParams:
    """Noise parameters of the four axes as (4,) float64 numpy arrays (constrained values).

    ``q`` process noise std (white acceleration for x, y, z, per-step std for θ), ``s`` the
    measurement std at depth 0, ``b`` its growth per metre of depth, ``rho`` the AR(1)
    coefficient, ``white`` the white share f of the error variance, ``init_vel`` the prior std of
    the velocity at a track's start.
    """

    q: FloatArray
    s: FloatArray
    b: FloatArray
    rho: FloatArray
    white: FloatArray
    init_vel: FloatArray

    def to_dict(self) -> dict[str, list[float]]:
        return {k: [float(v) for v in getattr(self, k)] for k in FIELDS}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> AxisParams:
        missing = [k for k in FIELDS if k not in d]
        if missing:
            raise ValueError(f"axis parameters lack {', '.join(missing)}")
        vals = {k: np.asarray(d[k], dtype=np.float64) for k in FIELDS}
        for k, v in vals.items():
            if v.shape != (POSE_DIM,) or not np.all(np.isfinite(v)):
                raise ValueError(f"axis parameter {k} must be {POSE_DIM} finite values, got {d[k]}")
            # stds and their depth slope are >= 0, rho and the white share in [0, 1]: a stored fit
            # with a negative std would smooth with a variance of the wrong sign or size
            if np.any(v < 0) or (k in ("rho", "white") and np.any(v > 1)):
                span = "in [0, 1]" if k in ("rho", "white") else ">= 0"
                raise ValueError(f"axis parameter {k} must be {span} on every axis, got {d[k]}")
        return cls(**vals)

    def sigma(self, depth: FloatArray) -> FloatArray:
        """(…, 4) total measurement std at depths (…)."""
        d = np.maximum(np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=20.0), 0.0)
        return np.asarray(self.s + self.b * d[..., None])


FIELDS: Final[tuple[str, ...]] = ("q", "s", "b", "rho", "white", "init_vel")


def _logit(p: FloatArray) -> FloatArray:
    p = np.clip(p, 1e-6, 1 - 1e-6)
    return np.asarray(np.log(p / (1 - p)))


def pack(p: AxisParams) -> torch.Tensor:
    """Unconstrained (6, 4) tensor of ``p`` (inverse of :func:`unpack`)."""
    rows = [
        np.log(np.maximum(p.q, 1e-8)),
        np.log(np.maximum(p.s - STD_FLOOR, 1e-8)),
        np.log(np.maximum(p.b, 1e-8)),
        _logit(p.rho / RHO_MAX),
        _logit((p.white - WHITE_MIN) / (1 - WHITE_MIN)),
        np.log(np.maximum(p.init_vel, 1e-6)),
    ]
    return torch.tensor(np.stack(rows), dtype=torch.float64)


def unpack(th: torch.Tensor) -> dict[str, torch.Tensor]:
    """Constrained parameters (each (4,)) from the unconstrained (6, 4) ``th``."""
    return {
        "q": torch.exp(th[0]),
        "s": STD_FLOOR + torch.exp(th[1]),
        "b": torch.exp(th[2]),
        "rho": RHO_MAX * torch.sigmoid(th[3]),
        "white": WHITE_MIN + (1 - WHITE_MIN) * torch.sigmoid(th[4]),
        "init_vel": torch.exp(th[5]),
    }


def to_params(th: torch.Tensor) -> AxisParams:
    u = unpack(th.detach())
    return AxisParams(**{k: u[k].numpy().astype(np.float64) for k in FIELDS})


def axis_loglik(
    th: torch.Tensor,
    z: torch.Tensor,
    valid: torch.Tensor,
    depth: torch.Tensor,
    *,
    ar: bool = True,
) -> torch.Tensor:
    """Per-chunk, per-axis log-likelihood (N, 4) of measurements ``z`` (N, T, 4) valid where
    ``valid`` (N, T, 4), with std depth ``depth`` (N, T) (module docstring), under the unconstrained
    parameters ``th`` (6, 4). ``ar=False``: the white-noise model (ρ = 0, f = 1, no AR state).

    The yaw must be continuous along time (unwrapped, flips resolved)."""
    return _run(th, z, valid, depth, ar, None)


def axis_innovations(
    th: torch.Tensor, z: torch.Tensor, valid: torch.Tensor, depth: torch.Tensor, *, ar: bool = True
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """One-step innovations ``y`` and their variances ``S`` (N, T, 4), and where they count (every
    valid frame after an axis's first): the filter's predictive residuals (no gradient)."""
    out: dict[str, list[torch.Tensor]] = {"y": [], "S": [], "m": []}
    with torch.no_grad():
        _run(th, z, valid, depth, ar, out)
    y = torch.stack(out["y"], 1).numpy()
    S = torch.stack(out["S"], 1).numpy()
    m = torch.stack(out["m"], 1).numpy()
    return y, S, m


def _run(
    th: torch.Tensor,
    z: torch.Tensor,
    valid: torch.Tensor,
    depth: torch.Tensor,
    ar: bool,
    keep: dict[str, list[torch.Tensor]] | None,
) -> torch.Tensor:
    p = unpack(th)
    n, t, _ = z.shape
    dtype = torch.float64
    # per-axis constants (4,): the p-v coupling dt (0 for the random-walk yaw), Q's entries
    dt = torch.full((POSE_DIM,), DT, dtype=dtype)
    dt[YAW] = 0.0
    q2 = p["q"] ** 2
    cv = (dt > 0).to(dtype)
    qpp = torch.where(dt > 0, q2 * DT**4 / 4, q2)
    qpv = cv * q2 * DT**3 / 2
    qvv = cv * q2 * DT**2
    rho = p["rho"] if ar else torch.zeros(POSE_DIM, dtype=dtype)
    quu = 1.0 - rho**2
    white = p["white"] if ar else torch.ones(POSE_DIM, dtype=dtype)
    # the state [p, v, u] and the six entries of its symmetric covariance, each (N, 4)
    zero = torch.zeros(n, POSE_DIM, dtype=dtype)
    xp_, xv, xu = zero, zero, zero
    pp = torch.full((n, POSE_DIM), DIFFUSE, dtype=dtype)
    vv = (cv * p["init_vel"] ** 2 + (1 - cv)).expand(n, POSE_DIM)
    uu = torch.ones(n, POSE_DIM, dtype=dtype) if ar else zero
    pv, pu, vu = zero, zero, zero
    started = torch.zeros(n, POSE_DIM, dtype=torch.bool)
    ll = zero
    sig = p["s"][None, None, :] + p["b"][None, None, :] * depth.clamp(min=0.0)[..., None]  # (N, T, 4)
    c_all = sig * torch.sqrt(1.0 - white) if ar else torch.zeros_like(sig)
    r_all = sig**2 * white
    for k in range(t):
        # predict (tracks not started yet keep their prior)
        st = started
        a_pp = pp + 2 * dt * pv + dt * dt * vv + qpp
        a_pv = pv + dt * vv + qpv
        a_pu = rho * (pu + dt * vu)
        a_vv = vv + qvv
        a_vu = rho * vu
        a_uu = rho * rho * uu + quu if ar else uu
        a_xp = xp_ + dt * xv
        a_xu = rho * xu
        xp_, xu = torch.where(st, a_xp, xp_), torch.where(st, a_xu, xu)
        pp, pv, pu = torch.where(st, a_pp, pp), torch.where(st, a_pv, pv), torch.where(st, a_pu, pu)
        vv, vu, uu = torch.where(st, a_vv, vv), torch.where(st, a_vu, vu), torch.where(st, a_uu, uu)
        # update with h = [1, 0, c]
        c = c_all[:, k]
        r = r_all[:, k]
        h0 = pp + c * pu
        h1 = pv + c * vu
        h2 = pu + c * uu
        S = h0 + c * h2 + r
        y = z[:, k] - (xp_ + c * xu)
        vk = valid[:, k]
        Ss = torch.where(vk, S, torch.ones_like(S))
        term = -0.5 * (y**2 / Ss + torch.log(Ss) + _LOG2PI)
        use = vk & started
        ll = ll + torch.where(use, term, zero)
        if keep is not None:
            keep["y"].append(y)
            keep["S"].append(S)
            keep["m"].append(use)
        k0, k1, k2 = h0 / Ss, h1 / Ss, h2 / Ss
        xp_ = torch.where(vk, xp_ + k0 * y, xp_)
        xv = torch.where(vk, xv + k1 * y, xv)
        xu = torch.where(vk, xu + k2 * y, xu)
        pp = torch.where(vk, pp - k0 * h0, pp)
        pv = torch.where(vk, pv - k0 * h1, pv)
        pu = torch.where(vk, pu - k0 * h2, pu)
        vv = torch.where(vk, vv - k1 * h1, vv)
        vu = torch.where(vk, vu - k1 * h2, vu)
        uu = torch.where(vk, uu - k2 * h2, uu)
        started = started | vk
    return ll


def as_tensors(
    z: FloatArray, valid: BoolArray, depth: FloatArray
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Float64 / bool torch tensors of the fitting arrays (invalid measurements zeroed)."""
    zz = np.where(valid, z, 0.0)
    return (
        torch.as_tensor(np.ascontiguousarray(zz), dtype=torch.float64),
        torch.as_tensor(np.ascontiguousarray(valid), dtype=torch.bool),
        torch.as_tensor(np.ascontiguousarray(depth), dtype=torch.float64),
    )
