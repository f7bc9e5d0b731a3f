"""The Kalman filter's per-step internals in any frame (``kalpose debug``).

:func:`kalman_internals` gives the prior, innovation, gain, covariance and heading flips of a
Kalman filter or RTS smoother over measurements in whichever frame they are given (with the
camera's poses in that frame, R is moved by the camera's rotation,
:class:`~agents.kalman.filter.MeasurementFrame`):

    prior        H x⁻_k                           (x⁻_k = F x_{k-1}, after a heading-flip turn)
    innovation   y_k = r_k − H x⁻_k               (yaw wrapped; 0 where nothing was measured)
    gain         H K_k,   K_k = P⁻_k Hᵀ S_k⁻¹,  S_k = H P⁻_k Hᵀ + R_k   (0 where no update)
    covariance   H P_k Hᵀ                         (the smoothed P for an RTS smoother)

The world-frame trace of any agent (:func:`agents.frame.world_trace`, what
:meth:`WorldFrameAgent.trace <agents.frame.WorldFrameAgent.trace>` gives) lives beside the
world-frame estimate in :mod:`agents.frame` and uses this module for a Kalman filter's internals.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from agents.base import BoolArray, FloatArray
from agents.kalman.filter import kf_filter
from agents.kalman.smoother import rts_smooth
from agents.kalman.spec import KFSpec

Trace = dict[str, npt.NDArray[Any]]


def kalman_internals(
    spec: KFSpec,
    meas: FloatArray,
    detected: BoolArray,
    *,
    smoother: bool = False,
    T_filter_cam: FloatArray | None = None,
) -> Trace:
    """``prior``, ``innovation``, ``gain``, ``covariance`` and ``flipped`` of the Kalman filter
    ``spec`` over ``meas`` (N, T, 4) (module docstring), in the frame of ``meas``; ``T_filter_cam``:
    the camera's poses in that frame (None: ``meas`` is camera-frame)."""
    r = kf_filter(meas, detected, spec, T_filter_cam=T_filter_cam)
    H = spec.H
    HP = np.einsum("md,ntde->ntme", H, np.nan_to_num(r.P_prior))  # H P⁻
    S_safe = np.where(r.updated[..., None, None], r.S, np.eye(r.S.shape[-1]))
    Kt = np.linalg.solve(S_safe, HP)  # Kᵀ = S⁻¹ H P⁻ (S symmetric)
    gain = np.where(r.updated[..., None, None], np.einsum("md,ntkd->ntmk", H, Kt), 0.0)
    P = rts_smooth(r, spec).P if smoother else r.P
    return {
        "prior": np.einsum("md,ntd->ntm", H, np.nan_to_num(r.x_prior)),
        "innovation": np.asarray(r.y),
        "gain": gain,
        "covariance": np.einsum("md,ntde,ke->ntmk", H, np.nan_to_num(P), H),
        "flipped": np.asarray(r.flipped),
    }
