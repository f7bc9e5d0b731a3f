r"""Fit a detector's noise model from its own detections, no labels: maximum likelihood per axis.

What is fitted (all by exact-gradient maximum likelihood of the measurements, the trajectory
integrated out by the Kalman filter of :mod:`agents.selffit.likelihood`, L-BFGS on the
unconstrained parameters):

* per axis x, y, z, θ: the process noise q, the measurement std ``σ(d) = s + b d`` at depth d
  (its depth dependence), the AR(1) coefficient ρ of the errors and the white share f — the
  robust smoother's model (:class:`~agents.kalman.robust_model.RobustModel`);
* the same with ρ = 0, f = 1: the plain white-noise model (:class:`~agents.kalman.models.KFNoise`
  of ``rts-cv-tuned``);
* the heavy-tail chain ``(π, S, λ)``: an E-step — the AR(1) smoother is run with the fitted
  Gaussian model, and the chain is fitted by maximum likelihood
  (:func:`~agents.kalman.tail_hmm.fit_tail_chain`)
  on its residuals normalised to a unit core; the Gaussian fit's σ is the *total* std, so the
  core std the robust smoother wants is ``σ / sqrt(1 − π + π S²)``;
* counted, not fitted: the heading-flip and yaw-outlier rates (found by the yaw clean-up), the
  miss rate and mean miss run inside tracks (:mod:`agents.selffit.fingerprint`).

**The safety rule** (what keeps an axis from being made worse on a detector the fit does not
describe): the chunks are split in two folds; per axis, the fitted model and a *raw* model (the
same motion prior with no measurement noise: a smoother that returns the measurement) are fitted
on one fold and scored on the other by their one-step predictive log-likelihood. An axis whose
fitted model does not predict the held-out measurements better than the raw model by
:data:`GAIN_MIN` nats per frame is kept raw. Files without a heading (``rotation_y`` constant, e.g. a
lifted 2D detector) keep the yaw raw.

**What detections alone cannot identify, and what the fit does about it**

* *A constant (or depth-dependent) depth bias*: a detector that reports every car 3 % too near
  produces measurements exactly as likely as an unbiased one watching cars 3 % nearer. The fit
  sets the bias to 0 (the robust model's ``bias`` switch is off). Its cost is measured by
  ``benchmarks/leave_detector_out.py`` (the report names the number): on the simulated mono
  detector the supervised fit with its bias removed loses what the bias correction gave.
* *Slow AR(1) errors versus slow manoeuvres*: an error process with ρ → 1 and a smooth car
  trajectory both wander slowly; the likelihood cannot tell which one moved. The fit caps
  ρ at :data:`~agents.selffit.likelihood.RHO_MAX` (0.9, a stated default): beyond it the smoother
  would start "correcting" real manoeuvres. A detector whose errors are slower than that is
  smoothed as if they were ρ = 0.9 (under-corrected, never over-corrected) — and, by the safety
  rule, an axis whose fitted ρ reaches :data:`RHO_CAP_SHARE` of the cap is kept raw: there the
  likelihood has found errors as slow as the motion itself, and smoothing would move real motion.
  Measured on the held-out PointRCNN files (sequences 5, 7, 10, 19, no labels read): the height
  axis y fits ρ = 0.90; smoothing it anyway drops AP_3D@0.7 (moderate) from raw 86.74 to 79.07,
  keeping it raw gives 87.11. An axis whose fitted noise std is at the floor (twice
  :data:`~agents.selffit.likelihood.STD_FLOOR` up to 40 m: a detector as exact as the fit can
  tell) is kept raw too.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import torch

from agents.kalman.models import KFNoise
from agents.kalman.robust import TailModel
from agents.kalman.robust_model import RobustModel, RobustSwitches, estimate_robust
from agents.kalman.tail_hmm import fit_tail_chain
from agents.selffit.data import FitData
from agents.selffit.fingerprint import fingerprint
from agents.selffit.likelihood import (
    RHO_MAX,
    STD_FLOOR,
    AxisParams,
    as_tensors,
    axis_loglik,
    pack,
    to_params,
)
from kalpose_env.geometry import DT, POSE_DIM, POSE_FIELDS, YAW, Z, wrap_angle

FloatArray = npt.NDArray[np.float64]
LOG = logging.getLogger(__name__)
#: Held-out predictive gain (nats per frame) an axis's fitted model needs over the raw model.
GAIN_MIN: Final[float] = 0.02
#: Share of the ρ cap (:data:`~agents.selffit.likelihood.RHO_MAX`) from which an axis counts as not
#: identified and is kept raw by the safety rule (module docstring).
RHO_CAP_SHARE: Final[float] = 0.98
#: Depth-bin centres (m) of the robust model's error profile.
CENTRES: Final[tuple[float, ...]] = (5.0, 15.0, 25.0, 35.0, 45.0, 55.0, 70.0, 100.0)
#: The robust smoother's switches for a self-fit: no bias (not identifiable), one motion prior.
SELF_SWITCHES: Final[RobustSwitches] = RobustSwitches(bias=False, prior_mix=False)
#: Smallest AR(1) coefficient handed to the robust smoother (its AR state must stay invertible; an
#: axis fitted at ρ ≈ 0 has white share ≈ 1, so the AR state carries no weight there anyway).
RHO_MIN: Final[float] = 0.01
_NO_TAIL: Final[TailModel] = TailModel(1e-3, 1.5, 0.0)


def initial_params(data: FitData) -> AxisParams:
    """A starting point from the measurements: σ from the second differences (white noise gives
    var = 6 σ²), split half constant, half growing with depth; generic motion noise."""
    z, v = data.z, data.valid
    ok = v[:, 2:] & v[:, 1:-1] & v[:, :-2]
    sd = z[:, 2:] - 2 * z[:, 1:-1] + z[:, :-2]
    s0 = np.empty(POSE_DIM)
    for a in range(POSE_DIM):
        x = sd[..., a][ok[..., a]]
        s0[a] = 1.4826 * np.median(np.abs(x)) / np.sqrt(6.0) if len(x) > 10 else 0.1
    s0 = np.maximum(s0, 10 * STD_FLOOR)
    dmed = float(np.median(data.depth[data.detected])) if data.detected.any() else 20.0
    return AxisParams(
        q=np.array([2.0, 0.5, 2.0, 0.05]),
        s=0.5 * s0,
        b=0.5 * s0 / max(dmed, 1.0),
        rho=np.full(POSE_DIM, 0.5),
        white=np.full(POSE_DIM, 0.3),
        init_vel=np.array([5.0, 0.5, 5.0, 0.5]),
    )


def ml_fit(
    data: FitData,
    *,
    ar: bool = True,
    init: AxisParams | None = None,
    maxiter: int = 60,
    raw: bool = False,
) -> tuple[AxisParams, FloatArray]:
    """Maximum-likelihood parameters and the per-axis log-likelihood (4,) at them.

    ``ar=False``: the white-noise model. ``raw=True``: the measurement noise held at the floor
    (the raw model of the safety rule: only q and the velocity prior are fitted)."""
    z, v, d = as_tensors(data.z, data.valid, data.depth)
    p0 = init or initial_params(data)
    if raw:
        p0 = replace(p0, s=np.full(POSE_DIM, 2 * STD_FLOOR), b=np.full(POSE_DIM, 1e-8))
    th0 = pack(p0)
    free = torch.ones_like(th0, dtype=torch.bool)
    if raw:
        free[1:5] = False
    if not ar:
        free[3:5] = False
    var = th0.clone().requires_grad_(True)
    n = max(int(data.valid.sum()), 1)
    opt = torch.optim.LBFGS([var], lr=1.0, max_iter=maxiter, line_search_fn="strong_wolfe", history_size=20)

    def closure() -> torch.Tensor:
        opt.zero_grad()
        th = torch.where(free, var, th0)
        loss = -axis_loglik(th, z, v, d, ar=ar).sum() / n
        loss.backward()  # type: ignore[no-untyped-call]
        return loss

    opt.step(closure)  # type: ignore[no-untyped-call]
    th = torch.where(free, var.detach(), th0)
    with torch.no_grad():
        ll = axis_loglik(th, z, v, d, ar=ar).sum(0).numpy()
    p = to_params(th)
    if not ar:
        p = replace(p, rho=np.zeros(POSE_DIM), white=np.ones(POSE_DIM))
    return p, np.asarray(ll, dtype=np.float64)


def axis_loglik_np(data: FitData, p: AxisParams, *, ar: bool = True) -> FloatArray:
    """Per-axis log-likelihood (4,) of ``data`` under ``p`` (no fitting)."""
    z, v, d = as_tensors(data.z, data.valid, data.depth)
    with torch.no_grad():
        return np.asarray(axis_loglik(pack(p), z, v, d, ar=ar).sum(0).numpy(), dtype=np.float64)


def heldout_gain(data: FitData, p: AxisParams, maxiter: int = 20) -> FloatArray:
    """Per axis, the held-out one-step predictive gain (nats per frame) of the fitted model over the
    raw model (module docstring: two folds by chunk parity, each fitted on the other)."""
    idx = np.arange(data.n_chunks)
    gain = np.zeros(POSE_DIM)
    frames = np.zeros(POSE_DIM)
    for k in (0, 1):
        tr, te = data.subset(idx[idx % 2 != k]), data.subset(idx[idx % 2 == k])
        if tr.n_chunks == 0 or te.n_chunks == 0:
            continue
        pf, _ = ml_fit(tr, ar=True, init=p, maxiter=maxiter)
        pr, _ = ml_fit(tr, ar=False, init=p, maxiter=maxiter, raw=True)
        gain += axis_loglik_np(te, pf, ar=True) - axis_loglik_np(te, pr, ar=False)
        frames += te.valid.sum(axis=(0, 1))
    return np.asarray(np.where(frames > 0, gain / np.maximum(frames, 1), 0.0))


def tail_mix(tail: TailModel) -> float:
    """Variance multiplier of the scale mixture: ``1 − π + π S²``."""
    return float(1.0 - tail.prob + tail.prob * tail.scale**2)


def robust_from(p: AxisParams, tail: TailModel, plain: KFNoise | None = None) -> RobustModel:
    """The :class:`RobustModel` of fitted parameters: core stds ``σ / sqrt(mix)`` at the
    :data:`CENTRES` (z relative to the depth), no bias, velocity prior from ``init_vel``."""
    c = np.asarray(CENTRES)
    core = p.sigma(c) / np.sqrt(tail_mix(tail))  # (B, 4)
    sigma = core.T.copy()
    sigma[Z] = sigma[Z] / c
    init_var = np.stack([p.init_vel**2, np.ones(POSE_DIM)], axis=-1)
    return RobustModel(
        switches=SELF_SWITCHES,
        centres=c,
        sigma=sigma,
        bias=np.zeros(len(c)),
        rho=np.clip(p.rho, RHO_MIN, None),
        q=p.q.copy(),
        init_var=init_var,
        tail=tail,
        plain=plain,
        white=p.white.copy(),
        q_spread=1.0,
    )


def fit_tail_from_residuals(data: FitData, p: AxisParams) -> TailModel:
    """The E-step of the tail chain (module docstring): the Gaussian AR(1) smoother's residuals,
    normalised by the fitted σ and per axis by their robust scale, fitted by
    :func:`~agents.kalman.tail_hmm.fit_tail_chain`."""
    model = robust_from(p, _NO_TAIL)
    model = replace(model, switches=replace(SELF_SWITCHES, heavy_tail=False, tail_em=False))
    est = estimate_robust(model, data.meas, data.detected, smoother=True)
    res = data.meas - est
    res[..., YAW] = wrap_angle(data.z[..., YAW] - est[..., YAW])
    sig = p.sigma(data.depth)
    r = np.where(data.valid, res / sig, np.nan)
    for a in range(POSE_DIM):
        x = r[..., a][np.isfinite(r[..., a])]
        if len(x) > 20:
            r[..., a] /= max(1.4826 * float(np.median(np.abs(x))), 1e-9)
    if not data.has_heading:
        r[..., YAW] = np.nan
    tail, _ = fit_tail_chain(r)
    return tail


@dataclass(frozen=True)
class SelfFit:
    """A detector's noise fitted from its detections alone (module docstring).

    ``params`` the AR(1) model (total σ), ``plain`` the white-noise model, ``tail`` the chain,
    ``raw_axes`` the axes the safety rule keeps raw, ``gain`` each axis's held-out predictive gain
    (nats per frame), ``counts`` what was counted (flip / outlier rates), ``fingerprint`` the files'
    statistics (:mod:`agents.selffit.fingerprint`), ``info`` the fit's own numbers.
    """

    params: AxisParams
    plain: AxisParams
    tail: TailModel
    raw_axes: tuple[bool, ...]
    gain: tuple[float, ...]
    counts: dict[str, float]
    fingerprint: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def plain_noise(self) -> KFNoise:
        """The white-noise model as ``rts-cv-tuned``'s :class:`KFNoise`."""
        p = self.plain
        return KFNoise(
            q_std=tuple(p.q),
            r_std=tuple(p.s),
            r_depth=tuple(p.b),
            init_vel_std=tuple(np.where(np.arange(POSE_DIM) == YAW, 0.5, p.init_vel)),
        )

    def robust_model(self) -> RobustModel:
        """The robust smoother's model (``rts-robust-tuned``'s representation)."""
        return robust_from(self.params, self.tail, self.plain_noise())

    def summary(self) -> str:
        """One line: the fitted noise per axis at 20 m, ρ, tail and the raw axes."""
        s20 = self.params.sigma(np.array(20.0))
        parts = []
        for a, name in enumerate(POSE_FIELDS):
            unit = "°" if a == YAW else " m"
            sig = np.degrees(s20[a]) if a == YAW else s20[a]
            tag = " (raw)" if self.raw_axes[a] else ""
            parts.append(f"{name} σ(20 m) {sig:.3g}{unit} ρ {self.params.rho[a]:.2f}{tag}")
        t = self.tail
        return (
            f"self-fit on {self.fingerprint.get('n_tracks', '?')} tracks / "
            f"{self.fingerprint.get('n_detections', '?')} detections: "
            + ", ".join(parts)
            + f"; tail {t.prob:.2f} × {t.scale:.1f}; flips {100 * self.counts.get('flip_rate', 0):.1f} %"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "params": self.params.to_dict(),
            "plain": self.plain.to_dict(),
            "tail": {"prob": self.tail.prob, "scale": self.tail.scale, "persistence": self.tail.persistence},
            "raw_axes": list(self.raw_axes),
            "gain": list(self.gain),
            "counts": dict(self.counts),
            "fingerprint": self.fingerprint,
            "info": self.info,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "self-fit") -> SelfFit:
        try:
            t = d["tail"]
            return cls(
                params=AxisParams.from_dict(d["params"]),
                plain=AxisParams.from_dict(d["plain"]),
                tail=TailModel(float(t["prob"]), float(t["scale"]), float(t["persistence"])),
                raw_axes=tuple(bool(x) for x in d["raw_axes"]),
                gain=tuple(float(x) for x in d["gain"]),
                counts={k: float(v) for k, v in d["counts"].items()},
                fingerprint=dict(d.get("fingerprint", {})),
                info=dict(d.get("info", {})),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{source}: not a self-fit ({type(e).__name__}: {e})") from e


def self_fit(
    data: FitData,
    *,
    maxiter: int = 60,
    safety: bool = True,
    tail: bool = True,
) -> SelfFit:
    """Fit every parameter of the module docstring on ``data`` (no labels)."""
    t0 = time.perf_counter()
    p, ll = ml_fit(data, ar=True, maxiter=maxiter)
    pw, llw = ml_fit(data, ar=False, init=replace(p, rho=np.zeros(POSE_DIM)), maxiter=maxiter)
    tl = fit_tail_from_residuals(data, p) if tail else _NO_TAIL
    gain = heldout_gain(data, p) if safety else np.full(POSE_DIM, np.inf)
    # ρ at its cap: the axis's errors cannot be told from its motion (module docstring), keep it raw
    at_cap = np.asarray(p.rho, dtype=np.float64) >= RHO_CAP_SHARE * RHO_MAX
    # noise at the std floor up to 40 m: the measurements are exact as far as the fit can tell
    at_floor = np.all(p.sigma(np.array([0.0, 40.0])) <= 2.0 * STD_FLOOR, axis=0)
    raw = [
        bool(g <= GAIN_MIN) or (safety and bool(c or f))
        for g, c, f in zip(gain, at_cap, at_floor, strict=True)
    ]
    if not data.has_heading:
        raw[YAW] = True
    d = data.detected
    counts = {
        "flip_rate": data.n_flips / max(int(d.sum()), 1),
        "yaw_outlier_rate": data.n_yaw_outliers / max(int(d.sum()), 1),
        "has_heading": float(data.has_heading),
    }
    fit = SelfFit(
        params=p,
        plain=pw,
        tail=tl,
        raw_axes=tuple(raw),
        gain=tuple(float(g) for g in gain),
        counts=counts,
        info={
            "loglik_ar1": ll.tolist(),
            "loglik_white": llw.tolist(),
            "n_chunks": data.n_chunks,
            "rho_at_cap": [bool(c) for c in at_cap],
            "frames_per_axis": data.valid.sum(axis=(0, 1)).tolist(),
            "dt": DT,
        },
    )
    fp = fingerprint(fit, data)
    fit = replace(fit, fingerprint=fp, info={**fit.info, "seconds": time.perf_counter() - t0})
    LOG.info("%s (%.1f s)", fit.summary(), fit.info["seconds"])
    return fit
