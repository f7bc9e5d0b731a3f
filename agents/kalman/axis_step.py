r"""One frame of the exact per-axis Kalman filter, for the step-by-step users (env agents, RL tuner).

:func:`agents.kalman.peraxis.axis_filter` runs whole windows; an agent stepping ``KalPose-v0``
(:meth:`agents.kalman.KalmanAgent.predict`) or the RL noise tuner (``KalPoseTuning-v0``) needs
*one* frame at a time, often for a single window, where a batched (d, d) inverse or even a few
dozen numpy calls cost more than the arithmetic. :class:`AxisStepper` is that frame, per axis
block (the blocks of :func:`~agents.kalman.peraxis.axis_blocks`, each of its true size
``k_a ≤ 3``), with the scalar update of the per-axis filter::

    predict   x⁻_i = Σ_j F_ij x_j            P⁻_ij = Σ_l F_jl (F P)_il + q_a Q_ij
    update    S = P⁻_00 + r_a(x⁻_z) ρ_a      K_i = P⁻_i0 / S
              x_i = x⁻_i + P⁻_i0 · (y / S)   P_ij = P⁻_ij − (P⁻_i0 / S) P⁻_0j

``q_a``, ``ρ_a`` are optional per-axis variance multipliers (1: the spec's own noise; the RL
tuner's action sets them), ``r_a(z) = (√R_aa + r_depth_a · max(z, 0))²`` the measurement variance
at the predicted depth. The heading-flip turn (gate π/2, or the tuner's) acts on the yaw block.

**Values are either Python floats (one track) or (N,) arrays (N tracks)**: the same code runs
both, so a single window costs plain float arithmetic (no array calls) and a batch of windows
vectorises over N. Every operation is the one of ``axis_filter`` in the same order (terms with a
zero coefficient skipped, which adds exactly nothing; rows without an update run the update
with ``1/S`` and ``y`` multiplied by 0, as there), so stepping a window through this class gives
the bits of ``axis_filter`` (tests/agents/test_axis_step.py). Python's float ``%`` is numpy's
``mod`` (both fmod with the sign fixed), so the angle wrap matches too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from agents.kalman.peraxis import AxisBlocks, axis_blocks
from agents.kalman.spec import KFSpec
from kalpose_env.geometry import wrap_angle

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
#: A value of the recursion: a float (one track) or an (N,) array (N tracks).
V = Any
_PI: Final[float] = float(np.pi)
_TWO_PI: Final[float] = 2.0 * float(np.pi)
_HALF_PI: Final[float] = float(np.pi / 2)


def wrap(v: V) -> V:
    """``wrap_angle`` of a float or an array, bit for bit (:func:`kalpose_env.geometry.wrap_angle`)."""
    if isinstance(v, float):
        return (v + _PI) % _TWO_PI - _PI
    return wrap_angle(v)


def where(mask: V, a: V, b: V) -> V:
    """``a`` where ``mask`` else ``b``, for a bool (floats) or an (N,) mask (arrays)."""
    if isinstance(mask, bool | np.bool_):
        return a if mask else b
    return np.where(mask, a, b)


def _any(mask: V) -> bool:
    return bool(mask) if isinstance(mask, bool | np.bool_) else bool(np.any(mask))


def _all(mask: V) -> bool:
    return bool(mask) if isinstance(mask, bool | np.bool_) else bool(np.all(mask))


@dataclass
class AxisState:
    """The recursive state of one track (``n is None``: float values) or N tracks ((N,) arrays):
    ``x[a][i]`` the mean of entry i of axis a, ``P[a][i][j]`` its covariance (``P[a][j][i]`` the
    same object), ``started`` whether the track has an estimate, ``fresh`` whether ``x``, ``P``
    already are the prior of the next frame (an exact prior before the first frame)."""

    x: list[list[V]]
    P: list[list[list[V]]]
    started: V
    fresh: V
    n: int | None

    def copy(self) -> AxisState:
        if self.n is None:  # floats: new lists of the same (immutable) numbers
            return AxisState(
                [xa[:] for xa in self.x],
                [[row[:] for row in Pa] for Pa in self.P],
                self.started,
                self.fresh,
                None,
            )
        cp = np.copy
        return AxisState(
            [[cp(v) for v in xa] for xa in self.x],
            [[[cp(v) for v in row] for row in Pa] for Pa in self.P],
            cp(self.started),
            cp(self.fresh),
            self.n,
        )

    def pose(self) -> list[V]:
        """The measured position of every axis, ``H x``."""
        return [xa[0] for xa in self.x]


@dataclass(frozen=True)
class AxisProbe:
    """Frame k before its noise is chosen: measurements ``z[a]`` (0 where missed), ``det``,
    predicted means ``xp[a][i]`` and ``F P Fᵀ`` without Q (``FPF``; the previous x, P where no
    prediction happens, ``pm`` False)."""

    z: list[V]
    det: V
    xp: list[list[V]]
    FPF: list[list[list[V]]]
    pm: V


def _terms(M: FloatArray, k: int) -> list[list[tuple[int, float]]]:
    """Row i of a (k, k) block as its non-zero ``(j, M_ij)`` pairs."""
    return [[(j, float(M[i, j])) for j in range(k) if M[i, j] != 0.0] for i in range(k)]


def _lin(terms: list[tuple[int, float]], v: list[V]) -> V:
    """``Σ c_j v_j`` in the order of ``terms`` (as ``peraxis._lincomb``; 1.0 multiplies nothing)."""
    out: V = 0.0
    first = True
    for j, c in terms:
        t = v[j] if c == 1.0 else c * v[j]
        if first:
            out, first = t, False
        else:
            out = out + t
    return out


def _sum_code(terms: list[tuple[int, float]], name: Any) -> str:
    """The source of ``Σ c_j v_j`` over ``terms`` as :meth:`AxisStepper._probe_one` computes it:
    left to right, a coefficient 1.0 multiplying nothing, 0.0 for no term."""
    parts = [name(j) if c == 1.0 else f"{c!r} * {name(j)}" for j, c in terms]
    return " + ".join(parts) if parts else "0.0"


def _compile_probe(F: list[list[list[tuple[int, float]]]], sizes: list[int], yaw: int, wrap_yaw: bool) -> Any:
    """A function ``(x, P) -> (x⁻, F P Fᵀ)`` of one track's floats for these blocks: the loops of
    :meth:`AxisStepper._probe_one` unrolled into straight-line code once per stepper (the same
    float operations in the same order, so the same bits; ``repr`` of a float round-trips)."""
    lines = ["def probe(x, P):", "    xp = []", "    FPF = []"]
    for a, k in enumerate(sizes):
        T = F[a]
        lines.append(f"    xa = x[{a}]; Pa = P[{a}]")
        for i in range(k):
            lines.append(f"    x{i} = {_sum_code(T[i], lambda j: f'xa[{j}]')}")
            for l_ in range(k):
                lines.append(f"    f{i}_{l_} = {_sum_code(T[i], lambda j, l_=l_: f'Pa[{j}][{l_}]')}")
        for i in range(k):
            for j in range(i, k):
                lines.append(f"    p{i}_{j} = {_sum_code(T[j], lambda l_, i=i: f'f{i}_{l_}')}")
        if wrap_yaw and a == yaw:
            lines.append("    x0 = (x0 + _PI) % _TWO_PI - _PI")
        lines.append(f"    xp.append([{', '.join(f'x{i}' for i in range(k))}])")
        rows = ["[" + ", ".join(f"p{min(i, j)}_{max(i, j)}" for j in range(k)) + "]" for i in range(k)]
        lines.append(f"    FPF.append([{', '.join(rows)}])")
    lines.append("    return xp, FPF")
    scope: dict[str, Any] = {"_PI": _PI, "_TWO_PI": _TWO_PI}
    exec("\n".join(lines), scope)  # code built here from the spec's own numbers only
    return scope["probe"]


class AxisStepper:
    """One frame of the per-axis filter of ``spec`` (module docstring); ``ValueError`` when the
    spec does not split into per-axis blocks (then the dense :func:`~agents.kalman.filter.spec_step`
    is the one to use)."""

    def __init__(self, spec: KFSpec, blocks: AxisBlocks | None = None) -> None:
        b = blocks if blocks is not None else axis_blocks(spec)
        if b is None:
            raise ValueError("the spec does not split into per-axis blocks (use the dense spec_step)")
        self.spec, self.blocks = spec, b
        self.axes = b.axes
        self.sizes = [int(np.sum(b.index[a] >= 0)) for a in range(b.axes)]
        self.yaw, self.dep = b.yaw, b.depth
        self._F = [_terms(b.F[a], k) for a, k in enumerate(self.sizes)]
        self._Q = [
            [[float(b.Q[a, i, j]) for j in range(k)] for i in range(k)] for a, k in enumerate(self.sizes)
        ]
        self._r_var = [float(v) for v in b.r_var]
        self._r_std = [float(v) for v in b.r_std]
        self._r_depth = None if b.r_depth is None else [float(v) for v in b.r_depth]
        self._init_var = [[float(v) for v in b.init_var[a, :k]] for a, k in enumerate(self.sizes)]
        self.prior = b.m0 is not None and b.P0 is not None
        self._probe_floats = _compile_probe(self._F, self.sizes, self.yaw, spec.wrap_yaw)

    # ------------------------------------------------------------------ state
    def reset(self, n: int | None) -> AxisState:
        """The state before the first frame of one track (``n=None``, floats) or ``n`` tracks."""
        b = self.blocks

        def val(v: float) -> V:
            return float(v) if n is None else np.full(n, float(v))

        x, P = [], []
        for a, k in enumerate(self.sizes):
            if self.prior:
                assert b.m0 is not None and b.P0 is not None
                xa = [val(b.m0[a, i]) for i in range(k)]
                Pa = [[val(b.P0[a, i, j]) for j in range(k)] for i in range(k)]
            else:
                xa = [val(0.0) for _ in range(k)]
                Pa = [[val(1.0 if i == j else 0.0) for j in range(k)] for i in range(k)]
            x.append(xa)
            P.append(Pa)
        if n is None:
            return AxisState(x, P, self.prior, self.prior, n)
        flag = np.full(n, self.prior)
        return AxisState(x, P, flag, flag.copy(), n)

    def reset_where(self, state: AxisState, mask: BoolArray | bool) -> None:
        """Restart the tracks selected by ``mask`` (N,) (or all of a one-track state where true)."""
        if not _any(mask):
            return
        new = self.reset(state.n)
        if state.n is None:
            state.x, state.P, state.started, state.fresh = new.x, new.P, new.started, new.fresh
            return
        for a, k in enumerate(self.sizes):
            for i in range(k):
                state.x[a][i] = np.where(mask, new.x[a][i], state.x[a][i])
                for j in range(k):
                    state.P[a][i][j] = np.where(mask, new.P[a][i][j], state.P[a][i][j])
        state.started = np.where(mask, new.started, state.started)
        state.fresh = np.where(mask, new.fresh, state.fresh)

    # ------------------------------------------------------------------ the frame
    def noise(self, a: int, depth: V) -> V:
        """The measurement variance of axis ``a`` at ``depth`` (``_noise`` of :mod:`peraxis`)."""
        if self._r_depth is None:
            return self._r_var[a]
        zd: V
        if isinstance(depth, float):
            zd = max(depth, 0.0) if math.isfinite(depth) else 0.0
        else:
            zd = np.where(np.isfinite(depth), np.maximum(depth, 0.0), 0.0)
        sig = self._r_std[a] + self._r_depth[a] * zd
        return sig * sig

    def probe(self, state: AxisState, z: list[V], det: V) -> AxisProbe:
        """Predict the means and ``F P Fᵀ`` of the next frame (no process noise yet). ``z[a]``
        must be finite and 0 where ``det`` is False (the callers zero missed rows)."""
        if state.n is None:
            return self._probe_one(state, z, bool(det))
        pm = state.started & ~state.fresh
        xp, FPF = [], []
        for a, k in enumerate(self.sizes):
            xa, Pa, Fa = state.x[a], state.P[a], self._F[a]
            xpa = [_lin(Fa[i], xa) for i in range(k)]
            # (F P)_il = Σ_j F_ij P_jl, then (F P Fᵀ)_ij = Σ_l F_jl (F P)_il (axis_filter's order)
            FP = [[_lin(Fa[i], [Pa[j][l] for j in range(k)]) for l in range(k)] for i in range(k)]
            Fp: list[list[V]] = [[0.0] * k for _ in range(k)]
            for i in range(k):
                for j in range(i, k):
                    Fp[i][j] = _lin(Fa[j], FP[i])
                    Fp[j][i] = Fp[i][j]
            if a == self.yaw and self.spec.wrap_yaw:
                xpa[0] = wrap(xpa[0])
            if not _all(pm):
                xpa = [where(pm, xpa[i], xa[i]) for i in range(k)]
                Fp = [[where(pm, Fp[i][j], Pa[i][j]) for j in range(k)] for i in range(k)]
            xp.append(xpa)
            FPF.append(Fp)
        return AxisProbe(z, det, xp, FPF, pm)

    def _probe_one(self, state: AxisState, z: list[float], det: bool) -> AxisProbe:
        """:meth:`probe` of a one-track state: the same operations on floats, unrolled into
        straight-line code for this spec (:func:`_compile_probe`)."""
        if not (state.started and not state.fresh):
            return AxisProbe(z, det, state.x, state.P, False)
        xp, FPF = self._probe_floats(state.x, state.P)
        return AxisProbe(z, det, xp, FPF, True)

    def base_variances(self, probe: AxisProbe) -> list[V]:
        """``S`` of every axis with the spec's own noise: ``P⁻_00 + r_a(x⁻_z)`` (no flip turn)."""
        depth = probe.xp[self.dep][0]
        pm = probe.pm
        out = []
        for a in range(self.axes):
            v = probe.FPF[a][0][0]
            q = self._Q[a][0][0]
            if q != 0.0:
                v = where(pm, v + q, v) if not isinstance(pm, bool) or not pm else v + q
            out.append(v + self.noise(a, depth))
        return out

    def prior_cov(self, probe: AxisProbe, a: int, q: V = None) -> list[list[V]]:
        """``P⁻`` of axis ``a``: ``F P Fᵀ + q Q`` where a prediction happens (``q`` None: 1)."""
        k, Qa, Fp, pm = self.sizes[a], self._Q[a], probe.FPF[a], probe.pm
        Pp: list[list[V]] = [[0.0] * k for _ in range(k)]
        full = _all(pm)
        for i in range(k):
            for j in range(i, k):
                v = Fp[i][j]
                if Qa[i][j] != 0.0:
                    qv = Qa[i][j] if q is None else Qa[i][j] * q
                    v = v + qv if full else where(pm, v + qv, v)
                Pp[i][j] = Pp[j][i] = v
        return Pp

    def step(
        self,
        state: AxisState,
        probe: AxisProbe,
        q: list[V] | None = None,
        rho: list[V] | None = None,
        gate: V = None,
    ) -> list[V]:
        """Finish the frame in place (update where detected and started, start tracks at their
        first detection); ``q``, ``rho`` per-axis multipliers of Q and R (None: 1), ``gate`` the
        heading-flip gate (None: π/2). Returns the pose ``H x`` (0 where not started)."""
        if state.n is None:
            return self._step_one(state, probe, q, rho, gate)
        spec = self.spec
        started, det = state.started, probe.det
        upd = det & started if state.n is not None else (det and started)
        init = det & ~started if state.n is not None else (det and not started)
        all_upd = _all(upd)
        xp = [list(xa) for xa in probe.xp]
        z = list(probe.z)
        yaw, dep = self.yaw, self.dep
        if spec.heading_flip:
            g = _HALF_PI if gate is None else gate
            d = wrap(z[yaw] - xp[yaw][0])
            flipped = upd & (abs(d) > g) if state.n is not None else (upd and abs(d) > g)
            if _any(flipped):
                if spec.flip_mode == "prediction":
                    xp[yaw][0] = where(flipped, wrap(xp[yaw][0] + _PI), xp[yaw][0])
                else:
                    z[yaw] = where(flipped, wrap(z[yaw] + _PI), z[yaw])
        depth = xp[dep][0]
        x_new, P_new = [], []
        for a, k in enumerate(self.sizes):
            Pp = self.prior_cov(probe, a, None if q is None else q[a])
            r = self.noise(a, depth)
            if rho is not None:
                r = r * rho[a]
            S = Pp[0][0] + r
            y = z[a] - xp[a][0]
            if a == yaw and spec.wrap_yaw:
                y = wrap(y)
            Sinv = 1.0 / S
            if not all_upd:
                Sinv = Sinv * upd
                y = y * upd
            w = y * Sinv
            xa = [xp[a][i] + Pp[i][0] * w for i in range(k)]
            if a == yaw and spec.wrap_yaw:
                xa[0] = wrap(xa[0])
            Pa: list[list[V]] = [[0.0] * k for _ in range(k)]
            for i in range(k):
                ki = Pp[i][0] * Sinv
                for j in range(i, k):
                    Pa[i][j] = Pa[j][i] = Pp[i][j] - ki * Pp[0][j]
            x_new.append(xa)
            P_new.append(Pa)
        if _any(init):
            zd = z[dep]
            for a, k in enumerate(self.sizes):
                z0 = wrap(z[a]) if a == yaw and spec.wrap_yaw else z[a]
                r0 = self.noise(a, zd)
                if rho is not None:
                    r0 = r0 * rho[a]
                iv = self._init_var[a]
                for i in range(k):
                    x_new[a][i] = where(init, z0 if i == 0 else 0.0, x_new[a][i])
                    for j in range(i, k):
                        v0 = (r0 if i == 0 else iv[i]) if i == j else 0.0
                        P_new[a][i][j] = P_new[a][j][i] = where(init, v0, P_new[a][i][j])
            state.started = started | init if state.n is not None else (started or init)
        state.x, state.P = x_new, P_new
        state.fresh = False if state.n is None else np.zeros(state.n, dtype=bool)
        st = state.started
        return [where(st, xa[0], 0.0) for xa in x_new]

    def _step_one(
        self,
        state: AxisState,
        probe: AxisProbe,
        q: list[V] | None,
        rho: list[V] | None,
        gate: V,
    ) -> list[V]:
        """:meth:`step` of a one-track state: the same operations on floats; a row without an
        update runs no update arithmetic (``x = x⁻ + P⁻ · 0`` is ``x⁻`` exactly)."""
        spec = self.spec
        started, det = bool(state.started), bool(probe.det)
        yaw, dep, wrap_yaw = self.yaw, self.dep, spec.wrap_yaw
        z = probe.z
        xp = probe.xp
        upd = det and started
        if not det and not started:  # nothing yet: the state stays as it was
            state.fresh = False
            return [0.0] * self.axes
        if not started:  # the first detection starts the track
            zd = z[dep]
            x_new, P_new = [], []
            for a, k in enumerate(self.sizes):
                z0 = (z[a] + _PI) % _TWO_PI - _PI if (wrap_yaw and a == yaw) else z[a]
                r0 = self.noise(a, zd)
                if rho is not None:
                    r0 = r0 * rho[a]
                iv = self._init_var[a]
                x_new.append([z0] + [0.0] * (k - 1))
                P_new.append(
                    [[(r0 if i == 0 else iv[i]) if i == j else 0.0 for j in range(k)] for i in range(k)]
                )
            state.x, state.P, state.started, state.fresh = x_new, P_new, True, False
            return [xa[0] for xa in x_new]
        xy = xp[yaw][0]
        zy = z[yaw]
        if upd and spec.heading_flip:
            g = _HALF_PI if gate is None else gate
            if abs((zy - xy + _PI) % _TWO_PI - _PI) > g:
                if spec.flip_mode == "prediction":  # wrap(x + π), as the batched path
                    xy = (xy + _PI + _PI) % _TWO_PI - _PI
                else:
                    zy = (zy + _PI + _PI) % _TWO_PI - _PI
        depth = xp[dep][0]
        pm = probe.pm
        x_new, P_new = [], []
        for a, k in enumerate(self.sizes):
            Fp, Qa = probe.FPF[a], self._Q[a]
            qa = None if q is None else q[a]
            Pp: list[list[float]] = [[0.0] * k for _ in range(k)]
            for i in range(k):
                for j in range(i, k):
                    v = Fp[i][j]
                    c = Qa[i][j]
                    if pm and c != 0.0:
                        v = v + (c if qa is None else c * qa)
                    Pp[i][j] = Pp[j][i] = v
            xa = list(xp[a])
            if a == yaw:
                xa[0] = xy
            if upd:
                r = self.noise(a, depth)
                if rho is not None:
                    r = r * rho[a]
                S = Pp[0][0] + r
                y = (zy if a == yaw else z[a]) - xa[0]
                if wrap_yaw and a == yaw:
                    y = (y + _PI) % _TWO_PI - _PI
                Sinv = 1.0 / S
                w = y * Sinv
                p0 = [Pp[i][0] for i in range(k)]
                xa = [xa[i] + p0[i] * w for i in range(k)]
                Pa: list[list[float]] = [[0.0] * k for _ in range(k)]
                for i in range(k):
                    ki = p0[i] * Sinv
                    for j in range(i, k):
                        Pa[i][j] = Pa[j][i] = Pp[i][j] - ki * Pp[0][j]
            else:
                Pa = Pp
            if wrap_yaw and a == yaw:
                xa[0] = (xa[0] + _PI) % _TWO_PI - _PI
            x_new.append(xa)
            P_new.append(Pa)
        state.x, state.P, state.fresh = x_new, P_new, False
        return [xa[0] for xa in x_new]
