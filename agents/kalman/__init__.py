"""Model-based Kalman filters and RTS smoothers over the pose, batched over windows.

* :mod:`agents.kalman.core` — ``kf_predict`` / ``kf_update`` / ``kf_step`` (one batched cycle,
  for step-by-step users such as the RL noise tuner), :class:`KFSpec`, ``kf_filter`` and
  ``rts_smooth`` over whole windows.
* :mod:`agents.kalman.models` — CV / CA motion models, :class:`KFNoise`, ``make_spec``.
* :mod:`agents.kalman.fit` — noise fitting (ML, paper loss), stored values, ``fit_and_store``.
* :mod:`agents.kalman.agent` — the agents ``kf-cv``, ``kf-ca``, ``rts-cv``, ``kf-cv-tuned``,
  ``rts-cv-tuned``, ``kf-true``, ``rts-true`` (registered on import).
"""

from agents.kalman.agent import KalmanAgent, make_model_based, make_true, make_tuned
from agents.kalman.core import (
    FilterResult,
    KFSpec,
    KFState,
    SmoothResult,
    UpdateResult,
    kf_filter,
    kf_predict,
    kf_step,
    kf_update,
    rts_smooth,
    spec_step,
)
from agents.kalman.fit import FitSettings, fit_and_store, fit_noise, load_tuned
from agents.kalman.models import KFNoise, MotionModel, make_spec, spec_from_linear_gaussian

__all__ = [
    "FilterResult",
    "FitSettings",
    "KFNoise",
    "KFSpec",
    "KFState",
    "KalmanAgent",
    "MotionModel",
    "SmoothResult",
    "UpdateResult",
    "fit_and_store",
    "fit_noise",
    "kf_filter",
    "kf_predict",
    "kf_step",
    "kf_update",
    "load_tuned",
    "make_model_based",
    "make_spec",
    "make_true",
    "make_tuned",
    "rts_smooth",
    "spec_from_linear_gaussian",
    "spec_step",
]
