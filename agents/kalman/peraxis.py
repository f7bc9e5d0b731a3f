"""The exact per-axis Kalman filter and RTS smoother of a :class:`~agents.kalman.spec.KFSpec`.

Every motion model here is a product of independent per-axis models: the state of axis a
(x, y, z, yaw) is its position and its derivatives (``[p, ṗ]`` for CV, ``[p, ṗ, p̈]`` for CA, the
position alone for a random-walk yaw), F and Q are block-diagonal over the axes, H measures each
axis's position and R is diagonal. Then P stays block-diagonal forever (predict: ``F P Fᵀ + Q``
of block-diagonal matrices; update: ``S`` diagonal, so ``K H P⁻`` touches one block per axis),
and the dense (d, d) recursion of :mod:`agents.kalman.filter` equals A ≤ 4 small filters of
``B ≤ 3`` states with a *scalar* update each::

    S = P⁻₀₀ + r          K_i = P⁻_i0 / S          x_i = x⁻_i + K_i y
    P_ij = P⁻_ij − P⁻_i0 P⁻_0j / S                 ℓ_a = −½ (y² / S + log S + log 2π)

The blocks still share two things, and both are kept exactly: a depth-dependent R of *every*
axis is evaluated at the z block's predicted depth (the axes advance frame by frame in lockstep,
so that depth is known before any update), and the heading-flip turn acts on the yaw block alone.

Everything is elementwise over an ``(A, N)`` grid: a block covariance is a (B, B, A, N) array
whose entry ``[i, j]`` is one contiguous (A, N) plane, so a frame of N windows is a few dozen
vector operations (no stacked tiny matrix products, no batched inverses). Shorter blocks are
padded to B with inert states (F = 1, Q = 0, variance 1, never measured), which never touch the
real ones. :func:`axis_blocks` finds the blocks of a spec from the sparsity of F, Q and P0 and
returns None when the model does not split (a non-diagonal R, a state coupling two measured
axes): callers then use the dense path. The world frame's ``R_f = J R Jᵀ`` rotates the
translation noise, which couples x, y and z, so it stays on the dense path too.

Tracks of different lengths batch exactly by right-padding with missed frames: the filter is
causal, and the smoother's correction from a frame without a measurement is exactly zero
(``x = x⁻`` there, so ``x^s − x⁻ = 0`` all the way back to the last real frame).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from agents.kalman.linalg import selection_dim
from agents.kalman.spec import KFSpec
from kalpose_env.geometry import angle_diff, wrap_angle

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.intp]
LOG_2PI: Final[float] = float(np.log(2.0 * np.pi))
#: Largest block handled elementwise (CA is 3); larger ones stay on the dense path.
MAX_BLOCK: Final[int] = 4


@dataclass(frozen=True)
class AxisBlocks:
    """The per-axis split of a spec (module docstring), A axes of B (padded) states.

    ``index`` (A, B): the spec's state index of each block entry (entry 0 the measured position;
    -1 an inert pad). ``F``, ``Q``, ``Finv`` (A, B, B). ``r_var`` (A,) the diagonal of R (the
    depth-0 variance with ``r_depth``), ``r_std`` its square root, ``r_depth`` (A,) or None.
    ``init_var`` (A, B): the variance of each entry at a track's start from a measurement (entry 0
    unused; pads 1). ``m0`` (A, B), ``P0`` (A, B, B): the exact prior, or None. ``yaw`` and
    ``depth``: the axes of the yaw and the depth (``spec.yaw_index``, ``spec.depth_index``).
    """

    index: IntArray
    F: FloatArray
    Q: FloatArray
    Finv: FloatArray
    r_var: FloatArray
    r_std: FloatArray
    r_depth: FloatArray | None
    init_var: FloatArray
    m0: FloatArray | None
    P0: FloatArray | None
    yaw: int
    depth: int

    @property
    def axes(self) -> int:
        return int(self.index.shape[0])

    @property
    def size(self) -> int:
        return int(self.index.shape[1])

    def to_full(self, xb: FloatArray, Pb: FloatArray | None = None) -> tuple[FloatArray, FloatArray | None]:
        """Block arrays back in the spec's layout: means (..., B, A, N) → (N, ..., d) and
        covariances (..., B, B, A, N) → (N, ..., d, d) (zero between blocks)."""
        d = int(self.index.max()) + 1
        lead = xb.shape[:-3]
        n = xb.shape[-1]
        x = np.zeros((n, *lead, d))
        P = None if Pb is None else np.zeros((n, *lead, d, d))
        for a in range(self.axes):
            for i, si in enumerate(self.index[a]):
                if si < 0:
                    continue
                x[..., si] = np.moveaxis(xb[..., i, a, :], -1, 0)
                if P is not None and Pb is not None:
                    for j, sj in enumerate(self.index[a]):
                        if sj >= 0:
                            P[..., si, sj] = np.moveaxis(Pb[..., i, j, a, :], -1, 0)
        return x, P


def _components(adj: BoolArray) -> list[list[int]]:
    d = len(adj)
    seen = np.zeros(d, dtype=bool)
    out: list[list[int]] = []
    for s in range(d):
        if seen[s]:
            continue
        comp, todo = [], [s]
        seen[s] = True
        while todo:
            i = todo.pop()
            comp.append(i)
            for j in np.flatnonzero(adj[i] & ~seen):
                seen[j] = True
                todo.append(int(j))
        out.append(sorted(comp))
    return out


def axis_blocks(spec: KFSpec) -> AxisBlocks | None:
    """The per-axis blocks of ``spec``, or None when it does not split exactly (module docstring)."""
    m = spec.meas_dim
    if selection_dim(spec.H) != m:
        return None
    R = spec.R
    if np.any(R != np.diag(np.diag(R))):
        return None
    adj = (spec.F != 0) | (spec.F.T != 0) | (spec.Q != 0) | (spec.Q.T != 0)
    adj |= (spec._finv != 0) | (spec._finv.T != 0)
    if spec.P0 is not None:
        adj |= (spec.P0 != 0) | (spec.P0.T != 0)
    comps = _components(adj)
    if len(comps) != m or any(sum(1 for i in c if i < m) != 1 for c in comps):
        return None
    by_axis = sorted(comps, key=lambda c: min(c))  # the axis of a block is its one index < m
    b = max(len(c) for c in comps)
    if b > MAX_BLOCK or not (0 <= spec.yaw_index < m and 0 <= spec.depth_index < m):
        return None
    index = np.full((m, b), -1, dtype=np.intp)
    F = np.tile(np.eye(b), (m, 1, 1))
    Q = np.zeros((m, b, b))
    Finv = np.tile(np.eye(b), (m, 1, 1))
    init_var = np.ones((m, b))
    m0 = None if spec.m0 is None else np.zeros((m, b))
    P0 = None if spec.P0 is None else np.tile(np.eye(b), (m, 1, 1))
    for a, comp in enumerate(by_axis):
        idx = [a] + [i for i in comp if i != a]  # the position first, then the spec's order
        k = len(idx)
        index[a, :k] = idx
        sel = np.ix_(idx, idx)
        F[a, :k, :k] = spec.F[sel]
        Q[a, :k, :k] = spec.Q[sel]
        Finv[a, :k, :k] = spec._finv[sel]
        if spec.init_std is not None:
            init_var[a, 1:k] = spec.init_std[np.asarray(idx[1:], dtype=np.intp) - m] ** 2
        if m0 is not None and spec.m0 is not None and P0 is not None and spec.P0 is not None:
            m0[a, :k] = spec.m0[idx]
            P0[a, :k, :k] = spec.P0[sel]
    r_var = np.diag(R).copy()
    return AxisBlocks(
        index=index,
        F=F,
        Q=Q,
        Finv=Finv,
        r_var=r_var,
        r_std=np.sqrt(r_var),
        r_depth=None if spec.r_depth is None else np.asarray(spec.r_depth, dtype=np.float64),
        init_var=init_var,
        m0=m0,
        P0=P0,
        yaw=spec.yaw_index,
        depth=spec.depth_index,
    )


# ------------------------------------------------------------------------------------------------
# elementwise small-matrix algebra on (B, B, A, N) blocks
# ------------------------------------------------------------------------------------------------


Coef = FloatArray | float | None


def _coefs(M: FloatArray) -> list[list[Coef]]:
    """Per-axis constants (A, B, B) as entries for :func:`_lincomb`: None where zero on every
    axis (the term is skipped), 1.0 where one on every axis (no product), else (A, 1)."""
    out: list[list[Coef]] = []
    for i in range(M.shape[1]):
        row: list[Coef] = []
        for j in range(M.shape[2]):
            c = M[:, i, j]
            row.append(None if not np.any(c) else 1.0 if np.all(c == 1.0) else c[:, None].copy())
        out.append(row)
    return out


def _lincomb(terms: list[tuple[Coef, FloatArray]], out: FloatArray) -> FloatArray:
    """``out = Σ c · v`` over ``terms`` with coefficients from :func:`_coefs` (None terms skipped)."""
    first = True
    for c, v in terms:
        if c is None:
            continue
        if first:
            if isinstance(c, float):
                out[...] = v
            else:
                np.multiply(c, v, out=out)
            first = False
        elif isinstance(c, float):
            out += v
        else:
            out += c * v
    if first:
        out[...] = 0.0
    return out


def sym_inverse(P: FloatArray) -> FloatArray:
    """Inverses of SPD blocks P (B, B, ...) by an elementwise Cholesky factorisation."""
    b = P.shape[0]
    L: list[list[FloatArray]] = [[np.zeros(0)] * b for _ in range(b)]
    for j in range(b):
        v = P[j, j].copy()
        for k in range(j):
            v -= L[j][k] ** 2
        L[j][j] = np.sqrt(v)
        for i in range(j + 1, b):
            v = P[i, j].copy()
            for k in range(j):
                v -= L[i][k] * L[j][k]
            L[i][j] = v / L[j][j]
    Li: list[list[FloatArray]] = [[np.zeros(0)] * b for _ in range(b)]
    for i in range(b):
        Li[i][i] = 1.0 / L[i][i]
        for j in range(i):
            v = L[i][j] * Li[j][j]
            for k in range(j + 1, i):
                v = v + L[i][k] * Li[k][j]
            Li[i][j] = -v * Li[i][i]
    out = np.empty_like(P)
    for i in range(b):
        for j in range(i, b):
            v = Li[j][i] * Li[j][j]
            for k in range(j + 1, b):
                v = v + Li[k][i] * Li[k][j]
            out[i, j] = v
            out[j, i] = v
    return out


def spd_solve(A: FloatArray, r: FloatArray) -> FloatArray:
    """``A⁻¹ r`` for SPD blocks A (B, B, ...) and vectors r (B, ...), elementwise LDLᵀ."""
    b = A.shape[0]
    L: list[list[FloatArray]] = [[np.zeros(0)] * b for _ in range(b)]
    D: list[FloatArray] = []
    for j in range(b):
        v = A[j, j]
        for k in range(j):
            v = v - L[j][k] * L[j][k] * D[k]
        D.append(v)
        for i in range(j + 1, b):
            w = A[i, j]
            for k in range(j):
                w = w - L[i][k] * L[j][k] * D[k]
            L[i][j] = w / v
    t: list[FloatArray] = []
    for i in range(b):
        v = r[i]
        for k in range(i):
            v = v - L[i][k] * t[k]
        t.append(v)
    u: list[FloatArray] = [np.zeros(0)] * b
    for i in range(b - 1, -1, -1):
        v = t[i] / D[i]
        for k in range(i + 1, b):
            v = v - L[k][i] * u[k]
        u[i] = v
    return np.stack(u)


@dataclass(frozen=True)
class AxisFilterResult:
    """Per-axis filter output over N windows of T frames, time- and block-major.

    ``x``, ``x_prior`` (T, B, A, N) filtered and predicted block means (``x_prior`` after a flip
    turn; both defined only where ``started``), ``P``, ``P_prior`` (T, B, B, A, N) (one frame
    only when run with ``keep_cov=False``), ``S`` (T, A, N) the scalar innovation variances,
    ``loglik`` (T, N) the innovation log-likelihood of the frame (0 where not updated),
    ``updated``, ``started``, ``initialised``, ``flipped`` (T, N).
    """

    x: FloatArray
    x_prior: FloatArray
    P: FloatArray
    P_prior: FloatArray
    S: FloatArray
    loglik: FloatArray
    updated: BoolArray
    started: BoolArray
    initialised: BoolArray
    flipped: BoolArray


def _noise(blocks: AxisBlocks, depth: FloatArray, n: int) -> FloatArray:
    """The measurement variances (A, N) of every axis at depths (N,) (fixed: broadcast)."""
    a = blocks.axes
    if blocks.r_depth is None:
        return np.broadcast_to(blocks.r_var[:, None], (a, n))
    zd = np.where(np.isfinite(depth), np.maximum(depth, 0.0), 0.0)
    sig = blocks.r_std[:, None] + blocks.r_depth[:, None] * zd[None, :]
    return np.asarray(sig * sig)


def axis_filter(
    z: FloatArray,
    valid: BoolArray,
    blocks: AxisBlocks,
    spec: KFSpec,
    *,
    keep_cov: bool = True,
    depth_offset: FloatArray | None = None,
) -> AxisFilterResult:
    """The per-axis filter of ``spec`` (its :class:`AxisBlocks`) over windows ``z`` (N, T, A) with
    ``valid`` (N, T) (invalid rows are not read, but must be finite: see :func:`axis_estimate`).

    The same recursion as :func:`agents.kalman.filter.spec_step`, per block (module docstring):
    started tracks predict (not at frame 0 with an exact prior), update where valid (R at the
    predicted depth when depth-dependent, the heading-flip turn and yaw wrapping of the spec),
    a track without an estimate yet starts from its first valid measurement. Rows without an
    update run the same arithmetic with a zero gain (``1/S`` masked to 0), so ``x = x⁻`` and
    ``P = P⁻`` exactly there without a select. ``keep_cov=False`` keeps no covariance history
    (a filter-only caller needs just the means).

    ``depth_offset`` (N, T): the filter runs in a frame *translated* from the detector's camera
    (the world frame of a camera that does not turn): R is evaluated at the camera depth
    ``z + offset`` of the prediction (and of the measurement at a start), as
    :class:`~agents.kalman.filter.MeasurementFrame` does with an identity rotation.
    """
    n, t, a = z.shape
    b = blocks.size
    yaw, dep = blocks.yaw, blocks.depth
    zt = np.ascontiguousarray(np.transpose(z, (1, 2, 0)))  # (T, A, N)
    vt = np.ascontiguousarray(valid.T)  # (T, N)
    Fk, Qk = _coefs(blocks.F), _coefs(blocks.Q)
    tc = t if keep_cov else 2
    xs = np.empty((t, b, a, n))
    xps = np.empty((t, b, a, n))
    Ps = np.empty((tc, b, b, a, n))
    Pps = np.empty((tc, b, b, a, n))
    Ss = np.empty((t, a, n))
    ll = np.zeros((t, n))
    upd_t = np.zeros((t, n), dtype=bool)
    st_t = np.zeros((t, n), dtype=bool)
    ini_t = np.zeros((t, n), dtype=bool)
    fl_t = np.zeros((t, n), dtype=bool)
    prior = blocks.m0 is not None and blocks.P0 is not None
    x0 = np.zeros((b, a, n))
    P0 = np.zeros((b, b, a, n))
    if prior:
        assert blocks.m0 is not None and blocks.P0 is not None
        x0[:] = blocks.m0.T[:, :, None]
        P0[:] = np.transpose(blocks.P0, (1, 2, 0))[:, :, :, None]
    else:
        for i in range(b):
            P0[i, i] = 1.0
    started = np.full(n, prior)
    FP = np.empty((b, b, a, n))
    tmp = np.empty((a, n))
    init_var = blocks.init_var[:, :, None]  # (A, B, 1)
    for k in range(t):
        zk, det = zt[k], vt[k]
        kc, kp = (k, k - 1) if keep_cov else (k % 2, (k - 1) % 2)
        x_prev, P_prev = (x0, P0) if k == 0 else (xs[k - 1], Ps[kp])
        xp, Pp = xps[k], Pps[kc]
        # predict (every row: rows not started are overwritten at their start, never read before)
        if k == 0 and prior:
            xp[...], Pp[...] = x_prev, P_prev
        else:
            for i in range(b):
                _lincomb([(Fk[i][j], x_prev[j]) for j in range(b)], xp[i])
                for l_ in range(b):
                    _lincomb([(Fk[i][j], P_prev[j, l_]) for j in range(b)], FP[i, l_])
            for i in range(b):
                for j in range(i, b):
                    _lincomb([(Fk[j][l_], FP[i, l_]) for l_ in range(b)] + [(Qk[i][j], np.ones(1))], Pp[i, j])
                    if j > i:
                        Pp[j, i] = Pp[i, j]
            if spec.wrap_yaw:
                xp[0, yaw] = wrap_angle(xp[0, yaw])
        upd = det & started
        all_upd = bool(upd.all())
        # the scalar update of every axis
        off = None if depth_offset is None else depth_offset[:, k]
        r = _noise(blocks, xp[0, dep] if off is None else xp[0, dep] + off, n)
        zk_used = zk
        flipped = np.zeros(n, dtype=bool)
        if spec.heading_flip:
            flipped = upd & (np.abs(angle_diff(zk[yaw], xp[0, yaw])) > np.pi / 2)
            if flipped.any():
                if spec.flip_mode == "prediction":
                    xp[0, yaw, flipped] = wrap_angle(xp[0, yaw, flipped] + np.pi)
                else:
                    zk_used = zk.copy()
                    zk_used[yaw, flipped] = wrap_angle(zk[yaw, flipped] + np.pi)
        S = np.add(Pp[0, 0], r, out=Ss[k])
        y = np.subtract(zk_used, xp[0])
        if spec.wrap_yaw:
            y[yaw] = wrap_angle(y[yaw])
        Sinv = 1.0 / S
        if not all_upd:
            Sinv *= upd
            y *= upd
        w = y * Sinv
        x, P = xs[k], Ps[kc]
        for i in range(b):
            np.multiply(Pp[i, 0], w, out=tmp)
            np.add(xp[i], tmp, out=x[i])
        if spec.wrap_yaw:
            x[0, yaw] = wrap_angle(x[0, yaw])
        for i in range(b):
            ki = Pp[i, 0] * Sinv
            for j in range(i, b):
                np.multiply(ki, Pp[0, j], out=tmp)
                np.subtract(Pp[i, j], tmp, out=P[i, j])
                if j > i:
                    P[j, i] = P[i, j]
        llk = -0.5 * (np.sum(y * w + np.log(S), axis=0) + a * LOG_2PI)
        ll[k] = llk if all_upd else np.where(upd, llk, 0.0)
        # initialise tracks at their first valid measurement
        init = det & ~started
        if init.any():
            zi = zk[:, init]
            x[:, :, init] = 0.0
            x[0, :, init] = zi.T
            if spec.wrap_yaw:
                x[0, yaw, init] = wrap_angle(zi[yaw])
            Pi = np.zeros((b, b, a, zi.shape[1]))
            for i in range(b):
                Pi[i, i] = init_var[:, i]
            zd0 = zi[dep] if off is None else zi[dep] + off[init]
            Pi[0, 0] = _noise(blocks, zd0, zi.shape[1])
            P[:, :, :, init] = Pi
            started = started | init
        upd_t[k] = upd
        st_t[k] = started
        ini_t[k] = init
        fl_t[k] = flipped
    return AxisFilterResult(
        x=xs,
        x_prior=xps,
        P=Ps,
        P_prior=Pps,
        S=Ss,
        loglik=ll,
        updated=upd_t,
        started=st_t,
        initialised=ini_t,
        flipped=fl_t,
    )


def axis_smooth(r: AxisFilterResult, blocks: AxisBlocks, spec: KFSpec) -> FloatArray:
    """RTS smoothed block means (T, B, A, N) of a per-axis filter result (its covariances kept).

    The backward pass of :func:`agents.kalman.smoother.rts_smooth` per block, as
    ``x^s_k = x_k + P_k Fᵀ (P⁻_{k+1})⁻¹ (x^s_{k+1} − x⁻_{k+1})`` (the gain G = P Fᵀ (P⁻)⁻¹
    applied to the difference without forming it; yaw difference and result wrapped); frames
    before a track's start get the backward prediction ``F⁻¹ x^s_{k+1}``. Windows without any
    valid measurement are NaN.
    """
    t, b, a, n = r.x.shape
    if r.P.shape[0] != t:
        raise ValueError("the filter result has no covariances (run axis_filter with keep_cov=True)")
    yaw = blocks.yaw
    Fk, Fik = _coefs(blocks.F), _coefs(blocks.Finv)
    any_st = r.started.any(axis=0)
    xs = np.empty((t, b, a, n))
    xs[t - 1] = np.where(r.started[t - 1], r.x[t - 1], np.nan)
    wv = np.empty((b, a, n))
    for k in range(t - 2, -1, -1):
        dx = xs[k + 1] - r.x_prior[k + 1]
        if spec.wrap_yaw:
            dx[0, yaw] = wrap_angle(dx[0, yaw])
        u = spd_solve(r.P_prior[k + 1], dx)
        for j in range(b):
            _lincomb([(Fk[i][j], u[i]) for i in range(b)], wv[j])  # Fᵀ u
        xk = xs[k]
        Pk = r.P[k]
        for i in range(b):
            v = r.x[k, i] + Pk[i, 0] * wv[0]
            for j in range(1, b):
                v += Pk[i, j] * wv[j]
            xk[i] = v
        st = r.started[k]
        if not st.all():
            back = np.empty((b, a, n))
            for i in range(b):
                _lincomb([(Fik[i][j], xs[k + 1, j]) for j in range(b)], back[i])
            xk[...] = np.where(st, xk, np.where(any_st, back, np.nan))
        if spec.wrap_yaw:
            xk[0, yaw] = wrap_angle(xk[0, yaw])
    return xs


def axis_estimate(
    spec: KFSpec,
    blocks: AxisBlocks,
    z: FloatArray,
    valid: BoolArray,
    *,
    smoother: bool = False,
    depth_offset: FloatArray | None = None,
) -> tuple[FloatArray, BoolArray]:
    """Poses (N, T, A) and the started mask (N, T) of the per-axis filter or smoother over checked
    windows (``z`` zero and ``valid`` False where a measurement is missing or non-finite);
    ``depth_offset`` as in :func:`axis_filter`."""
    r = axis_filter(z, valid, blocks, spec, keep_cov=smoother, depth_offset=depth_offset)
    x = axis_smooth(r, blocks, spec) if smoother else r.x
    pose = np.transpose(x[:, 0], (2, 0, 1))  # (T, A, N) → (N, T, A)
    return pose, r.started.T
