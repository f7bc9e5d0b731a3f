"""The KF / RTS fitting objectives in torch (float64), differentiable (optimised by `fastfit`).

**Why it is cheap: the model decouples per axis.** Every :func:`~agents.kalman.models.make_spec`
filter has a block-diagonal F and Q (one polynomial block per pose axis), ``H = [I_4 | 0]``, a
diagonal R and a block-diagonal initial covariance, so its covariance stays block-diagonal and
its innovation covariance diagonal: the joint KF *is* four independent scalar-measurement
filters. The only couplings are that R of every axis is evaluated at the z filter's predicted
depth, ``σ_a = r_a + r_depth_a · max(x⁻_z, 0)``, and the heading-flip correction of the yaw
prior, both reproduced here. Each axis state ``[p, ṗ, p̈][: order + 1]`` is padded to the
largest order with inert states (identity transition, no noise, no coupling), so all four
axes run as one (N, 4, s, s) batch. Per frame k and axis a (scalar measurement z)::

    x⁻ = F x,   P⁻ = F P Fᵀ + Q                   (yaw wrapped)
    S = P⁻₀₀ + σ_a(x⁻_z)²,   K = P⁻[:, 0] / S
    y = z − x⁻₀ (yaw: wrapped, prior turned by π first where |y| > π/2)
    x = x⁻ + K y,   P = P⁻ − K P⁻[0, :]          (symmetrised)
    ℓ = −½ Σ_a (y_a² / S_a + log S_a) − 2 log 2π

and the RTS pass ``G = P Fᵀ (P⁻_{k+1})⁻¹``, ``x^s_k = x_k + G (x^s_{k+1} − x⁻_{k+1})``
(backward prediction ``F⁻¹ x^s_{k+1}`` before a track starts), exactly as
:func:`~agents.kalman.smoother.rts_smooth`. Objectives equal :func:`agents.kalman.fit.negative_loglik`
and :func:`agents.kalman.fit.mean_paper_loss` to rounding (tests check 1e-9), with the same
parameterisation (:func:`~agents.kalman.fit.noise_to_theta`), bounds and starting point.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
import torch

from agents.inputs import check_windows
from agents.kalman.fit import _LOG_HI, _LOG_LO
from agents.kalman.models import KFNoise
from agents.kalman.params import FitSettings
from kalpose_env.geometry import POSE_DIM, YAW, Z

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
_LOG_2PI: Final[float] = float(np.log(2.0 * np.pi))
_PI: Final[float] = float(np.pi)


def _wrap(a: torch.Tensor) -> torch.Tensor:
    """``wrap_angle`` in torch: ``(a + π) mod 2π − π`` (gradient 1)."""
    return torch.remainder(a + _PI, 2.0 * _PI) - _PI


@dataclass(frozen=True)
class AxisLayout:
    """The per-axis blocks of a motion model, padded to ``s`` states per axis.

    ``F`` (4, s, s) transition blocks, ``Finv`` their inverses, ``G`` (4, s, s) the unit process
    noise blocks (``Q_a = q_a² G_a``), ``init_idx`` (4, s−1) which entry of the (vel, acc) init
    vector each non-pose state takes (−1: an inert padding state, variance 1).
    """

    F: torch.Tensor
    Finv: torch.Tensor
    G: torch.Tensor
    orders: tuple[int, ...]
    s: int

    @classmethod
    def of(cls, settings: FitSettings) -> AxisLayout:
        motion = settings.motion()
        orders = motion.axis_orders
        s = max(orders) + 1
        dt = motion.dt
        F = np.zeros((POSE_DIM, s, s))
        G = np.zeros((POSE_DIM, s, s))
        fact = (1.0, 1.0, 2.0)
        for a, p in enumerate(orders):
            F[a] = np.eye(s)
            for i in range(p + 1):
                for j in range(i + 1, p + 1):
                    F[a, i, j] = dt ** (j - i) / fact[j - i]
            g = {0: [1.0], 1: [dt**2 / 2, dt], 2: [dt**2 / 2, dt, 1.0]}[p]
            G[a, : p + 1, : p + 1] = np.outer(g, g)
        Finv = np.linalg.inv(F)
        t = torch.float64
        return cls(torch.tensor(F, dtype=t), torch.tensor(Finv, dtype=t), torch.tensor(G, dtype=t), orders, s)


@dataclass(frozen=True)
class Windows:
    """Fitting windows prepared once: measurements (T, N, 4) time-major, masks that do not depend
    on the noise (valid, initialised here, updated here, started), the GT and scoring mask."""

    z: torch.Tensor
    valid: torch.Tensor
    init: torch.Tensor
    upd: torch.Tensor
    pred: torch.Tensor
    started: BoolArray
    any_started: BoolArray
    n_updated: int
    all_pred: tuple[bool, ...]
    gt: torch.Tensor | None
    score: torch.Tensor | None

    @classmethod
    def of(cls, meas: npt.ArrayLike, detected: npt.ArrayLike, gt: npt.ArrayLike | None = None) -> Windows:
        z, valid = check_windows(meas, detected)
        det = np.asarray(detected, dtype=bool)
        started = np.cumsum(valid, axis=1) > 0  # (N, T) an estimate exists after frame k
        before = np.concatenate([np.zeros((len(z), 1), bool), started[:, :-1]], axis=1)
        init = valid & ~before
        upd = valid & before
        t = torch.float64
        tm = np.moveaxis
        g = None if gt is None else torch.tensor(np.asarray(gt, dtype=np.float64), dtype=t)
        sel = det if det.any() else np.ones_like(det)
        return cls(
            z=torch.tensor(tm(z, 1, 0).copy(), dtype=t),
            valid=torch.tensor(tm(valid, 1, 0).copy()),
            init=torch.tensor(tm(init, 1, 0).copy()),
            upd=torch.tensor(tm(upd, 1, 0).copy()),
            pred=torch.tensor(tm(before, 1, 0).copy()),
            started=started,
            any_started=np.asarray(started.any(axis=1)),
            n_updated=max(int(upd.sum()), 1),
            all_pred=tuple(bool(v) for v in np.asarray(before.all(axis=0))),
            gt=g,
            score=None if gt is None else torch.tensor(sel),
        )


@dataclass(frozen=True)
class TorchNoise:
    """Noise scales as torch tensors (4,) each: q, r, r_depth, init_vel, init_acc."""

    q: torch.Tensor
    r: torch.Tensor
    rd: torch.Tensor
    vel: torch.Tensor
    acc: torch.Tensor


def _noise_from_theta(
    theta: torch.Tensor, settings: FitSettings, base: KFNoise, *, fit_r: bool
) -> TorchNoise:
    """The torch twin of :func:`agents.kalman.fit.theta_to_noise`."""
    t = torch.float64
    v = torch.exp(torch.clamp(theta, _LOG_LO, _LOG_HI))
    q = v[:4]
    if fit_r:
        r, i = v[4:8], 8
    else:
        r, i = torch.tensor(base.r_std, dtype=t), 4
    if settings.depth_dependent:
        rd = v[i : i + 4]
        i += 4
    else:
        rd = torch.zeros(POSE_DIM, dtype=t)
    nv = 3 if settings.yaw_order == 0 else POSE_DIM
    vel = torch.cat([v[i : i + nv], torch.tensor(base.init_vel_std[nv:], dtype=t)])
    return TorchNoise(q, r, rd, vel, torch.tensor(base.init_acc_std, dtype=t))


def _noise_tensors(noise: KFNoise, settings: FitSettings) -> TorchNoise:
    t = torch.float64
    rd = noise.r_depth if settings.depth_dependent else (0.0,) * POSE_DIM
    return TorchNoise(
        torch.tensor(noise.q_std, dtype=t),
        torch.tensor(noise.r_std, dtype=t),
        torch.tensor(rd, dtype=t),
        torch.tensor(noise.init_vel_std, dtype=t),
        torch.tensor(noise.init_acc_std, dtype=t),
    )


@dataclass
class TorchFilterOut:
    """Per-frame outputs, lists over T: means ``x[k][i]`` (N, 4) per state i, covariances
    ``P[k][i][j]`` (N, 4), the priors likewise, and ``loglik`` (N, T)."""

    x: list[list[torch.Tensor]]
    P: list[list[list[torch.Tensor]]]
    x_prior: list[list[torch.Tensor]]
    P_prior: list[list[list[torch.Tensor]]]
    loglik: torch.Tensor


def _entries(lay: AxisLayout) -> tuple[list[list[torch.Tensor | None]], list[list[torch.Tensor | None]]]:
    """F and G as per-entry (4,) vectors over the axes, None where zero for every axis (skipped)."""
    s = lay.s

    def ent(M: torch.Tensor) -> list[list[torch.Tensor | None]]:
        return [
            [M[:, i, j] if bool(M[:, i, j].abs().sum() > 0) else None for j in range(s)] for i in range(s)
        ]

    return ent(lay.F), ent(lay.G)


def torch_filter(
    w: Windows, noise: TorchNoise, lay: AxisLayout, settings: FitSettings, *, keep: bool = False
) -> TorchFilterOut:
    """The decoupled per-axis KF (module docstring) over prepared windows, written entry by
    entry on (N, 4) tensors (s ≤ 3 states per axis: a handful of element-wise ops per frame)."""
    T, n, _ = w.z.shape
    s = lay.s
    t = torch.float64
    Fe, Ge = _entries(lay)
    q2 = noise.q**2
    Qe: list[list[torch.Tensor | None]] = [[None] * s for _ in range(s)]
    for i in range(s):
        for j in range(s):
            g = Ge[i][j]
            if g is not None:
                Qe[i][j] = q2 * g
    # initial variance of the derivative states (vel, acc), 1 for padding states
    init_var: list[torch.Tensor] = []
    for j in range(1, s):
        vals = []
        for a, p in enumerate(lay.orders):
            if j <= p:
                vals.append((noise.vel[a] if j == 1 else noise.acc[a]) ** 2)
            else:
                vals.append(torch.ones((), dtype=t))
        init_var.append(torch.stack(vals))
    yaw = torch.zeros(POSE_DIM, dtype=torch.bool)
    yaw[YAW] = True
    wrap, flip = settings.wrap_yaw, settings.heading_flip
    zero = torch.zeros(n, POSE_DIM, dtype=t)
    one = torch.ones(n, POSE_DIM, dtype=t)
    x = [zero for _ in range(s)]
    P = [[one if i == j else zero for j in range(s)] for i in range(s)]

    def wrap_yaw(v: torch.Tensor) -> torch.Tensor:
        return torch.where(yaw, _wrap(v), v)

    xs, Ps, xps, Pps, lls = [], [], [], [], []
    for k in range(T):
        zk = w.z[k]
        pm = w.pred[k][:, None]
        # predict: x⁻ = F x, P⁻ = F P Fᵀ + Q
        xp = []
        for i in range(s):
            v = x[i]
            for j in range(i + 1, s):
                f = Fe[i][j]
                if f is not None:
                    v = v + f * x[j]
            xp.append(v)
        if wrap:
            xp[0] = wrap_yaw(xp[0])
        FP = [
            [sum_terms([(Fe[i][m], P[m][j]) for m in range(s) if m != i], P[i][j]) for j in range(s)]
            for i in range(s)
        ]
        Pp = [[zero for _ in range(s)] for _ in range(s)]
        for i in range(s):
            for j in range(i, s):
                v = sum_terms([(Fe[j][m], FP[i][m]) for m in range(s) if m != j], FP[i][j])
                qij = Qe[i][j]
                if qij is not None:
                    v = v + qij
                Pp[i][j] = v
                Pp[j][i] = v
        if not w.all_pred[k]:  # some tracks have not started: they keep x, P
            xp = [torch.where(pm, xp[i], x[i]) for i in range(s)]
            Pp = [[torch.where(pm, Pp[i][j], P[i][j]) for j in range(s)] for i in range(s)]
        # update with R at the predicted depth
        sig = noise.r + noise.rd * torch.clamp(xp[0][:, Z : Z + 1], min=0.0)  # (N, 4)
        S = Pp[0][0] + sig * sig
        Sinv = 1.0 / S
        K = [Pp[i][0] * Sinv for i in range(s)]
        upd = w.upd[k]
        u2 = upd[:, None]
        x0 = xp[0]
        if flip:
            d = _wrap(zk - x0)
            flipped = u2 & yaw & (d.detach().abs() > _PI / 2)
            x0 = torch.where(flipped, _wrap(x0 + _PI), x0)
            xp[0] = x0
        y = zk - x0
        if wrap:
            y = wrap_yaw(y)
        y = torch.where(u2, y, zero)
        xn = [xp[i] + K[i] * y for i in range(s)]
        if wrap:
            xn[0] = wrap_yaw(xn[0])
        ll = -0.5 * ((y * y * Sinv).sum(-1) + torch.log(S).sum(-1) + POSE_DIM * _LOG_2PI)
        lls.append(torch.where(upd, ll, torch.zeros_like(ll)))
        x = [torch.where(u2, xn[i], xp[i]) for i in range(s)]
        P = [[zero for _ in range(s)] for _ in range(s)]
        for i in range(s):
            for j in range(i, s):
                v = Pp[i][j] - K[i] * Pp[0][j]
                if i != j:  # symmetrised as the numpy filter does
                    v = 0.5 * (v + (Pp[j][i] - K[j] * Pp[0][i]))
                v = torch.where(u2, v, Pp[i][j])
                P[i][j] = v
                P[j][i] = v
        # initialise at the first valid measurement: x = [z, 0 …], P = diag(R(z), init²)
        init = w.init[k]
        if bool(init.any()):
            i2 = init[:, None]
            zi = wrap_yaw(zk) if wrap else zk
            sig0 = noise.r + noise.rd * torch.clamp(zk[:, Z : Z + 1], min=0.0)
            x = [torch.where(i2, zi if i == 0 else zero, x[i]) for i in range(s)]
            for i in range(s):
                for j in range(s):
                    if i != j:
                        P[i][j] = torch.where(i2, zero, P[i][j])
                    else:
                        diag = sig0 * sig0 if i == 0 else init_var[i - 1].expand(n, -1)
                        P[i][i] = torch.where(i2, diag, P[i][i])
        if keep:
            xs.append(x)
            Ps.append(P)
            xps.append(xp)
            Pps.append(Pp)
    return TorchFilterOut(xs, Ps, xps, Pps, torch.stack(lls, dim=1))


def sum_terms(terms: list[tuple[torch.Tensor | None, torch.Tensor]], diag: torch.Tensor) -> torch.Tensor:
    """``Σ_m F[i][m] · A[m]`` with F's diagonal 1 (``diag`` = the m = i term): ``terms`` holds the
    off-diagonal pairs ``(F[i][m], A[m])``, zero entries (None) skipped."""
    v = diag
    for f, a in terms:
        if f is not None:
            v = v + f * a
    return v


def _sym_inv(A: list[list[torch.Tensor]]) -> list[list[torch.Tensor]]:
    """Inverse of symmetric s × s matrices given entry by entry (s ≤ 3), by cofactors."""
    s = len(A)
    if s == 1:
        return [[1.0 / A[0][0]]]
    if s == 2:
        det = A[0][0] * A[1][1] - A[0][1] * A[0][1]
        return [[A[1][1] / det, -A[0][1] / det], [-A[0][1] / det, A[0][0] / det]]
    if s != 3:
        raise ValueError(f"at most 3 states per axis, got {s}")
    a, b, c = A[0][0], A[0][1], A[0][2]
    d, e, f = A[1][1], A[1][2], A[2][2]
    c00, c01, c02 = d * f - e * e, c * e - b * f, b * e - c * d
    c11, c12, c22 = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * c00 + b * c01 + c * c02
    C = [[c00, c01, c02], [c01, c11, c12], [c02, c12, c22]]
    return [[C[i][j] / det for j in range(3)] for i in range(3)]


def torch_smooth(
    out: TorchFilterOut, w: Windows, lay: AxisLayout, settings: FitSettings
) -> list[list[torch.Tensor]]:
    """RTS means ``xs[k][i]`` (N, 4) over a kept :func:`torch_filter` output (module docstring)."""
    T = len(out.x)
    s = lay.s
    Fe, _ = _entries(lay)
    Fi = [[lay.Finv[:, i, j] for j in range(s)] for i in range(s)]
    st = torch.tensor(w.started)
    yaw = torch.zeros(POSE_DIM, dtype=torch.bool)
    yaw[YAW] = True
    xs: list[list[torch.Tensor]] = [[] for _ in range(T)]
    xs[T - 1] = out.x[T - 1]
    for k in range(T - 2, -1, -1):
        Pk, Ppi = out.P[k], _sym_inv(out.P_prior[k + 1])
        # P Fᵀ: (P Fᵀ)[i][m] = Σ_j P[i][j] F[m][j]
        PFt = [
            [sum_terms([(Fe[m][j], Pk[i][j]) for j in range(s) if j != m], Pk[i][m]) for m in range(s)]
            for i in range(s)
        ]
        G = [[sum(PFt[i][m] * Ppi[m][j] for m in range(s)) for j in range(s)] for i in range(s)]
        dx = [xs[k + 1][i] - out.x_prior[k + 1][i] for i in range(s)]
        if settings.wrap_yaw:
            dx[0] = torch.where(yaw, _wrap(dx[0]), dx[0])
        sk = st[:, k, None]
        xk = []
        for i in range(s):
            v = out.x[k][i] + sum(G[i][j] * dx[j] for j in range(s))
            back = sum(Fi[i][j] * xs[k + 1][j] for j in range(s))
            xk.append(torch.where(sk, v, back))
        if settings.wrap_yaw:
            xk[0] = torch.where(yaw, _wrap(xk[0]), xk[0])
        xs[k] = xk
    return xs


def torch_poses(
    w: Windows, noise: TorchNoise, lay: AxisLayout, settings: FitSettings, *, smoother: bool
) -> torch.Tensor:
    """Pose estimates (N, T, 4) as :func:`agents.kalman.estimate.estimate_poses` gives them."""
    out = torch_filter(w, noise, lay, settings, keep=True)
    n, T = w.started.shape
    st = torch.tensor(w.started)
    have = torch.tensor(w.any_started)
    if smoother:
        pose = torch.stack([xk[0] for xk in torch_smooth(out, w, lay, settings)], dim=1)
        pose = torch.where(have[:, None, None], pose, torch.zeros_like(pose))
        return torch.nan_to_num(pose)
    x = torch.stack([xk[0] for xk in out.x], dim=1)  # (N, T, 4)
    x = torch.where(st[..., None], x, torch.zeros_like(x))
    first = torch.tensor(np.argmax(w.started, axis=1))
    first_pose = x[torch.arange(n), first]
    pre = torch.arange(T)[None, :] < first[:, None]
    out_pose = torch.where(pre[..., None], first_pose[:, None, :], x)
    return torch.where(have[:, None, None], out_pose, torch.zeros_like(out_pose))


def torch_nll(w: Windows, noise: TorchNoise, lay: AxisLayout, settings: FitSettings) -> torch.Tensor:
    """Mean negative innovation log-likelihood per updated frame (= ``fit.negative_loglik``)."""
    return -torch_filter(w, noise, lay, settings).loglik.sum() / w.n_updated


def torch_paper_loss(
    w: Windows, noise: TorchNoise, lay: AxisLayout, settings: FitSettings, *, smoother: bool
) -> torch.Tensor:
    """Mean paper loss over the detected frames (= ``fit.mean_paper_loss``)."""
    assert w.gt is not None and w.score is not None
    est = torch_poses(w, noise, lay, settings, smoother=smoother)
    d = est - w.gt
    loss = d[..., :3].abs().sum(-1) + 1.0 - torch.cos(d[..., YAW])
    return loss[w.score].mean()


def objective_and_grad(
    theta: FloatArray,
    w: Windows,
    settings: FitSettings,
    base: KFNoise,
    objective: str,
    lay: AxisLayout | None = None,
) -> tuple[float, FloatArray]:
    """Value and exact gradient of ``objective`` at log-scales ``theta`` (fit's parameterisation)."""
    lay = lay or AxisLayout.of(settings)
    th = torch.tensor(np.asarray(theta, dtype=np.float64), requires_grad=True)
    fit_r = objective == "ml"
    nz = _noise_from_theta(th, settings, base, fit_r=fit_r)
    if objective == "ml":
        val = torch_nll(w, nz, lay, settings)
    else:
        val = torch_paper_loss(w, nz, lay, settings, smoother=objective == "paper-rts")
    (g,) = torch.autograd.grad(val, th)
    return float(val.detach()), g.numpy().astype(np.float64)


def evaluate_objective(
    noise: KFNoise,
    settings: FitSettings,
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    gt: npt.ArrayLike | None,
    objective: str,
) -> float:
    """The objective of a given noise (no gradient), for comparisons with the scipy fit."""
    w = Windows.of(meas, detected, gt)
    lay = AxisLayout.of(settings)
    with torch.no_grad():
        nz = _noise_tensors(noise, settings)
        if objective == "ml":
            return float(torch_nll(w, nz, lay, settings))
        return float(torch_paper_loss(w, nz, lay, settings, smoother=objective == "paper-rts"))
