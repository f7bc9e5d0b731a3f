"""Smoothers that run with a self-fit: the robust smoother and the plain RTS, raw axes kept raw.

:class:`SelfFitAgent` is the smoother ``kalpose smooth`` runs with a fit of
:mod:`agents.selffit.fit`: ``kind="robust"`` the robust smoother of
:func:`~agents.kalman.robust_model.estimate_robust` (``rts-robust-tuned``'s engine) with the
self-fitted :class:`~agents.kalman.robust_model.RobustModel`, ``kind="cv"`` the plain RTS smoother of
``rts-cv-tuned`` (:class:`~agents.kalman.agent.KalmanAgent`) with the self-fitted
:class:`~agents.kalman.models.KFNoise`. On the axes the fit's safety rule keeps raw
(:attr:`~agents.selffit.fit.SelfFit.raw_axes`) every detected frame gets its measurement back.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from agents.base import Agent, BoolArray, FloatArray
from agents.kalman.agent import KalmanAgent
from agents.kalman.params import FitSettings, spec_for
from agents.kalman.robust_model import estimate_robust
from agents.selffit.fit import SelfFit
from kalpose_env.geometry import POSE_DIM

KINDS: Final[tuple[str, ...]] = ("robust", "cv")
#: The plain smoother's settings (as the shipped real-detector fits: wrap, flips, depth-dependent R).
PLAIN_SETTINGS: Final[FitSettings] = FitSettings(
    model="cv", depth_dependent=True, wrap_yaw=True, heading_flip=True, flip_mode="prediction"
)


class SelfFitAgent(Agent):
    """A smoother with a self-fitted noise model (module docstring)."""

    def __init__(self, fit: SelfFit, kind: str = "robust", *, respect_raw: bool = True) -> None:
        if kind not in KINDS:
            raise ValueError(f"unknown self-fit smoother {kind!r}; valid: {', '.join(KINDS)}")
        self.fit = fit
        self.kind = kind
        self.name = f"self-fit-{kind}"
        self.raw_axes = np.asarray(fit.raw_axes if respect_raw else (False,) * POSE_DIM, dtype=bool)
        self._model = fit.robust_model()
        self._plain = KalmanAgent(spec_for(fit.plain_noise(), PLAIN_SETTINGS), smoother=True)

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        m = np.asarray(meas, dtype=np.float64)
        d = np.asarray(detected, dtype=bool)
        if self.raw_axes.all():
            return np.where(d[..., None], m, 0.0)
        if self.kind == "robust":
            est = estimate_robust(self._model, m, d, smoother=True)
        else:
            est = self._plain.estimate_arrays(m, d)
        out = np.array(est, dtype=np.float64)
        for a in np.flatnonzero(self.raw_axes):
            out[..., a] = np.where(d, m[..., a], out[..., a])
        return out
