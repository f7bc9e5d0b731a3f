"""The robust model-based agents: ``rts-robust-tuned`` (whole window) and ``kf-robust-tuned`` (causal).

=================== =========================================================================
``rts-robust-tuned`` the robust smoother of :mod:`agents.kalman.robust_model` (AR(1) errors,
                    heavy tails, motion prior, depth bias, yaw clean-up), fitted on subtrain
``kf-robust-tuned``  the same model as a causal filter (the yaw clean-up uses past frames only)
=================== =========================================================================

Factory keyword arguments: ``scenario``, ``train`` (training windows; default the scenario's
``subtrain``), the switches ``ar1``, ``heavy_tail``, ``tail_em``, ``motion``, ``prior_mix``,
``bias``, ``yaw_clean`` (the ablation; all off is the plain ``rts-cv-tuned`` / ``kf-cv-tuned``),
``max_windows`` (training windows used by the fit, evenly spread; default 3000). Fits are kept
per process and made when first needed, one per frame: both agents run in the world frame by
default (:data:`agents.frame.DEFAULT_FRAMES`: the ego motion removed from the motion prior, the
error model kept in the camera frame; ``frame="camera"`` smooths camera-frame tracks).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from agents.base import Agent, BoolArray, FloatArray, register_agent
from agents.fit_cache import fit_robust_cached
from agents.kalman.params import load_tuned
from agents.kalman.robust_model import RobustModel, RobustSwitches, estimate_robust
from kalpose_env.windows import WindowsDataset, scenario_windows

_FITS: dict[tuple[Any, ...], RobustModel] = {}
#: The switches of :class:`RobustSwitches`, each a factory keyword.
SWITCHES = ("ar1", "heavy_tail", "tail_em", "motion", "prior_mix", "bias", "yaw_clean")


class RobustAgent(Agent):
    """A :class:`RobustModel` run as smoother or causal filter, fitted when first needed: for the
    camera frame (:attr:`model`) or, run by :class:`~agents.frame.WorldFrameAgent`, for the world
    frame (:attr:`world_model`, :meth:`estimate_world_frame`)."""

    def __init__(self, fit: Callable[[bool], RobustModel], *, smoother: bool) -> None:
        self._fit = fit
        self.smoother = smoother

    @property
    def model(self) -> RobustModel:
        """The camera-frame model."""
        return self._fit(False)

    @property
    def world_model(self) -> RobustModel:
        """The model fitted for smoothing in the world frame (training windows' ego poses)."""
        return self._fit(True)

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        return estimate_robust(self.model, meas, detected, smoother=self.smoother)

    def estimate_world_frame(
        self, meas: FloatArray, detected: BoolArray, T_world_cam: FloatArray
    ) -> FloatArray:
        """Camera-frame estimates (N, T, 4) smoothed in the world frame (the ego motion removed from
        the motion prior; :func:`~agents.kalman.robust_model.estimate_robust` with ``T_world_cam``)."""
        return estimate_robust(
            self.world_model, meas, detected, smoother=self.smoother, T_world_cam=T_world_cam
        )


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

    def fit(world: bool) -> RobustModel:
        key = (scenario, tr.config, tr.n_windows, sw, smoother, world)
        model = _FITS.get(key)
        if model is None:
            if world and sw.plain:
                raise ValueError(
                    "every switch off is the plain smoother of the camera frame (rts-cv-tuned / kf-cv-tuned "
                    "run in the world frame with their own fit): make this agent with frame='camera'"
                )
            stored = load_tuned(scenario, "cv", "paper-rts" if smoother else "paper-kf")
            plain = stored[0] if stored is not None else None
            if sw.plain and plain is None:
                raise ValueError(f"every switch off needs the stored CV fit of scenario {scenario!r}")
            poses = tr.T_world_cam if world else None
            model = fit_robust_cached(  # made once per machine (agents.fit_cache)
                tr.meas, tr.detected, tr.gt, sw, plain=plain, smoother=smoother, T_world_cam=poses
            )
            _FITS[key] = model
        return model

    return RobustAgent(fit, smoother=smoother)


#: The factory's keyword arguments besides the common ones (:func:`agents.make_agent` refuses others).
ROBUST_KEYWORDS = (*SWITCHES, "max_windows")


def _register() -> None:
    register_agent("rts-robust-tuned", lambda **kw: make_robust(smoother=True, **kw), ROBUST_KEYWORDS)
    register_agent("kf-robust-tuned", lambda **kw: make_robust(smoother=False, **kw), ROBUST_KEYWORDS)


_register()
