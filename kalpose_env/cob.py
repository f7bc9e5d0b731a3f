"""Conditional Output Blocks (COB): combine a forward and a backward estimate of the same window.

The paper's empirical rule: a Kalman filter is only as good as its start, and near detections are
more precise, so per window keep the branch whose *first* step is nearer to the camera, judged by
the measured depth (forward starts at frame 0, backward at frame T-1). A missed end frame is
judged by the nearest detected frame from that end; a window with no detection keeps forward.

A COB is any callable ``cob(forward, backward, meas, detected) -> (combined, choice)`` over
batched arrays: ``forward``/``backward`` (N, T, 4) in forward time order, ``meas`` (N, T, 4),
``detected`` (N, T); ``combined`` (N, T, 4) and ``choice`` (N,) the weight of the backward branch
(0 = forward kept, 1 = backward kept; learned COBs may return values in between).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import Z

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
CobFn = Callable[[FloatArray, FloatArray, FloatArray, BoolArray], tuple[FloatArray, FloatArray]]


def end_depths(meas: FloatArray, detected: BoolArray) -> tuple[FloatArray, FloatArray]:
    """Measured depth at the first detected frame from each end, (N,) each (inf if none)."""
    meas = np.asarray(meas, dtype=np.float64)
    det = np.asarray(detected, dtype=bool)
    n, t = det.shape
    any_det = det.any(axis=1)
    first = np.argmax(det, axis=1)
    last = t - 1 - np.argmax(det[:, ::-1], axis=1)
    rows = np.arange(n)
    z_first = np.where(any_det, meas[rows, first, Z], np.inf)
    z_last = np.where(any_det, meas[rows, last, Z], np.inf)
    return z_first, z_last


def empirical_cob(
    forward: FloatArray, backward: FloatArray, meas: FloatArray, detected: BoolArray
) -> tuple[FloatArray, FloatArray]:
    """The paper's rule: keep backward iff its start (frame T-1) is nearer than frame 0."""
    z_first, z_last = end_depths(meas, detected)
    choice = (z_last < z_first).astype(np.float64)
    combined = np.where(choice[:, None, None] > 0.5, backward, forward)
    return combined, choice
