"""Model-based Kalman filters and RTS smoothers over the pose, batched over windows.

The modules, in import order (each imports only the ones above it):

* :mod:`agents.kalman.linalg` — PSD checks, batched Cholesky inverses, shared covariance rows.
* :mod:`agents.kalman.flip` — the AB3DMOT heading-flip correction.
* :mod:`agents.kalman.equations` — ``kf_predict`` / ``kf_update`` / ``kf_step``: one batched
  predict → update cycle (for step-by-step users such as the RL noise tuner).
* :mod:`agents.kalman.spec` — :class:`KFSpec` (validated F, H, Q, R, prior, angle options) and
  :class:`KFState`.
* :mod:`agents.kalman.filter` — ``spec_step`` (one frame of a spec) and ``kf_filter`` (windows).
* :mod:`agents.kalman.smoother` — ``rts_smooth``.
* :mod:`agents.kalman.estimate` — ``estimate_poses``: the pose output of a filter or smoother.
* :mod:`agents.kalman.models` — CV / CA motion models, :class:`KFNoise`, ``make_spec``.
* :mod:`agents.kalman.params` — :class:`FitSettings` and the stored fits (``load_tuned``).
* :mod:`agents.kalman.fit` — noise fitting (ML, paper loss); :mod:`agents.kalman.fit_cli` —
  ``fit_and_store`` and its CLI.
* :mod:`agents.kalman.agent` — the agents ``kf-cv``, ``kf-ca``, ``rts-cv``, ``kf-cv-tuned``,
  ``rts-cv-tuned``, ``kf-true``, ``rts-true`` (registered on import).
* :mod:`agents.kalman.fastfit` — the same noise fits with exact (autograd) gradients, reused by
  data hash.
* :mod:`agents.kalman.robust` (engine: AR(1) error states, heavy-tail weights, yaw clean-up),
  :mod:`agents.kalman.tail_hmm` (the heavy-tail state's Markov chain), :mod:`agents.kalman.robust_model`
  (the model and its estimates), :mod:`agents.kalman.robust_fit` (fitted on subtrain) and
  :mod:`agents.kalman.robust_agent` — ``rts-robust-tuned``, ``kf-robust-tuned``.
* :mod:`agents.kalman.oracle` — ``rts-oracle``: the robust smoother given the simulated mono
  detector's true error model and hidden per-frame states (it knows the simulated detector's
  hidden states: a reference point of the simulator, not a bound).
"""

from agents.kalman import oracle as _oracle  # noqa: F401  (registers rts-oracle)
from agents.kalman import robust_agent as _robust_agent  # noqa: F401  (registers the robust agents)
from agents.kalman.agent import KalmanAgent, make_model_based, make_true, make_tuned
from agents.kalman.equations import UpdateResult, kf_predict, kf_step, kf_update
from agents.kalman.estimate import estimate_poses
from agents.kalman.filter import FilterResult, kf_filter, spec_step
from agents.kalman.fit import fit_noise
from agents.kalman.fit_cli import fit_and_store
from agents.kalman.models import KFNoise, MotionModel, make_spec, spec_from_linear_gaussian
from agents.kalman.params import FitSettings, load_tuned
from agents.kalman.smoother import SmoothResult, rts_smooth
from agents.kalman.spec import KFSpec, KFState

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
    "estimate_poses",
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
