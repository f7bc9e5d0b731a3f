"""A model-based smoother that knows how monocular detectors err: the engine and its pieces.

The measurement model of every pose axis a ∈ {x, y, z, θ} at frame t, given the car's true
trajectory ``p_t`` (a polynomial motion prior per axis)::

    z_t = p_t + c_t u_t + w_t,      u_t = ρ_a u_{t−1} + sqrt(1 − ρ_a²) η_t   (unit AR(1))
    c_t = σ_t sqrt(1 − f_w) m_t,    w_t ~ N(0, σ_t² f_w m_t²)

``σ_t`` is the axis's core error std at the (estimated) depth, ``f_w`` the white share of the
error variance, ``m_t`` the heavy-tail multiplier of the frame (1 when not in the tail state).
The augmented per-axis state is ``[p, ṗ, (p̈), u]`` (``u`` only with the AR(1) switch), so the
model stays linear-Gaussian given ``σ_t, m_t``: one batched Kalman filter / RTS smoother
(:func:`axis_filter`), all four axes at once as an (N, 4, s) batch, states padded with inert ones.

Per frame: ``x⁻ = F x``, ``P⁻ = F P Fᵀ + Q`` (Q = q_a² g gᵀ of the motion block, 1 − ρ² on u);
``h = e_p + c_t e_u``, ``S = h P⁻ hᵀ + r_t``, ``K = P⁻ hᵀ / S``, ``x = x⁻ + K (z − h x⁻)``,
``P = P⁻ − K h P⁻``. Backward: ``G = P Fᵀ (P⁻_{k+1})⁻¹``, ``x^s = x + G (x^s_{k+1} − x⁻_{k+1})``.

Two ways to pick ``r_t`` (and to start a track):

* **plain** (``PlainR``): ``σ_a = r_a + r_depth_a · max(x⁻_z, 0)`` at the z filter's *predicted*
  depth, no AR state, a track initialised from its first valid measurement without an update
  and the AB3DMOT heading-flip turn of the yaw prior — exactly the model-based
  :func:`~agents.kalman.smoother.rts_smooth` of :func:`~agents.kalman.models.make_spec` (a test
  checks 1e-10): the robust smoother with every switch off.
* **given** (``c``, ``r`` arrays (N, T, 4)): a prior ``[z, 0 …]`` with a diffuse position and an
  update at the first valid frame.

The heavy-tail multiplier ``m_t`` is estimated inside the forward pass from the innovations of
x, y, z pooled (the tail state is shared by the axes): a two-state hidden Markov chain
``s_t ∈ {1, s_tail}`` with stationary ``P(tail) = π`` and persistence λ is filtered with the
likelihood of the innovations under each scale, and the update uses
``m_t = (E[s_t⁻² | z_≤t])^{-1/2}`` (an IRLS / EM weight of the Student-like scale mixture).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import DT, POSE_DIM, YAW, Z, wrap_angle

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class PlainR:
    """The plain model's R: ``σ_a = r_a + r_depth_a · max(depth, 0)`` at the predicted depth, init
    ``P = diag(σ(z)², init_var)`` without update, AB3DMOT flip turn of the yaw prior."""

    r_std: FloatArray
    r_depth: FloatArray


@dataclass(frozen=True)
class TailModel:
    """Two-state heavy-tail chain: stationary ``prob``, error multiplier ``scale``, persistence λ."""

    prob: float
    scale: float
    persistence: float


def motion_blocks(
    orders: tuple[int, ...], q: FloatArray, rho: FloatArray | None, dt: float = DT
) -> tuple[FloatArray, FloatArray, int]:
    """Per-axis ``F`` and ``Q`` (4, s, s): polynomial blocks of ``orders`` padded to the largest
    (inert states: identity, no noise), then the AR(1) state (``rho`` given) as the last state."""
    sm = max(orders) + 1
    s = sm + (1 if rho is not None else 0)
    F = np.zeros((POSE_DIM, s, s))
    Q = np.zeros((POSE_DIM, s, s))
    fact = (1.0, 1.0, 2.0)
    for a, p in enumerate(orders):
        F[a] = np.eye(s)
        for i in range(p + 1):
            for j in range(i + 1, p + 1):
                F[a, i, j] = dt ** (j - i) / fact[j - i]
        g = np.asarray({0: [1.0], 1: [dt**2 / 2, dt], 2: [dt**2 / 2, dt, 1.0]}[p])
        Q[a, : p + 1, : p + 1] = q[a] ** 2 * np.outer(g, g)
        if rho is not None:
            F[a, -1, -1] = rho[a]
            Q[a, -1, -1] = 1.0 - rho[a] ** 2
    return F, Q, s


@dataclass(frozen=True)
class AxisResult:
    """Filtered and smoothed means (N, T, 4, s), the heavy-tail multipliers used (N, T), the
    per-axis started mask (N, T, 4) and each axis's innovation log-likelihood (N, 4),
    ``Σ_t −½ (y_t² / S_t + log S_t)`` over its updates (the first frame's included)."""

    x: FloatArray
    xs: FloatArray | None
    mult: FloatArray
    started: BoolArray
    loglik: FloatArray


def axis_filter(
    z: FloatArray,
    valid: BoolArray,
    F: FloatArray,
    Q: FloatArray,
    init_var: FloatArray,
    *,
    plain: PlainR | None = None,
    c: FloatArray | None = None,
    r: FloatArray | None = None,
    ar: bool = False,
    tail: TailModel | None = None,
    wrap_yaw: bool = False,
    heading_flip: bool = False,
    smoother: bool = True,
    pos_var0: float = 1e6,
) -> AxisResult:
    """The per-axis filter (and RTS smoother) of the module docstring over N windows.

    Args:
        z: (N, T, 4) measurements (yaw continuous unless ``wrap_yaw``).  valid: (N, T, 4).
        F, Q: (4, s, s) from :func:`motion_blocks`.  init_var: (4, s) prior variances of the
            non-position states at a track's start (position: ``pos_var0`` or plain R).
        plain: the plain model's R (then ``c``, ``r``, ``ar``, ``tail`` are unused).
        c: (N, T, 4) AR(1) loadings (with ``ar``).  r: (N, T, 4) white variances.
        tail: the heavy-tail chain, or None (multiplier 1).
        heading_flip: AB3DMOT's turn of the yaw prior by π where |wrap(z_θ − x⁻_θ)| > π/2.
    """
    n, t, _ = z.shape
    s = F.shape[-1]
    FT = np.swapaxes(F, -1, -2)
    yaw = np.zeros(POSE_DIM, dtype=bool)
    yaw[YAW] = True
    x = np.zeros((n, POSE_DIM, s))
    P = np.tile(np.eye(s), (n, POSE_DIM, 1, 1))
    started = np.zeros((n, POSE_DIM), dtype=bool)
    xs_f = np.empty((t, n, POSE_DIM, s))
    Ps_f = np.empty((t, n, POSE_DIM, s, s))
    xp_f = np.empty((t, n, POSE_DIM, s))
    Pp_f = np.empty((t, n, POSE_DIM, s, s))
    st_f = np.empty((t, n, POSE_DIM), dtype=bool)
    mult = np.ones((n, t))
    p_tail = np.full(n, tail.prob if tail is not None else 0.0)
    loglik = np.zeros((n, POSE_DIM))
    h0 = np.zeros((n, POSE_DIM, s))  # the measurement row: position 1 (and the AR(1) loading, per frame)
    h0[..., 0] = 1.0
    for k in range(t):
        zk, vk = z[:, k], valid[:, k]
        xp = np.einsum("aij,naj->nai", F, x)
        if wrap_yaw:
            xp[:, YAW, 0] = wrap_angle(xp[:, YAW, 0])
        Pp = F @ P @ FT + Q
        keep = ~started
        if keep.any():  # (all started: the where would return xp, Pp themselves)
            xp = np.where(keep[..., None], x, xp)
            Pp = np.where(keep[..., None, None], P, Pp)
        h = h0.copy()
        if plain is not None:
            sig = plain.r_std + plain.r_depth * np.maximum(xp[:, Z, 0], 0.0)[:, None]
            rk = sig**2
        else:
            assert r is not None
            rk = r[:, k].copy()
            if ar:
                assert c is not None
                h[..., -1] = c[:, k]
        upd = vk & started
        if heading_flip:
            d = wrap_angle(zk[:, YAW] - xp[:, YAW, 0])
            fl = upd[:, YAW] & (np.abs(d) > np.pi / 2)
            xp[fl, YAW, 0] = wrap_angle(xp[fl, YAW, 0] + np.pi)
        hP = np.einsum("nai,naij->naj", h, Pp)
        S = np.einsum("naj,naj->na", hP, h) + rk
        y = zk - np.einsum("nai,nai->na", h, xp)
        if wrap_yaw:
            y[:, YAW] = wrap_angle(y[:, YAW])
        if tail is not None and plain is None:
            # likelihood of the x, y, z innovations under the core and the tail scale (pooled)
            ht = h.copy()
            if ar:
                ht[..., -1] *= tail.scale
            St = np.einsum("naj,naj->na", np.einsum("nai,naij->naj", ht, Pp), ht) + rk * tail.scale**2
            pos = slice(0, 3)
            ok = upd[:, pos]
            y2 = y[:, pos] ** 2
            l1 = np.where(ok, -0.5 * (y2 / S[:, pos] + np.log(S[:, pos])), 0.0).sum(1)
            l2 = np.where(ok, -0.5 * (y2 / St[:, pos] + np.log(St[:, pos])), 0.0).sum(1)
            lam = tail.persistence
            prior = lam * p_tail + (1.0 - lam) * tail.prob
            lr = np.log(np.maximum(1.0 - prior, 1e-300)) + l1 - np.log(np.maximum(prior, 1e-300)) - l2
            post = 1.0 / (1.0 + np.exp(np.clip(lr, -700, 700)))
            post = np.where(ok.any(1), post, prior)
            p_tail = post
            m2 = 1.0 / ((1.0 - post) + post / tail.scale**2)
            mult[:, k] = np.sqrt(m2)
            rk = rk * m2[:, None]
            if ar:
                h[..., -1] = h[..., -1] * np.sqrt(m2)[:, None]
            hP = np.einsum("nai,naij->naj", h, Pp)
            S = np.einsum("naj,naj->na", hP, h) + rk
        K = hP / S[..., None]  # P⁻ hᵀ / S (P⁻ symmetric)
        yk = np.where(upd, y, 0.0)
        loglik -= 0.5 * np.where(upd, yk**2 / S + np.log(np.where(upd, S, 1.0)), 0.0)
        xn = xp + K * yk[..., None]
        if wrap_yaw:
            xn[:, YAW, 0] = wrap_angle(xn[:, YAW, 0])
        Pn = Pp - K[..., :, None] * hP[..., None, :]
        Pn = 0.5 * (Pn + np.swapaxes(Pn, -1, -2))
        if upd.all():  # (every axis updated: the where would return xn, Pn themselves)
            x, P = xn, Pn
        else:
            x = np.where(upd[..., None], xn, xp)
            P = np.where(upd[..., None, None], Pn, Pp)
        init = vk & ~started
        if init.any():
            xi = np.zeros((n, POSE_DIM, s))
            zi = np.where(yaw, wrap_angle(zk), zk) if wrap_yaw else zk
            xi[..., 0] = zi
            Pi = np.zeros((n, POSE_DIM, s, s))
            idx = np.arange(s)
            Pi[..., idx, idx] = init_var
            if plain is not None:
                sig0 = plain.r_std + plain.r_depth * np.maximum(zk[:, Z], 0.0)[:, None]
                Pi[..., 0, 0] = sig0**2
                x = np.where(init[..., None], xi, x)
                P = np.where(init[..., None, None], Pi, P)
            else:
                Pi[..., 0, 0] = pos_var0
                hi = np.zeros((n, POSE_DIM, s))
                hi[..., 0] = 1.0
                if ar:
                    hi[..., -1] = h[..., -1]
                hPi = np.einsum("nai,naij->naj", hi, Pi)
                Si = np.einsum("naj,naj->na", hPi, hi) + rk
                Ki = hPi / Si[..., None]
                yi = zi - np.einsum("nai,nai->na", hi, xi)
                loglik -= 0.5 * np.where(init, yi**2 / Si + np.log(np.where(init, Si, 1.0)), 0.0)
                xi2 = xi + Ki * yi[..., None]
                Pi2 = Pi - Ki[..., :, None] * hPi[..., None, :]
                Pi2 = 0.5 * (Pi2 + np.swapaxes(Pi2, -1, -2))
                x = np.where(init[..., None], xi2, x)
                P = np.where(init[..., None, None], Pi2, P)
        started = started | init
        xs_f[k], Ps_f[k], xp_f[k], Pp_f[k], st_f[k] = x, P, xp, Pp, started
    xf = np.moveaxis(xs_f, 0, 1)
    stf = np.moveaxis(st_f, 0, 1)
    if not smoother:
        return AxisResult(xf, None, mult, stf, loglik)
    Finv = np.linalg.inv(F)
    xsm = np.empty_like(xs_f)
    xsm[t - 1] = xs_f[t - 1]
    for k in range(t - 2, -1, -1):
        Gt = np.linalg.solve(Pp_f[k + 1], F @ Ps_f[k])  # Gᵀ = P⁻⁻¹ F P
        dx = xsm[k + 1] - xp_f[k + 1]
        if wrap_yaw:
            dx[:, YAW, 0] = wrap_angle(dx[:, YAW, 0])
        xk = xs_f[k] + np.einsum("naji,naj->nai", Gt, dx)
        if not st_f[k].all():  # before a track's start: the motion model run backwards
            back = np.einsum("aij,naj->nai", Finv, xsm[k + 1])
            xk = np.where(st_f[k][..., None], xk, back)
        if wrap_yaw:
            xk[:, YAW, 0] = wrap_angle(xk[:, YAW, 0])
        xsm[k] = xk
    return AxisResult(xf, np.moveaxis(xsm, 0, 1), mult, stf, loglik)


def clean_yaw(
    yaw: FloatArray,
    valid: BoolArray,
    *,
    causal: bool = False,
    bandwidth: float = 3.0,
    outlier_deg: float = 20.0,
) -> tuple[FloatArray, BoolArray, BoolArray]:
    """Resolve heading flips and yaw outliers by consistency with the neighbouring frames.

    A flip (θ + π) is invisible in the doubled angle 2θ, an outlier is not. Per window:

    1. a robust local mean of ``(cos 2θ̂, sin 2θ̂)`` over valid frames (Gaussian kernel of
       ``bandwidth`` frames; twice re-weighted by agreement) gives a reference axis ``ψ_t`` (mod π),
       unwrapped along time;
    2. a frame whose 2θ̂ lies more than 2·``outlier_deg`` from 2ψ is an *outlier* (dropped);
    3. the heading ``ψ_t`` or ``ψ_t + π`` that most remaining frames agree with (``cos(θ̂ − ψ) > 0``)
       is the car's; frames on the other side are *flips* and turned by π.

    ``causal=True`` uses frames ≤ t only (one-sided kernel, a running vote) for frame t.

    Returns ``(θ (N, T) continuous along time, valid & ~outlier, flipped)``.
    """
    n, t = yaw.shape
    v = valid.astype(np.float64)
    c2, s2 = np.cos(2 * yaw) * v, np.sin(2 * yaw) * v
    lag = np.arange(t)[:, None] - np.arange(t)[None, :]  # t − s
    K = np.exp(-0.5 * (lag / bandwidth) ** 2)
    if causal:
        K = np.where(lag >= 0, K, 0.0)
    w = v.copy()
    ref2 = np.zeros((n, t))
    for _ in range(3):
        mc = (w * c2) @ K.T
        ms = (w * s2) @ K.T
        ref2 = np.arctan2(ms, mc)
        d2 = wrap_angle(2 * yaw - ref2)
        w = v * np.exp(-0.5 * (d2 / 0.35) ** 2)
    d2 = wrap_angle(2 * yaw - ref2)
    outlier = valid & (np.abs(d2) > 2 * np.deg2rad(outlier_deg))
    good = valid & ~outlier
    psi = np.unwrap(ref2, axis=1) / 2.0
    agree = np.cos(yaw - psi) > 0
    votes = np.where(good, np.where(agree, 1.0, -1.0), 0.0)
    tally = np.cumsum(votes, axis=1) if causal else np.repeat(votes.sum(1, keepdims=True), t, axis=1)
    head = psi + np.where(tally >= 0, 0.0, np.pi)
    off = wrap_angle(yaw - head)
    flipped = good & (np.abs(off) > np.pi / 2)
    off = np.where(flipped, wrap_angle(off + np.pi), off)
    cont = head + off
    return cont, good, flipped
