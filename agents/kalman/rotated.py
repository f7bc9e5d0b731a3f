"""The exact world-frame filter and smoother: the translation block and the yaw block.

In the world frame (:mod:`agents.frame`) the detector's noise is rotated into the filter's frame,
``R_f = J R(z_cam) Jᵀ`` with ``J = blockdiag(A, 1)`` and ``A`` the camera's rotation
(:class:`~agents.kalman.filter.MeasurementFrame`). A turning camera mixes x, y and z in ``R_f``,
so the per-axis split of :mod:`agents.kalman.peraxis` no longer holds: the covariance of the
position axes becomes one coupled block. The yaw still is its own block (``J`` is 1 there and
its cross terms are 0), so the state splits exactly into two groups:

* the translation group, the x, y and z blocks together (3B states, a 3-vector measurement);
* the yaw group (B states, a scalar measurement; R at the camera depth of the predicted position).

Both run elementwise over the N windows (every matrix entry one (N,) vector, products with the
model's zeros skipped), the 3 × 3 innovation covariance inverted by an elementwise Cholesky
factorisation — the same recursion as the dense :func:`~agents.kalman.filter.spec_step` with a
measurement frame, without the (N, 7, 7) stacked products and solves. Means only: the
log-likelihood and the covariances stay with the dense path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from agents.kalman.filter import MeasurementFrame
from agents.kalman.peraxis import AxisBlocks, spd_solve, sym_inverse
from agents.kalman.spec import KFSpec
from kalpose_env.geometry import angle_diff, wrap_angle

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class _Group:
    """One group of blocks: ``F``, ``Q``, ``Finv`` (s, s) block-diagonal over its axes,
    ``meas`` the state positions of its measured entries (one per axis, in ``axes`` order),
    ``init_var`` (s,) the start variances (measured entries unused)."""

    axes: tuple[int, ...]
    F: FloatArray
    Q: FloatArray
    Finv: FloatArray
    meas: tuple[int, ...]
    init_var: FloatArray

    @classmethod
    def of(cls, blocks: AxisBlocks, axes: tuple[int, ...]) -> _Group:
        b = blocks.size
        s = b * len(axes)
        F, Q, Finv = np.zeros((s, s)), np.zeros((s, s)), np.zeros((s, s))
        init_var = np.ones(s)
        for g, a in enumerate(axes):
            sl = slice(g * b, (g + 1) * b)
            F[sl, sl], Q[sl, sl], Finv[sl, sl] = blocks.F[a], blocks.Q[a], blocks.Finv[a]
            init_var[sl] = blocks.init_var[a]
        return cls(axes, F, Q, Finv, tuple(g * b for g in range(len(axes))), init_var)


def _matvec(M: FloatArray, v: FloatArray) -> FloatArray:
    """``M v`` for a constant (s, s) M and vectors v (s, N), zeros skipped."""
    s = M.shape[0]
    out = np.zeros(v.shape)
    for i in range(s):
        for j in range(s):
            c = M[i, j]
            if c == 1.0:
                out[i] += v[j]
            elif c != 0.0:
                out[i] += c * v[j]
    return out


def _predict_cov(F: FloatArray, Q: FloatArray, P: FloatArray) -> FloatArray:
    """``F P Fᵀ + Q`` for a constant F, Q (s, s) and covariances P (s, s, N), zeros skipped."""
    s = F.shape[0]
    FP = np.zeros(P.shape)
    for i in range(s):
        for j in range(s):
            c = F[i, j]
            if c == 1.0:
                FP[i] += P[j]
            elif c != 0.0:
                FP[i] += c * P[j]
    out = np.empty(P.shape)
    for i in range(s):
        for j in range(i, s):
            v = np.zeros(P.shape[-1])
            for l_ in range(s):
                c = F[j, l_]
                if c == 1.0:
                    v += FP[i, l_]
                elif c != 0.0:
                    v += c * FP[i, l_]
            if Q[i, j] != 0.0:
                v += Q[i, j]
            out[i, j] = v
            out[j, i] = v
    return out


def rotated_estimate(
    spec: KFSpec,
    blocks: AxisBlocks,
    z: FloatArray,
    valid: BoolArray,
    frames: MeasurementFrame,
    *,
    smoother: bool = False,
) -> tuple[FloatArray, BoolArray]:
    """Poses (N, T, 4) and the started mask (N, T) of the world-frame filter or RTS smoother
    (module docstring) over checked windows ``z`` (N, T, 4) in the filter's frame (0 and
    ``valid`` False where missing), ``frames`` the camera of every frame ((N, T) rows).

    The recursion of :func:`~agents.kalman.filter.spec_step` with ``frame``: predict, R at the
    camera depth of the prediction rotated into the filter's frame, the heading-flip turn of the
    yaw prior, the update; a track starts at its first valid measurement with ``R_f`` of it.
    """
    n, t, m = z.shape
    if m != 4 or blocks.axes != 4 or blocks.yaw != 3 or blocks.depth != 2:
        raise ValueError("the world-frame filter needs pose measurements [x, y, z, yaw]")
    groups = (_Group.of(blocks, (0, 1, 2)), _Group.of(blocks, (3,)))
    sizes = [len(g.F) for g in groups]
    prior = blocks.m0 is not None and blocks.P0 is not None
    xs: list[FloatArray] = []
    Ps: list[FloatArray] = []
    for g, s in zip(groups, sizes, strict=True):
        x0 = np.zeros((s, n))
        P0 = np.zeros((s, s, n))
        if prior:
            assert blocks.m0 is not None and blocks.P0 is not None
            b = blocks.size
            for k, a in enumerate(g.axes):
                sl = slice(k * b, (k + 1) * b)
                x0[sl] = blocks.m0[a][:, None]
                P0[sl, sl] = blocks.P0[a][:, :, None]
        else:
            for i in range(s):
                P0[i, i] = 1.0
        xs.append(x0)
        Ps.append(P0)
    started = np.full(n, prior)
    keep = smoother
    hist_x = [np.empty((t, s, n)) for s in sizes]
    hist_xp = [np.empty((t, s, n)) for s in sizes] if keep else []
    hist_P = [np.empty((t, s, s, n)) for s in sizes] if keep else []
    hist_Pp = [np.empty((t, s, s, n)) for s in sizes] if keep else []
    st_t = np.zeros((t, n), dtype=bool)
    J = np.moveaxis(frames.J, (0, 1), (-2, -1))  # (4, 4, N, T)
    dep = np.moveaxis(frames.depth, (0, 1), (-2, -1))  # (5, N, T)
    zt = np.moveaxis(z, (0, 1), (-2, -1))  # (4, N, T)
    r_std = blocks.r_std
    r_depth = blocks.r_depth
    tg, yg = groups
    for k in range(t):
        det = valid[:, k]
        Jk_all, dk_all, zk = J[..., k], dep[..., k], zt[..., k]
        if k == 0 and prior:
            xps, Pps = list(xs), list(Ps)
        else:
            xps = [_matvec(g.F, x) for g, x in zip(groups, xs, strict=True)]
            Pps = [_predict_cov(g.F, g.Q, P) for g, P in zip(groups, Ps, strict=True)]
            if spec.wrap_yaw:
                xps[1][0] = wrap_angle(xps[1][0])
        upd = det & started

        def noise(
            pos: FloatArray,
            rows: BoolArray | None = None,
            dk_all: FloatArray = dk_all,
            Jk_all: FloatArray = Jk_all,
        ) -> tuple[FloatArray, FloatArray]:
            """R_f of the translation (3, 3, N) and of the yaw (N,) at filter-frame positions (3, N)
            (of the windows ``rows`` only, if given) at this step's camera (``dk_all``, ``Jk_all``)."""
            dk, Jk = (dk_all, Jk_all) if rows is None else (dk_all[:, rows], Jk_all[:, :, rows])
            z_cam = dk[0] * pos[0] + dk[1] * pos[1] + dk[2] * pos[2] + dk[4]
            if r_depth is None:
                var = np.broadcast_to(blocks.r_var[:, None], (4, len(z_cam)))
            else:
                zc = np.where(np.isfinite(z_cam), np.maximum(z_cam, 0.0), 0.0)
                sig = r_std[:, None] + r_depth[:, None] * zc[None, :]
                var = sig * sig
            Rt = np.empty((3, 3, len(z_cam)))
            for i in range(3):
                for j in range(i, 3):
                    v = (
                        Jk[i, 0] * Jk[j, 0] * var[0]
                        + Jk[i, 1] * Jk[j, 1] * var[1]
                        + Jk[i, 2] * Jk[j, 2] * var[2]
                    )
                    Rt[i, j] = v
                    Rt[j, i] = v
            return Rt, np.asarray(var[3])

        xpt, xpy = xps
        Rt, ry = noise(np.stack([xpt[i] for i in tg.meas]))
        zy = zk[3]
        if spec.heading_flip:
            flipped = upd & (np.abs(angle_diff(zy, xpy[0])) > np.pi / 2)
            if flipped.any():
                if spec.flip_mode == "prediction":
                    xpy = xpy.copy()
                    xpy[0, flipped] = wrap_angle(xpy[0, flipped] + np.pi)
                    xps[1] = xpy
                else:
                    zy = zy.copy()
                    zy[flipped] = wrap_angle(zy[flipped] + np.pi)
        new_x: list[FloatArray] = []
        new_P: list[FloatArray] = []
        for g, xp, Pp, R, zg in (
            (tg, xpt, Pps[0], Rt, zk[:3]),
            (yg, xpy, Pps[1], ry[None, None, :], zy[None, :]),
        ):
            mm = len(g.meas)
            S = np.empty((mm, mm, n))
            for i in range(mm):
                for j in range(mm):
                    S[i, j] = Pp[g.meas[i], g.meas[j]] + R[i, j]
            Si = sym_inverse(S)
            y = np.stack([zg[i] - xp[g.meas[i]] for i in range(mm)])
            if g is yg and spec.wrap_yaw:
                y[0] = wrap_angle(y[0])
            Si = Si * upd  # no update: a zero gain (x = x⁻, P = P⁻ exactly)
            w = np.stack([sum(Si[i, j] * y[j] for j in range(mm)) for i in range(mm)])
            s = len(xp)
            PHt = [Pp[:, g.meas[i]] for i in range(mm)]  # columns (s, N)
            x = xp + sum(PHt[i] * w[i] for i in range(mm))
            if g is yg and spec.wrap_yaw:
                x[0] = wrap_angle(x[0])
            KSi = [np.sum([PHt[j] * Si[j, i] for j in range(mm)], axis=0) for i in range(mm)]  # K columns
            P = np.empty((s, s, n))
            for i in range(s):
                for j in range(i, s):
                    v = Pp[i, j].copy()
                    for c in range(mm):
                        v -= KSi[c][i] * PHt[c][j]
                    P[i, j] = v
                    P[j, i] = v
            new_x.append(x)
            new_P.append(P)
        init = det & ~started
        if init.any():
            Rt0, ry0 = noise(zk[:3][:, init], init)
            for gi, (g, R0) in enumerate(((tg, Rt0), (yg, ry0[None, None, :]))):
                x, P = new_x[gi], new_P[gi]
                x[:, init] = 0.0
                for i, a in enumerate(g.axes):
                    zi = zk[a, init]
                    x[g.meas[i], init] = wrap_angle(zi) if (a == 3 and spec.wrap_yaw) else zi
                Pi = np.zeros((len(x), len(x), int(init.sum())))
                for i in range(len(x)):
                    Pi[i, i] = g.init_var[i]
                for i in range(len(g.meas)):
                    for j in range(len(g.meas)):
                        Pi[g.meas[i], g.meas[j]] = R0[i, j]
                P[:, :, init] = Pi
            started = started | init
        xs, Ps = new_x, new_P
        for gi in range(2):
            hist_x[gi][k] = xs[gi]
            if keep:
                hist_xp[gi][k] = xps[gi]
                hist_P[gi][k] = Ps[gi]
                hist_Pp[gi][k] = Pps[gi]
        st_t[k] = started
    if smoother:
        any_st = st_t.any(axis=0)
        for gi, g in enumerate(groups):
            xsm = hist_x[gi].copy()
            xsm[t - 1] = np.where(st_t[t - 1], xsm[t - 1], np.nan)
            for k in range(t - 2, -1, -1):
                dx = xsm[k + 1] - hist_xp[gi][k + 1]
                if gi == 1 and spec.wrap_yaw:
                    dx[0] = wrap_angle(dx[0])
                u = spd_solve(hist_Pp[gi][k + 1], dx)
                wv = _matvec(g.F.T, u)
                Pk = hist_P[gi][k]
                xk = hist_x[gi][k] + np.einsum("ijn,jn->in", Pk, wv)
                st = st_t[k]
                if not st.all():
                    back = _matvec(g.Finv, xsm[k + 1])
                    xk = np.where(st, xk, np.where(any_st, back, np.nan))
                if gi == 1 and spec.wrap_yaw:
                    xk[0] = wrap_angle(xk[0])
                xsm[k] = xk
            hist_x[gi] = xsm
    pose = np.empty((n, t, 4))
    for i, a in enumerate(tg.meas):
        pose[..., i] = hist_x[0][:, a].T
    pose[..., 3] = hist_x[1][:, 0].T
    return pose, st_t.T
