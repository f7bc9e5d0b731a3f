"""Heading-flip correction (AB3DMOT) for the Kalman update: a detector's yaw may be off by π.

Monocular detectors often confuse a car's front and back, reporting ``θ + π``. Before an update,
where the measured yaw ``z_θ`` and the predicted yaw ``x⁻_θ`` differ by more than a gate
(π/2 by default)::

    |wrap(z_θ − x⁻_θ)| > gate

one of the two is turned by π (and re-wrapped to [−π, π)):

* ``flip_mode="prediction"`` (AB3DMOT): the prediction, ``x⁻_θ ← wrap(x⁻_θ + π)`` — the track
  follows the detector's heading;
* ``flip_mode="measurement"``: the measurement, ``z_θ ← wrap(z_θ + π)`` — the flip is treated as
  a detector error and the track keeps its heading.

The model-based filter (:func:`agents.kalman.equations.kf_mean_update`) uses the fixed gate π/2;
the RL noise tuner (:mod:`agents.rl_tuned.tuner`) may set the gate per track from its action.
"""

from __future__ import annotations

from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import YAW, angle_diff, wrap_angle

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
FlipMode = Literal["prediction", "measurement"]
FLIP_MODES: Final[tuple[str, ...]] = ("prediction", "measurement")


def correct_heading_flip(
    x: FloatArray,
    z: FloatArray,
    det: BoolArray,
    *,
    flip_mode: FlipMode = "prediction",
    gate: float | FloatArray = np.pi / 2,
    yaw_index: int = YAW,
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Turn the prediction or the measurement by π where a heading flip is detected.

    Args:
        x: (N, d) predicted means x⁻.  z: (N, m) measurements.  det: (N,) rows that get an update.
        flip_mode: ``"prediction"`` or ``"measurement"`` (module docstring).
        gate: the flip threshold on ``|wrap(z_θ − x⁻_θ)|``, a scalar or (N,).
        yaw_index: the yaw's index in x and z (the pose comes first in every state layout here).
    Returns:
        ``(x⁻ used, z used, flipped (N,))``; the inputs themselves are never modified (a copy is
        turned where a flip was found).
    Raises:
        ValueError: an unknown ``flip_mode`` (only checked when some row flips).
    """
    dyaw = angle_diff(z[:, yaw_index], x[:, yaw_index])
    flipped = det & (np.abs(dyaw) > gate)
    if np.any(flipped):
        if flip_mode == "prediction":
            x = x.copy()
            x[flipped, yaw_index] = wrap_angle(x[flipped, yaw_index] + np.pi)
        elif flip_mode == "measurement":
            z = z.copy()
            z[flipped, yaw_index] = wrap_angle(z[flipped, yaw_index] + np.pi)
        else:
            raise ValueError(f"unknown flip_mode {flip_mode!r}; valid: {FLIP_MODES}")
    return x, z, flipped
