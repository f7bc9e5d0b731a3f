"""``rts-oracle``: the robust smoother that knows the simulated detector's hidden states.

On ``linear-gaussian`` the true model makes ``rts-true`` the optimum. The mono scenarios have no
linear-Gaussian truth, but their detector (:class:`~kalpose_env.detectors.MonoDetector`) is
known: ``rts-oracle`` is the smoother of :mod:`agents.kalman.robust_model` given

* the detector's true error model — per-axis bias and std at a pose
  (:meth:`~kalpose_env.detectors.MonoDetector.error_model`, ray coupling included), evaluated at
  the smoothed pose (two passes; the true pose is never used), and the true AR(1) coefficient ρ
  of every axis;
* its hidden per-frame states (:mod:`kalpose_env.hidden_states`): the error scale of each frame
  (occlusion × truncation × heavy-tail state, so each frame gets its true R and no tail has to be
  guessed) and the yaw mode's offset (flips and outliers removed exactly).

Per axis the model is then exactly the detector's: ``z_t − mean_t = p_t + std_t u_t`` with a
unit AR(1) ``u`` (a 10⁻⁴ white share keeps the innovation variances positive). The motion prior
(constant velocity; ``motion="ca"`` constant acceleration), its process noise q and the mixture
over its scale are fitted on the training windows (subtrain) exactly as for ``rts-robust-tuned``,
with the oracle's own error model. What remains is the error no window smoother can tell from
motion. It is a reference point of the simulator, not a bound on what can be done: an agent that
reads information the oracle does not (the simulated detection score) can pass it.

Like ``rts-robust-tuned`` it smooths in the world frame by default (:data:`agents.frame.DEFAULT_FRAMES`,
the ego motion removed from the motion prior, the error model kept in the camera frame);
``frame="camera"`` smooths camera-frame tracks. Only this agent reads the hidden states, and only
through :meth:`OracleAgent.estimate` (or ``estimate_world_dataset``) on a
:class:`~kalpose_env.windows.WindowsDataset` built by the simulated detector: bare measurements
(``estimate_arrays``, env stepping, detection files) carry no states and are refused with an error.

Factory keyword arguments: ``scenario`` (``synthetic-mono`` or ``kitti-mono``), ``train``
(training windows; default the scenario's ``subtrain``), ``motion``, ``max_windows`` (3000).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from agents.base import Agent, BoolArray, Direction, FloatArray, register_agent
from agents.kalman.robust_agent import training_windows
from agents.kalman.robust_fit import fit_robust
from agents.kalman.robust_model import KnownErrors, RobustModel, RobustSwitches, estimate_robust
from kalpose_env.hidden_states import hidden_windows
from kalpose_env.scenarios import SCENARIOS
from kalpose_env.windows import WindowsDataset

_FITS: dict[tuple[Any, ...], RobustModel] = {}


def known_errors(ds: WindowsDataset) -> KnownErrors:
    """The oracle's knowledge of the windows ``ds``: the detector's error model and the hidden
    per-frame states of its measurements (module docstring)."""
    hid = hidden_windows(ds)
    return KnownErrors(
        error_model=hid.detector.error_model,
        error_scale=hid.error_scale,
        yaw_offset=hid.yaw_offset,
        fx=hid.fx,
        box_height=np.asarray(ds.dims[..., 0], dtype=np.float64),
        rho=float(hid.detector.error_correlation),
    )


class OracleAgent(Agent):
    """The robust smoother with the detector's true error model and hidden states (module doc)."""

    #: Detection files carry no hidden states: Table 1 (:mod:`train.ap_table`) leaves this agent out.
    smooths_files = False

    def __init__(self, fit: Callable[[bool], RobustModel]) -> None:
        self._fit = fit

    @property
    def model(self) -> RobustModel:
        """The camera-frame model (fitted when first needed)."""
        return self._fit(False)

    @property
    def world_model(self) -> RobustModel:
        """The model for smoothing in the world frame (training windows' ego poses)."""
        return self._fit(True)

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        raise ValueError(
            "rts-oracle needs the simulated detector's hidden states of a windows dataset: call "
            "estimate(ds) on mono windows (bare measurements — env steps, detection files — carry none)"
        )

    def estimate_world_frame(
        self, meas: FloatArray, detected: BoolArray, T_world_cam: FloatArray
    ) -> FloatArray:
        """Refused like :meth:`estimate_arrays`: bare measurements carry no hidden states."""
        return self.estimate_arrays(meas, detected)

    def estimate(self, ds: WindowsDataset, direction: Direction = "forward") -> FloatArray:
        """Camera-frame smoothing of the windows ``ds`` with their hidden detector states."""
        return self._estimate(ds, direction, world=False)

    def estimate_world_dataset(self, ds: WindowsDataset, direction: Direction = "forward") -> FloatArray:
        """The same, smoothed in the world frame (``ds.T_world_cam``; how
        :class:`~agents.frame.WorldFrameAgent` runs this agent)."""
        return self._estimate(ds, direction, world=True)

    def _estimate(self, ds: WindowsDataset, direction: Direction, world: bool) -> FloatArray:
        if direction == "backward":
            return np.ascontiguousarray(self._estimate(ds.reversed(), "forward", world)[:, ::-1])
        if direction != "forward":
            raise ValueError(f"unknown direction {direction!r}; valid: forward, backward")
        model = self.world_model if world else self.model
        poses = ds.T_world_cam if world else None
        return estimate_robust(model, ds.meas, ds.detected, known=known_errors(ds), T_world_cam=poses)

    def trace(self, ds: WindowsDataset, direction: Direction = "forward") -> dict[str, npt.NDArray[Any]]:
        """:meth:`Agent.trace` keys with :meth:`estimate` as ``posterior`` (no filter internals)."""
        from kalpose_env.metrics import pose_errors

        est = self.estimate(ds, direction)
        order = np.arange(ds.window) if direction == "forward" else np.arange(ds.window)[::-1]
        gt = np.asarray(ds.gt[:, order])
        return {
            "measurement": np.asarray(ds.meas[:, order], dtype=np.float64),
            "detected": np.asarray(ds.detected[:, order], dtype=bool),
            "posterior": est[:, order],
            "gt": gt,
            "error": pose_errors(est[:, order], gt),
            "frame": order,
        }


def make_oracle(
    *,
    scenario: str | None = None,
    train: WindowsDataset | None = None,
    motion: str | None = None,
    max_windows: int = 3000,
    **_: Any,
) -> OracleAgent:
    """``rts-oracle`` fitted (its motion prior) on ``train`` or the scenario's subtrain windows."""
    if scenario is not None and (scenario not in SCENARIOS or SCENARIOS[scenario].detector != "mono"):
        mono = ", ".join(k for k, v in SCENARIOS.items() if v.detector == "mono")
        raise ValueError(
            f"rts-oracle exists for the simulated mono detector's scenarios ({mono}), not {scenario!r}"
        )
    sw = RobustSwitches(ar1=True, heavy_tail=False, motion=motion or "cv", bias=False, yaw_clean=False)
    tr = training_windows(scenario, train, max_windows)

    def fit(world: bool) -> RobustModel:
        key = (scenario, tr.config, tr.n_windows, sw, world)
        model = _FITS.get(key)
        if model is None:
            poses = tr.T_world_cam if world else None
            model = fit_robust(tr.meas, tr.detected, tr.gt, sw, known=known_errors(tr), T_world_cam=poses)
            _FITS[key] = model
        return model

    return OracleAgent(fit)


def _register() -> None:
    register_agent("rts-oracle", make_oracle, ("motion", "max_windows"))


_register()
