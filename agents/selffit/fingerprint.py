"""What a self-fit saw, so that files from another detector are said, not swallowed.

:func:`fingerprint` records, for the files a fit was made on:

* ``innovation_rms`` per depth bin (:data:`FP_EDGES`) and axis: the RMS of the fitted white-noise
  filter's one-step innovations ``z_t − ẑ_t⁻`` (metres, radians) and ``frames`` per bin — the
  detector's scale as the smoother meets it;
* ``miss_rate`` (missed frames inside tracks / frames of tracks) and ``miss_run`` (mean length of
  a run of missed frames);
* ``score_quantiles`` (5, 25, 50, 75, 95 %) of the detection scores;
* ``n_tracks``, ``n_detections``, ``n_chunks``, ``has_heading``.

:func:`check_fingerprint` computes the same statistics of new tracks *with the fit's own filter*
and returns one warning per mismatch, each naming it: innovations more than :data:`SCALE_FACTOR`
times the fit's (or less than 1 / that) in a depth bin with at least :data:`MIN_FRAMES` frames on
both sides, a miss rate :data:`MISS_DELTA` away, a median score outside the fit's 5–95 % range,
a heading where the fit had none (or none where it had one). The same detector on other
sequences stays well inside these bounds (``tests/agents/test_selffit.py``); another detector does
not.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Final, Protocol

import numpy as np
import numpy.typing as npt

from agents.selffit.data import FitData, fit_data
from agents.selffit.likelihood import AxisParams, as_tensors, axis_innovations, pack
from kalpose_env.geometry import POSE_DIM, POSE_FIELDS
from kalpose_env.linking import LinkedTrack

FloatArray = npt.NDArray[np.float64]
#: Depth-bin edges (m) of the innovation scales.
FP_EDGES: Final[tuple[float, ...]] = (0.0, 10.0, 20.0, 30.0, 40.0, 60.0, 1000.0)
#: Innovation-scale ratio beyond which a bin is a mismatch (3: sequences differ by up to 2× for one
#: detector — PointRCNN on sequences 5, 10 reads 0.47-0.49× its fit on 5, 7, 10, 19 in x).
SCALE_FACTOR: Final[float] = 3.0
#: Frames a bin needs (in the fit and in the new files) to be compared.
MIN_FRAMES: Final[int] = 50
#: Absolute miss-rate difference that is a mismatch.
MISS_DELTA: Final[float] = 0.15
_QUANTILES: Final[tuple[float, ...]] = (5.0, 25.0, 50.0, 75.0, 95.0)


class FittedNoise(Protocol):
    """What the fingerprint reads of a fit (a :class:`~agents.selffit.fit.SelfFit`, which makes its
    fingerprint with this module): the white-noise model whose filter gives the innovations and
    the fingerprint stored with it."""

    @property
    def plain(self) -> AxisParams: ...

    @property
    def fingerprint(self) -> dict[str, Any]: ...


def _bin_label(i: int) -> str:
    lo, hi = FP_EDGES[i], FP_EDGES[i + 1]
    return f"{lo:.0f}–{hi:.0f} m" if hi < 1000 else f"{lo:.0f}+ m"


def miss_pattern(detected: Sequence[npt.NDArray[np.bool_]]) -> tuple[float, float]:
    """``(miss rate, mean miss run)`` inside tracks that span first to last detection."""
    frames = missed = runs = 0
    for d in detected:
        d = np.asarray(d, dtype=bool)
        frames += len(d)
        missed += int((~d).sum())
        runs += int(np.sum(~d[1:] & d[:-1])) if len(d) > 1 else 0
    return missed / max(frames, 1), missed / max(runs, 1)


def fingerprint(fit: FittedNoise, data: FitData) -> dict[str, Any]:
    """The statistics of the module docstring of ``data`` under ``fit``'s white-noise filter."""
    z, v, d = as_tensors(data.z, data.valid, data.depth)
    y, _, m = axis_innovations(pack(fit.plain), z, v, d, ar=False)
    b = np.clip(np.searchsorted(np.asarray(FP_EDGES), data.depth, side="right") - 1, 0, len(FP_EDGES) - 2)
    rms = np.full((len(FP_EDGES) - 1, POSE_DIM), np.nan)
    frames = np.zeros((len(FP_EDGES) - 1, POSE_DIM), dtype=np.int64)
    for i in range(len(FP_EDGES) - 1):
        for a in range(POSE_DIM):
            sel = m[..., a] & (b == i)
            frames[i, a] = int(sel.sum())
            if sel.any():
                rms[i, a] = float(np.sqrt(np.mean(y[..., a][sel] ** 2)))
    rate, run = miss_pattern(list(data.detected))
    sc = data.scores
    q = np.percentile(sc, _QUANTILES).tolist() if len(sc) else []
    return {
        "edges": list(FP_EDGES),
        "innovation_rms": np.where(np.isfinite(rms), rms, -1.0).tolist(),
        "frames": frames.tolist(),
        "miss_rate": rate,
        "miss_run": run,
        "score_quantiles": q,
        "n_tracks": data.n_tracks,
        "n_detections": data.n_detections,
        "n_chunks": data.n_chunks,
        "has_heading": data.has_heading,
    }


def check_fingerprint(
    fit: FittedNoise, tracks: Sequence[LinkedTrack] | FitData, scores: FloatArray | None = None
) -> list[str]:
    """Warnings (empty: the files look like the fit's) for linked ``tracks`` (or prepared
    :class:`FitData`) against the fit's fingerprint (module docstring)."""
    if isinstance(tracks, FitData):
        data = tracks
    else:
        if not tracks:
            return ["no track to compare with the fit's fingerprint"]
        try:
            data = fit_data([t.meas for t in tracks], [t.detected for t in tracks], scores, len(tracks))
        except ValueError as e:
            return [f"cannot compare with the fit's fingerprint: {e}"]
    ref = fit.fingerprint
    if not ref:
        return ["the fit carries no fingerprint: nothing to check the files against"]
    new = fingerprint(fit, data)
    out: list[str] = []
    r0, r1 = np.asarray(ref["innovation_rms"]), np.asarray(new["innovation_rms"])
    f0, f1 = np.asarray(ref["frames"]), np.asarray(new["frames"])
    for i in range(r0.shape[0]):
        for a in range(POSE_DIM):
            if f0[i, a] < MIN_FRAMES or f1[i, a] < MIN_FRAMES or r0[i, a] <= 0 or r1[i, a] < 0:
                continue
            ratio = r1[i, a] / r0[i, a]
            if ratio > SCALE_FACTOR or ratio < 1.0 / SCALE_FACTOR:
                out.append(
                    f"{POSE_FIELDS[a]} innovations at {_bin_label(i)} are {ratio:.2g}× the fit's scale "
                    f"({r1[i, a]:.3g} vs {r0[i, a]:.3g}): these files look like another detector"
                )
    if abs(new["miss_rate"] - ref["miss_rate"]) > MISS_DELTA:
        out.append(f"miss rate {100 * new['miss_rate']:.0f} % vs the fit's {100 * ref['miss_rate']:.0f} %")
    q0, q1 = ref.get("score_quantiles") or [], new.get("score_quantiles") or []
    if q0 and q1 and not (q0[0] <= q1[2] <= q0[-1]):
        out.append(
            f"median score {q1[2]:.3g} outside the fit's 5–95 % score range [{q0[0]:.3g}, {q0[-1]:.3g}]"
        )
    if bool(new["has_heading"]) != bool(ref["has_heading"]):
        had = "had" if ref["has_heading"] else "had no"
        now = "have" if new["has_heading"] else "have no"
        out.append(f"the fit's files {had} heading, these {now} (rotation_y)")
    return out
