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

Episode starts: a recursive agent restarts an env's state where ``episode_start`` is set *or* the
observation's ``step`` is 0 (:func:`episode_starts`). Both are needed: with Gymnasium 1.x's
default ``NEXT_STEP`` autoreset the obvious loop (``episode_start = terminated | truncated`` of
the previous step) flags the terminal observation, and the new episode's first observation
(step 0) comes one call later; with ``SAME_STEP`` (and SB3's VecEnv) the two coincide.
A ``step`` outside ``[0, T - 1]`` or not an integer is refused (:func:`observation_steps`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, Final, Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from agents.agent_keywords import check_agent_keywords
from kalpose_env.checks import check_instance, check_name, check_pose_array
from kalpose_env.ego import check_frame
from kalpose_env.scenarios import refuse_locked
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
OBS_DIRECTION: Final = "direction"
#: With ``ego_pose=True`` (world-frame agents need them, :mod:`agents.frame`): the camera's pose
#: ``T_world_cam`` (4, 4) at the current frame and at every frame of ``window`` (T, 4, 4).
OBS_EGO: Final = "T_world_cam"
OBS_WINDOW_EGO: Final = "window_T_world_cam"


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


def observation_steps(observation: ObsDict, n: int, t: int | None = None) -> npt.NDArray[np.int64] | None:
    """The ``step`` (n,) of a single or vectorised observation, checked: integers in
    ``[0, t - 1]`` (``t``: the window length; None: only ``>= 0``). None if there is no ``step``.

    Raises:
        ValueError: ``observation step must be an integer in [0, 19], got 50``.
    """
    if OBS_STEP not in observation:
        return None
    value = observation[OBS_STEP]
    if n == 1 and isinstance(value, np.ndarray) and value.size == 1 and value.dtype.kind in "fiu":
        v = float(value.reshape(-1)[0])  # one env (the common case): the same checks on a float
        if math.isfinite(v):
            r = round(v)
            if abs(v - r) <= 1e-6 and r >= 0 and (t is None or r <= t - 1):
                return np.array([r], dtype=np.int64)
    raw = np.asarray(value, dtype=np.float64).reshape(-1)
    if raw.shape != (n,):
        raise ValueError(f"observation step must have one entry per env ({n}), got shape {raw.shape}")
    rounded = np.round(raw)
    hi = np.inf if t is None else t - 1
    bad = ~np.isfinite(raw) | (np.abs(raw - rounded) > 1e-6) | (rounded < 0) | (rounded > hi)
    if bad.any():
        span = "a non-negative integer" if t is None else f"an integer in [0, {t - 1}]"
        raise ValueError(f"observation step must be {span}, got {raw[bad][0]:g}")
    return rounded.astype(np.int64)


def episode_starts(
    step: npt.NDArray[np.int64] | None, episode_start: npt.ArrayLike | None, n: int
) -> BoolArray:
    """Which of ``n`` envs start an episode: ``step == 0`` or ``episode_start`` (module doc)."""
    start = np.zeros(n, dtype=bool) if step is None else step == 0
    if episode_start is not None:
        start = start | np.asarray(episode_start, dtype=bool).reshape(n)
    return start


def observation_backward(observation: ObsDict, n: int) -> BoolArray | None:
    """Whether each of ``n`` envs streams its window backward (the observation's ``direction``:
    0 forward, 1 backward); None if the observation does not say."""
    if OBS_DIRECTION not in observation:
        return None
    d = np.asarray(observation[OBS_DIRECTION], dtype=np.float64).reshape(n)
    bad = (d != 0.0) & (d != 1.0)
    if bad.any():
        raise ValueError(f"observation direction must be 0 (forward) or 1 (backward), got {d[bad][0]:g}")
    return d > 0.5


def batch_observation(
    observation: ObsDict,
) -> tuple[FloatArray, BoolArray, npt.NDArray[np.int64], bool]:
    """Normalise a single or vectorised observation to batched arrays.

    Returns ``window`` (B, T, 4), ``window_mask`` (B, T), ``step`` (B,) (checked by
    :func:`observation_steps`) and whether the input was a single (unbatched) observation.
    """
    missing = [k for k in (OBS_WINDOW, OBS_WINDOW_MASK) if k not in observation]
    if missing:
        raise ValueError(
            f"observation has no {' / '.join(map(repr, missing))} entry: a windowed agent reads the "
            f"observed window and its mask (KalPose-v0 observations have both); got keys "
            f"{', '.join(map(str, observation)) or 'none'}"
        )
    window = np.asarray(observation[OBS_WINDOW], dtype=np.float64)
    single = window.ndim == 2
    if single:
        window = window[None]
    mask = np.asarray(observation[OBS_WINDOW_MASK]).reshape(window.shape[0], -1) > 0.5
    step = observation_steps(observation, window.shape[0], window.shape[1])
    if step is None:
        raise ValueError(f"the observation has no {OBS_STEP!r} entry (KalPose-v0 observations do)")
    return window, mask, step, single


def check_estimate_input(ds: Any, direction: Any, *, optional_direction: bool = False) -> None:
    """What :meth:`Agent.estimate` is given: a :class:`~kalpose_env.windows.WindowsDataset` and a
    direction (``forward`` / ``backward``; None where the agent has its own default).

    Raises:
        TypeError: ``ds`` is not a windows dataset (``estimate("foo")``), naming ``ds``.
        ValueError: an unknown ``direction``.
    """
    check_instance("ds", ds, WindowsDataset, "WindowsDataset (kalpose_env.windows.build_windows)")
    if direction is None and optional_direction:
        return
    check_name("direction", direction, ("forward", "backward"))


def check_observation(observation: Any, *, arrays: bool = False) -> None:
    """What :meth:`Agent.predict` is given: a KalPose-v0 observation (a dict holding ``window`` or
    ``measurement``), whose entries are real, finite numbers, ``window`` / ``measurement`` with 4
    entries on the last axis. ``arrays=True``: a plain numeric array is accepted too (the RL
    tuners' own observation vectors).

    Raises:
        TypeError: not a dict (``predict(np.zeros(4))``), or an entry that is not numbers, naming
            ``observation`` and the key.
        ValueError: a missing key, a wrong last axis or a NaN / inf entry.
    """
    if not isinstance(observation, Mapping):
        if arrays and not isinstance(observation, str | bytes):
            check_pose_array("observation", observation, ndim=np.ndim(observation))
            return
        raise TypeError(
            "observation must be a KalPose-v0 observation dict (keys measurement, detected, window, "
            f"window_mask, step, direction), got {type(observation).__name__}"
        )
    if OBS_WINDOW not in observation and OBS_MEASUREMENT not in observation:
        raise ValueError(
            f"observation has neither {OBS_WINDOW!r} nor {OBS_MEASUREMENT!r} (keys: "
            f"{', '.join(map(str, observation)) or 'none'}): not a KalPose-v0 observation"
        )
    for key in (OBS_WINDOW, OBS_MEASUREMENT, OBS_WINDOW_MASK, OBS_DETECTED, OBS_STEP, OBS_DIRECTION):
        if key in observation:
            value = observation[key]
            if (  # an env's own float array, finite and of the right shape: nothing to say
                isinstance(value, np.ndarray)
                and value.dtype.kind == "f"
                and (key == OBS_STEP or np.isfinite(value).all())
                and (key not in (OBS_WINDOW, OBS_MEASUREMENT) or (value.ndim > 0 and value.shape[-1] == 4))
            ):
                continue
            # the step's own check (observation_steps) says more than "not finite"
            arr = check_pose_array(
                f"observation[{key!r}]", value, ndim=np.ndim(value), allow_nan=key == OBS_STEP
            )
            if key in (OBS_WINDOW, OBS_MEASUREMENT) and (arr.ndim == 0 or arr.shape[-1] != 4):
                raise ValueError(
                    f"observation[{key!r}] must have 4 entries [x, y, z, yaw] on its last axis, "
                    f"got shape {arr.shape}"
                )


def require_observation_keys(observation: ObsDict, keys: Iterable[str], who: str) -> None:
    """Refuse (``ValueError`` naming them) an observation without ``keys``, those a step-by-step
    agent ``who`` reads (:func:`check_observation` needs only one of ``window`` / ``measurement``)."""
    keys = tuple(keys)
    missing = [key for key in keys if key not in observation]
    if missing:
        raise ValueError(
            f"observation has no {' / '.join(map(repr, missing))} entry: {who}.predict filters one "
            f"measurement per step (KalPose-v0 observations have keys {', '.join(map(repr, keys))}); "
            f"got keys {', '.join(map(str, observation)) or 'none'}"
        )


def _checked_estimate(method: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(method)
    def estimate(self: Agent, ds: Any, direction: Any = None, *args: Any, **kwargs: Any) -> Any:
        check_estimate_input(ds, direction, optional_direction=True)
        if direction is None:
            return method(self, ds, *args, **kwargs)
        return method(self, ds, direction, *args, **kwargs)

    estimate._kalpose_checked = True  # type: ignore[attr-defined]
    return estimate


def _checked_predict(method: Callable[..., Any]) -> Callable[..., Any]:
    @functools.wraps(method)
    def predict(self: Agent, observation: Any, *args: Any, **kwargs: Any) -> Any:
        check_observation(observation, arrays=self.array_observations)
        return method(self, observation, *args, **kwargs)

    predict._kalpose_checked = True  # type: ignore[attr-defined]
    return predict


class Agent:
    """Base class: subclasses implement :meth:`estimate_arrays` (and may override predict).

    Every :meth:`estimate` and :meth:`predict` — this class's and any subclass's override — checks
    its input first (:func:`check_estimate_input`, :func:`check_observation`): ``estimate("foo")``
    or ``predict(np.zeros(4))`` raise a ``TypeError`` that names the argument instead of failing
    inside numpy or torch.
    """

    #: Whether :meth:`predict` also takes a plain numeric array (the RL tuners' observation vector).
    array_observations: bool = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        for name, wrap in (("estimate", _checked_estimate), ("predict", _checked_predict)):
            method = cls.__dict__.get(name)
            if method is not None and not getattr(method, "_kalpose_checked", False):
                setattr(cls, name, wrap(method))

    name: str = "agent"
    #: The frame the agent filters in: ``"camera"``, or ``"world"`` (:mod:`agents.frame`).
    frame: str = "camera"
    #: Training seed of the loaded weights, and every shipped training seed of this agent (empty:
    #: nothing shipped per seed, e.g. a model-based filter or weights from a run directory).
    #: ``kalpose compare`` reports agents with shipped seeds as mean ± std over them.
    train_seed: int = 0
    train_seeds: Sequence[int] = ()
    #: Whether the agent can smooth a detector's result files: False for those that need a
    #: simulated scenario's hidden truth (the oracle's detector states, the true-model filters).
    smooths_files: bool = True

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
        check_estimate_input(ds, direction)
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
        check_observation(observation, arrays=self.array_observations)
        window, mask, step, single = batch_observation(observation)
        est = self.estimate_arrays(np.where(mask[..., None], window, 0.0), mask)
        action = est[np.arange(len(step)), step]
        out = action.astype(np.float32)
        return (out[0] if single else out), state


AgentFactory = Callable[..., Agent]
_REGISTRY: dict[str, AgentFactory] = {}
_KEYWORDS: dict[str, tuple[str, ...]] = {}
#: Keywords every agent accepts and uses only if it needs them: callers such as ``kalpose compare``
#: and ``kalpose smooth`` hand the same ones to every agent. ``train_seed`` and where trained
#: artefacts live (``checkpoint``: EDLKF / COB weights, ``params_path``: KF noise fits,
#: ``model_dir``: RL models) matter to the agents that load them.
COMMON_KEYWORDS: Final[tuple[str, ...]] = (
    "scenario",
    "train",
    "model",
    "seed",
    "train_seed",
    "checkpoint",
    "params_path",
    "model_dir",
)


#: Modules that register agents when imported but are imported only when first needed (they pull in
#: torch, SB3 or torchrl): :func:`make_agent` of a name not registered yet, :func:`agent_names` and
#: :func:`agent_keywords` import them all first. The torch-free agents (raw, the Kalman filters and
#: smoothers, the robust ones) register eagerly, so a model-based ``kalpose smooth`` never loads torch.
_LAZY_MODULES: list[str] = []


def register_lazy_module(module: str) -> None:
    """Import ``module`` (which registers agents) only when an agent not registered yet is asked for."""
    if module not in _LAZY_MODULES:
        _LAZY_MODULES.append(module)


def load_lazy_agents() -> None:
    """Import every module given to :func:`register_lazy_module` (each registers its agents)."""
    import importlib

    while _LAZY_MODULES:
        importlib.import_module(_LAZY_MODULES[0])
        _LAZY_MODULES.pop(0)


def register_agent(name: str, factory: AgentFactory, keywords: Iterable[str] = ()) -> None:
    """Register ``factory(**kwargs) -> Agent`` under ``name`` (re-registering replaces it).

    ``keywords``: the agent's own keyword arguments besides :data:`COMMON_KEYWORDS`;
    :func:`make_agent` refuses any other (a typo such as ``chekpoint=`` must not load the
    shipped weights silently).
    """
    _REGISTRY[name] = factory
    _KEYWORDS[name] = tuple(keywords)


def agent_keywords(name: str) -> tuple[str, ...]:
    """Every keyword argument :func:`make_agent` accepts for agent ``name``."""
    if name not in _REGISTRY:
        load_lazy_agents()
    return (*COMMON_KEYWORDS, *_KEYWORDS.get(name, ()))


def agent_names() -> list[str]:
    """Registered agent names, sorted."""
    load_lazy_agents()
    return sorted(_REGISTRY)


def make_agent(name: str, frame: str | None = None, **kwargs: Any) -> Agent:
    """Make an agent by name. Unknown names raise ValueError listing the valid ones.

    ``frame``: ``"camera"`` or ``"world"`` (filter with the ego motion removed, score in the
    camera frame: :mod:`agents.frame`, which installs itself here with :func:`set_frame_hook`
    when :mod:`agents` is imported); None: the agent's default
    (:data:`agents.frame.DEFAULT_FRAMES`).

    Common keyword arguments (each agent takes what it needs and ignores the rest):
    ``scenario`` (e.g. ``"synthetic-mono"``), ``train`` (a training WindowsDataset for agents
    that fit something), ``model`` (the linear-gaussian source's true model), ``seed``,
    ``train_seed``, ``checkpoint``, ``params_path``, ``model_dir`` (:data:`COMMON_KEYWORDS`);
    besides them an agent takes only its own (:func:`agent_keywords`): any other keyword raises
    TypeError naming it.
    """
    if not isinstance(name, str):  # (a list is not even hashable: no registry lookup)
        raise TypeError(
            f"unknown agent {name!r}: name must be a string, got {type(name).__name__}; "
            f"valid agents: {', '.join(agent_names())}"
        )
    if name not in _REGISTRY:
        load_lazy_agents()
    if name not in _REGISTRY:
        raise ValueError(f"unknown agent {name!r}; valid agents: {', '.join(agent_names())}")
    allowed = agent_keywords(name)
    for key in kwargs:
        if key not in allowed:
            raise TypeError(
                f"make_agent({name!r}) got an unexpected keyword argument {key!r}; "
                f"{name} takes: {', '.join(allowed)}"
            )
    if frame is not None:
        check_name("frame", frame, ("camera", "world"))
        check_frame(frame)
    check_agent_keywords(kwargs)
    refuse_locked(kwargs.get("train"), f"make_agent({name!r}, train=...)")  # the locked test split
    agent = _REGISTRY[name](**kwargs)
    agent.name = name
    if _FRAME_HOOK:
        return _FRAME_HOOK[0](agent, frame)
    if frame == "world":
        raise ValueError("a world-frame agent needs agents.frame: import agents (not agents.base alone)")
    return agent


#: ``hook(agent, frame) -> agent`` (``frame`` None: the agent's default) installed by
#: :mod:`agents.frame`, which imports the agent classes and so cannot be imported from here.
_FRAME_HOOK: list[Callable[[Agent, str | None], Agent]] = []


def set_frame_hook(hook: Callable[[Agent, str | None], Agent]) -> None:
    """Install the frame wrapper :func:`make_agent` applies (replacing any earlier one)."""
    _FRAME_HOOK[:] = [hook]
