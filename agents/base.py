"""The agent interface: anything that turns measurements into pose estimates.

Every agent offers two forms that must agree (a test checks it through the env):

* **batched** — :meth:`Agent.estimate_arrays` over whole windows, ``meas`` (N, T, 4) and
  ``detected`` (N, T) in, estimates (N, T, 4) out; :meth:`Agent.estimate` runs it on a
  :class:`~kalpose_env.windows.WindowsDataset` (``direction="backward"`` on the reversed windows,
  with the output flipped back to forward time).
* **step by step** — SB3's ``predict(observation, state, episode_start, deterministic)`` on the
  Dict observation of ``KalPose-v0`` (single or batched over vectorised envs). The default
  implementation runs the batched form over the part of the window the observation shows
  (``window`` where ``window_mask``) and returns the estimate of the current ``step``: exact for
  any agent, O(T) per step. Recursive agents (Kalman filters, RNNs) override it with a true
  one-step update carried in ``state``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final, Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from kalpose_env.windows import WindowsDataset

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Direction = Literal["forward", "backward"]
ObsDict = Mapping[str, npt.NDArray[Any]]

# Observation keys of KalPose-v0 (one place for every consumer).
OBS_MEASUREMENT: Final = "measurement"
OBS_DETECTED: Final = "detected"
OBS_WINDOW: Final = "window"
OBS_WINDOW_MASK: Final = "window_mask"
OBS_STEP: Final = "step"


@runtime_checkable
class PolicyPredictor(Protocol):
    """SB3's predictor protocol: what ``evaluate_policy`` needs."""

    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: npt.NDArray[np.bool_] | None = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], Any]: ...


def batch_observation(
    observation: ObsDict,
) -> tuple[FloatArray, BoolArray, npt.NDArray[np.int64], bool]:
    """Normalise a single or vectorised observation to batched arrays.

    Returns ``window`` (B, T, 4), ``window_mask`` (B, T), ``step`` (B,) and whether the input
    was a single (unbatched) observation.
    """
    window = np.asarray(observation[OBS_WINDOW], dtype=np.float64)
    single = window.ndim == 2
    if single:
        window = window[None]
    mask = np.asarray(observation[OBS_WINDOW_MASK]).reshape(window.shape[0], -1) > 0.5
    step = np.asarray(observation[OBS_STEP]).reshape(window.shape[0]).round().astype(np.int64)
    return window, mask, step, single


class Agent:
    """Base class: subclasses implement :meth:`estimate_arrays` (and may override predict)."""

    name: str = "agent"
    #: Training seed of the loaded weights, and every shipped training seed of this agent (empty:
    #: nothing shipped per seed, e.g. a model-based filter or weights from a run directory).
    #: ``kalpose compare`` reports agents with shipped seeds as mean ± std over them.
    train_seed: int = 0
    train_seeds: Sequence[int] = ()

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        """Estimates (N, T, 4) for measurements (N, T, 4) with mask (N, T), in the given order."""
        raise NotImplementedError

    def training_cost(self) -> dict[str, Any] | None:
        """What training (or fitting) this agent cost: ``wall_s`` (None if not logged),
        ``frames`` (training frames), ``env_steps`` (RL environment steps) and ``parts`` (per
        network or fit). None for agents with nothing trained or fitted."""
        return None

    def estimate(self, ds: WindowsDataset, direction: Direction = "forward") -> FloatArray:
        """Batched estimates over a windows dataset, returned in forward time order.

        ``direction="backward"`` feeds the time-reversed windows (the paper's S^b) and flips
        the result back, so the output always lines up with ``ds.gt``.
        """
        if direction == "forward":
            return self.estimate_arrays(np.asarray(ds.meas), np.asarray(ds.detected))
        if direction == "backward":
            rev = self.estimate_arrays(
                np.ascontiguousarray(ds.meas[:, ::-1]), np.ascontiguousarray(ds.detected[:, ::-1])
            )
            return np.ascontiguousarray(rev[:, ::-1])
        raise ValueError(f"unknown direction {direction!r}; valid: forward, backward")

    def trace_arrays(self, meas: FloatArray, detected: BoolArray) -> dict[str, npt.NDArray[Any]]:
        """Per-step internals over whole windows, in the given time order.

        Always ``measurement`` (N, T, 4), ``detected`` (N, T) and ``posterior`` (N, T, 4) (the
        estimate). Filters add what they have: ``prior`` (N, T, 4), ``innovation`` (N, T, 4),
        ``gain`` (N, T, 4, 4) (the pose block of K), ``covariance`` (N, T, 4, 4) (the pose block
        of the posterior P). Subclasses extend this; the default has no internals.
        """
        return {
            "measurement": np.asarray(meas, dtype=np.float64),
            "detected": np.asarray(detected, dtype=bool),
            "posterior": self.estimate_arrays(meas, detected),
        }

    def trace(self, ds: WindowsDataset, direction: Direction = "forward") -> dict[str, npt.NDArray[Any]]:
        """:meth:`trace_arrays` on a dataset plus ``gt`` and ``error`` (posterior − gt, yaw wrapped).

        Returned in *stream* order of ``direction`` (for ``backward``, step 0 is the last frame),
        with ``frame`` (T,) giving the forward-time index of each step.
        """
        from kalpose_env.metrics import pose_errors

        if direction not in ("forward", "backward"):
            raise ValueError(f"unknown direction {direction!r}; valid: forward, backward")
        order = np.arange(ds.window) if direction == "forward" else np.arange(ds.window)[::-1]
        meas = np.ascontiguousarray(ds.meas[:, order])
        det = np.ascontiguousarray(ds.detected[:, order])
        tr = self.trace_arrays(meas, det)
        gt = np.asarray(ds.gt[:, order])
        tr["gt"] = gt
        tr["error"] = pose_errors(tr["posterior"], gt)
        tr["frame"] = order
        return tr

    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: npt.NDArray[np.bool_] | None = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], Any]:
        """SB3-style one-step prediction from a KalPose-v0 observation (see the module doc)."""
        window, mask, step, single = batch_observation(observation)
        est = self.estimate_arrays(np.where(mask[..., None], window, 0.0), mask)
        action = est[np.arange(len(step)), np.clip(step, 0, window.shape[1] - 1)]
        out = action.astype(np.float32)
        return (out[0] if single else out), state


AgentFactory = Callable[..., Agent]
_REGISTRY: dict[str, AgentFactory] = {}


def register_agent(name: str, factory: AgentFactory) -> None:
    """Register ``factory(**kwargs) -> Agent`` under ``name`` (re-registering replaces it)."""
    _REGISTRY[name] = factory


def agent_names() -> list[str]:
    """Registered agent names, sorted."""
    return sorted(_REGISTRY)


def make_agent(name: str, **kwargs: Any) -> Agent:
    """Make an agent by name. Unknown names raise ValueError listing the valid ones.

    Common keyword arguments (each agent takes what it needs and ignores the rest):
    ``scenario`` (e.g. ``"synthetic-mono"``), ``train`` (a training WindowsDataset for agents
    that fit something), ``model`` (the linear-gaussian source's true model), ``seed``.
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown agent {name!r}; valid agents: {', '.join(agent_names())}")
    agent = _REGISTRY[name](**kwargs)
    agent.name = name
    return agent
