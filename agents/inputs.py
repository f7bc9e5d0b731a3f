"""The one validator of batched measurement windows, used by every agent and filter.

Every estimator in :mod:`agents` takes windows ``meas`` (N, T, m) with a detection mask
``detected`` (N, T) (m = 4 for the pose ``[x, y, z, θ]``). :func:`check_windows` checks the
shapes and cleans the data the same way for all of them:

* ``meas`` must be (N, T, m) with N, T ≥ 1 and ``detected`` (N, T), else ValueError naming the
  array and the shapes;
* a frame is *valid* where it was detected and every component of its measurement is finite;
  a NaN or inf entry makes the frame count as missed;
* invalid frames get the measurement 0, so nothing non-finite enters the arithmetic.

It lives below every estimator (it imports nothing from :mod:`agents`), so the Kalman filters,
the EDLKF networks, the COB and the agent classes can all call it.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import POSE_DIM

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def check_windows(
    meas: npt.ArrayLike, detected: npt.ArrayLike, dim: int = POSE_DIM
) -> tuple[FloatArray, BoolArray]:
    """Validate windows ``meas`` (N, T, dim) and ``detected`` (N, T); return cleaned copies.

    Returns ``(z, valid)``: ``z`` a float64 copy of ``meas`` with invalid frames set to 0 and
    ``valid`` (N, T) = ``detected & all(isfinite(meas), axis=-1)``.

    Raises:
        ValueError: ``meas must have shape (N, T, dim) with N, T >= 1, got …`` or
            ``detected must have shape (N, T), got …``.
    """
    z = np.array(meas, dtype=np.float64)
    d = np.asarray(detected)
    if z.ndim != 3 or z.shape[-1] != dim or z.shape[0] < 1 or z.shape[1] < 1:
        raise ValueError(f"meas must have shape (N, T, {dim}) with N, T >= 1, got {z.shape}")
    if d.shape != z.shape[:2]:
        raise ValueError(f"detected must have shape {z.shape[:2]} (N, T), got {d.shape}")
    valid = d.astype(bool) & np.all(np.isfinite(z), axis=-1)
    z[~valid] = 0.0
    return z, valid


def first_valid(window: FloatArray, mask: BoolArray) -> tuple[FloatArray, BoolArray]:
    """First valid measurement of each window (N, m) and whether one exists (N,).

    ``window`` (N, T, m), ``mask`` (N, T); a frame is valid where ``mask`` and every component is
    finite. Windows without a valid frame get zeros.
    """
    m = mask & np.all(np.isfinite(window), axis=-1)
    has = m.any(axis=1)
    first = np.argmax(m, axis=1)
    out = np.where(has[:, None], window[np.arange(len(window)), first], 0.0)
    return out, has
