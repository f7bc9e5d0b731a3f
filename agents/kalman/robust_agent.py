"""The robust model-based agents: ``rts-robust-tuned`` (whole window) and ``kf-robust-tuned`` (causal).

=================== =========================================================================
``rts-robust-tuned`` the robust smoother of :mod:`agents.kalman.robust_fit` (AR(1) errors,
                    heavy tails, motion prior, depth bias, yaw clean-up), fitted on subtrain
``kf-robust-tuned``  the same model as a causal filter (the yaw clean-up uses past frames only)
=================== =========================================================================

Factory keyword arguments: ``scenario``, ``train`` (training windows; default the scenario's
``subtrain``), the switches ``ar1``, ``heavy_tail``, ``tail_em``, ``motion``, ``prior_mix``,
``bias``, ``yaw_clean`` (the ablation; all off is the plain ``rts-cv-tuned`` / ``kf-cv-tuned``),
``max_windows`` (training windows used by the fit, evenly spread; default 3000). Fits are kept
per process.
"""

from __future__ import annotations

from typing import Any

from agents.base import Agent, BoolArray, FloatArray, register_agent
from agents.kalman.params import load_tuned
from agents.kalman.robust_fit import RobustModel, RobustSwitches, estimate_robust, fit_robust
from kalpose_env.windows import WindowsDataset, scenario_windows

_FITS: dict[tuple[Any, ...], RobustModel] = {}
#: The switches of :class:`RobustSwitches`, each a factory keyword.
SWITCHES = ("ar1", "heavy_tail", "tail_em", "motion", "prior_mix", "bias", "yaw_clean")


class RobustAgent(Agent):
    """A fitted :class:`RobustModel` run as smoother or causal filter."""

    def __init__(self, model: RobustModel, *, smoother: bool) -> None:
        self.model = model
        self.smoother = smoother

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        return estimate_robust(self.model, meas, detected, smoother=self.smoother)


def switches_from(kw: dict[str, Any]) -> RobustSwitches:
    """The switches given among factory keyword arguments (defaults for the rest)."""
    base = RobustSwitches()
    vals = {k: kw[k] for k in SWITCHES if kw.get(k) is not None}
    return RobustSwitches(**{**base.__dict__, **vals})


def training_windows(scenario: str | None, train: WindowsDataset | None, max_windows: int) -> WindowsDataset:
    if train is None:
        if scenario is None:
            raise ValueError("the robust agents need scenario= or train= windows to fit on")
        train = scenario_windows(scenario, "subtrain")
    return train.spread(max_windows)


def make_robust(
    *,
    smoother: bool,
    scenario: str | None = None,
    train: WindowsDataset | None = None,
    max_windows: int = 3000,
    **kw: Any,
) -> RobustAgent:
    """A robust agent fitted on ``train`` (or the scenario's subtrain windows)."""
    sw = switches_from(kw)
    tr = training_windows(scenario, train, max_windows)
    key = (scenario, tr.config, tr.n_windows, sw, smoother)
    model = _FITS.get(key)
    if model is None:
        stored = load_tuned(scenario, "cv", "paper-rts" if smoother else "paper-kf")
        plain = stored[0] if stored is not None else None
        if sw.plain and plain is None:
            raise ValueError(f"every switch off needs the stored CV fit of scenario {scenario!r}")
        model = fit_robust(tr.meas, tr.detected, tr.gt, sw, plain=plain, smoother=smoother)
        _FITS[key] = model
    return RobustAgent(model, smoother=smoother)


#: The factory's keyword arguments besides the common ones (:func:`agents.make_agent` refuses others).
ROBUST_KEYWORDS = (*SWITCHES, "max_windows")


def _register() -> None:
    register_agent("rts-robust-tuned", lambda **kw: make_robust(smoother=True, **kw), ROBUST_KEYWORDS)
    register_agent("kf-robust-tuned", lambda **kw: make_robust(smoother=False, **kw), ROBUST_KEYWORDS)


_register()
