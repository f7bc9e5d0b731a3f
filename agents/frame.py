"""Filtering in the world frame: any agent, with the ego motion removed, scored in the camera frame.

A car seen from a turning car follows a curve in the camera frame even when it stands still, and a
motion model (constant velocity, or the EDLKF's learned one) has to absorb the ego turn as object
motion. :class:`WorldFrameAgent` runs an agent in a world frame instead, window by window::

    T_ref_cam[k] = T_world_cam[0]⁻¹ T_world_cam[k]      the camera frame of the stream's first frame
    r^w_k = T_ref_cam[k] ⊙ r_k                          measurements into it (:mod:`kalpose_env.ego`)
    x̂^w   = inner agent on r^w                          filtered there
    x̂_k   = T_ref_cam[k]⁻¹ ⊙ x̂^w_k                     and moved back, frame by frame

(``⊙`` moves a pose ``[x, y, z, yaw]``: the position by the affine pose, the yaw by the world yaw of
the heading). Anchoring on the first frame of the stream keeps the numbers in the range the agents
were tuned on; with no ego motion (``T_world_cam`` all identity) every agent gives exactly its
camera-frame output (a tuned filter: that of its world-fitted noise). The scores stay in the camera
frame (the paper's metrics).

What each kind of agent does inside (one dispatch, :meth:`WorldFrameAgent.estimate_world`):

* Kalman filters and RTS smoothers (:class:`~agents.kalman.agent.KalmanAgent`) also move their
  measurement noise: R is a property of the camera (its depth error grows along the camera's z),
  so it is evaluated at the prediction's camera depth and turned into the world
  (:func:`~agents.kalman.estimate.estimate_poses_world`). A tuned filter whose noise was also
  fitted in the world frame (a stored ``SCENARIO@world`` fit) runs with that noise there.
* An agent with its own world-frame model (``estimate_world_frame(meas, detected, T_world_cam)``:
  the robust smoothers, :mod:`agents.kalman.robust_agent`) runs it; one that needs the windows
  dataset itself (``estimate_world_dataset(ds, direction)``: ``rts-oracle``, which reads the
  simulated detector's hidden states) gets it in :meth:`WorldFrameAgent.estimate`.
* DeepKalPose (:class:`~agents.deepkalpose.agent.DeepKalPoseAgent`): each branch runs in the world
  frame of its own stream (forward: the first frame, backward: the last), as it would stepping the
  env, and the COB chooses between the camera-frame results on the camera-frame measurements
  (its rule is "the branch that starts nearer to the camera").
* Every other agent (raw, the EDLKF branches, the RL tuners, …) simply sees the moved
  measurements. The RL tuners' filters evaluate their depth-dependent noise at the world-frame
  depth, an approximation (they were trained in the camera frame).

A window without any detection gets the inner agent's camera-frame output (nothing to move).

Step by step (``predict``) the agent needs the ego poses in the observation: make the env with
``ego_pose=True`` (keys ``T_world_cam`` and ``window_T_world_cam``); without them it steps the
inner agent in the camera frame (with a warning), as :meth:`WorldFrameAgent.estimate_arrays` treats
a call without poses. It runs the batched world-frame
estimate over the part of the window the observation shows and returns the current step's
estimate (exact, O(T) per step); a DeepKalPose agent runs the branch of the episode's stream
direction (as :class:`~kalpose_env.env.BidirectionalEpisodes` alternates them).

Its trace (``agent.trace(ds)``, :func:`world_trace`; ``kalpose debug --frame world``) is taken in
the world frame too: measurement, the filter's internals (:mod:`agents.traces` for a Kalman filter),
posterior and ground truth there, labelled ``coordinates == "world"``.

Which frame each agent uses by default is :data:`DEFAULT_FRAMES` (measured, see the README);
``make_agent(name, frame="world" | "camera")`` overrides it.
"""

from __future__ import annotations

import sys
import warnings
from typing import TYPE_CHECKING, Any, Final, TypeGuard

import numpy as np
import numpy.typing as npt

from agents.base import (
    OBS_DIRECTION,
    OBS_WINDOW_EGO,
    Agent,
    BoolArray,
    Direction,
    FloatArray,
    ObsDict,
    batch_observation,
    observation_backward,
    set_frame_hook,
)
from agents.inputs import check_windows
from agents.kalman.agent import KalmanAgent
from agents.kalman.estimate import estimate_poses_world
from agents.traces import Trace, kalman_internals
from kalpose_env.ego import (
    FRAMES,
    check_frame,
    poses_to_camera,
    poses_to_world,
    relative_to_first,
)
from kalpose_env.windows import WindowsDataset

if TYPE_CHECKING:
    from agents.deepkalpose.agent import DeepKalPoseAgent

#: The default frame of each agent that does not use the camera frame (the others: ``"camera"``),
#: chosen by measurement (``kalpose compare --scenario S --agents … [--frame world]`` on the subval
#: windows of kitti-mono and synthetic-mono; the table is in the README): the constant-velocity
#: filters and smoothers gain in the world frame on both scenarios (the tuned ones with their noise
#: fitted there, ``SCENARIO@world`` in ``agents/params/kf_tuned.json``), while the constant-
#: acceleration KF, the learned agents (trained in the camera frame) and the RL tuners do not.
DEFAULT_FRAMES: Final[dict[str, str]] = {
    "kf-cv": "world",
    "rts-cv": "world",
    "kf-cv-tuned": "world",
    "rts-cv-tuned": "world",
    "kf-robust-tuned": "world",
    "rts-robust-tuned": "world",
    "rts-oracle": "world",
    "hybrid-rts": "world",
    "hybrid-rts-rl-iou3d": "world",  # the same network and base (agents.hybrid.rl), RL-tuned weights
    "hybrid-rts-rl-acc": "world",
    "hybrid-rts-noise": "world",
}


def _is_deepkalpose(agent: Agent) -> TypeGuard[DeepKalPoseAgent]:
    """Whether ``agent`` is a :class:`~agents.deepkalpose.agent.DeepKalPoseAgent`, without importing
    torch: an agent of that class exists only once its module is imported."""
    mod = sys.modules.get("agents.deepkalpose.agent")
    return mod is not None and isinstance(agent, mod.DeepKalPoseAgent)


def _edlkf_branch(agent: Agent) -> Direction | None:
    """The branch of an :class:`~agents.deepkalpose.agent.EDLKFAgent` (None for any other agent),
    checked the same torch-free way."""
    mod = sys.modules.get("agents.deepkalpose.agent")
    if mod is not None and isinstance(agent, mod.EDLKFAgent):
        return agent.branch  # type: ignore[no-any-return]
    return None


def default_frame(name: str) -> str:
    """The frame agent ``name`` runs in unless told otherwise (:data:`DEFAULT_FRAMES`)."""
    return DEFAULT_FRAMES.get(name, "camera")


def _check_poses_shape(T_world_cam: npt.ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (*shape, 4, 4):
        raise ValueError(f"T_world_cam must have shape {(*shape, 4, 4)} (N, T, 4, 4), got {T.shape}")
    return T


def _moved_run(agent: Agent, z: FloatArray, valid: BoolArray, T_world_cam: FloatArray) -> FloatArray:
    """Any agent on measurements moved into the world frame of each stream's first frame."""
    T_ref = relative_to_first(T_world_cam)
    zw = np.where(valid[..., None], poses_to_world(z, T_ref), 0.0)
    return poses_to_camera(agent.estimate_arrays(zw, valid), T_ref)


def world_estimate(
    agent: Agent, meas: npt.ArrayLike, detected: npt.ArrayLike, T_world_cam: npt.ArrayLike
) -> FloatArray:
    """Camera-frame estimates (N, T, 4) of ``agent`` filtering in the world frame (module docstring):
    ``meas`` (N, T, 4) and ``detected`` (N, T) camera-frame, ``T_world_cam`` (N, T, 4, 4), all in the
    stream order the agent runs in."""
    if isinstance(agent, WorldFrameAgent):
        agent = agent.inner
    z, valid = check_windows(meas, detected)
    T = _check_poses_shape(T_world_cam, z.shape[:2])
    if isinstance(agent, KalmanAgent):
        spec = agent.world_spec if agent.world_spec is not None else agent.spec
        return estimate_poses_world(spec, z, valid, T, smoother=agent.smoother)
    own = getattr(agent, "estimate_world_frame", None)
    if own is not None:  # an agent with its own world-frame model (the robust smoothers)
        return np.asarray(own(z, valid, T), dtype=np.float64)
    if _is_deepkalpose(agent):
        fwd_agent, bwd_agent, cob = agent.debug_branches()
        fwd = world_estimate(fwd_agent, z, valid, T)
        bwd = world_estimate(bwd_agent, z[:, ::-1], valid[:, ::-1], T[:, ::-1])[:, ::-1]
        combined, _ = cob(fwd, np.ascontiguousarray(bwd), z, valid)
        return np.asarray(combined, dtype=np.float64)
    out = _moved_run(agent, z, valid, T)
    none = ~valid.any(axis=1)
    if none.any():  # nothing seen: nothing to move
        out[none] = agent.estimate_arrays(z[none], valid[none])
    return out


class WorldFrameAgent(Agent):
    """``inner`` run in the world frame (module docstring); the same interface as every agent.

    ``estimate(ds)`` reads the windows' ``T_world_cam``; :meth:`estimate_world` takes them
    explicitly; ``estimate_arrays(meas, detected)`` has no ego poses and is the inner agent's
    camera-frame output (as is ``predict`` on an observation without them). With identity poses
    the world-frame run equals the camera-frame run of the same noise exactly.
    """

    frame = "world"
    inner: Agent

    def __init__(self, inner: Agent) -> None:
        if isinstance(inner, WorldFrameAgent):
            inner = inner.inner
        self.inner = inner
        self.name = inner.name
        self.train_seed = inner.train_seed
        self.train_seeds = inner.train_seeds
        self.smooths_files = inner.smooths_files  # (the Agent class default would hide the inner one)

    def training_cost(self) -> dict[str, Any] | None:
        """The inner agent's, or the world-frame noise fit's for a tuned filter fitted there."""
        inner = self.inner
        if isinstance(inner, KalmanAgent) and inner.world_spec is not None:
            return inner.world_fit_cost
        return inner.training_cost()

    @property
    def default_direction(self) -> Direction:
        """The stream direction :meth:`estimate` uses by default (a backward EDLKF: backward)."""
        return _edlkf_branch(self.inner) or "forward"

    def __getattr__(self, name: str) -> Any:
        """Attributes the wrapper does not define are the inner agent's (its camera-frame parts:
        ``spec``, ``filter``, ``cob``, …)."""
        if name == "inner":  # not set yet (e.g. while unpickling)
            raise AttributeError(name)
        return getattr(self.inner, name)

    def estimate_world(self, meas: FloatArray, detected: BoolArray, T_world_cam: FloatArray) -> FloatArray:
        """Camera-frame estimates (N, T, 4), filtered in the world frame given the ego poses."""
        return world_estimate(self.inner, meas, detected, T_world_cam)

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        """No ego poses: the inner (camera-frame) agent's estimates, as :meth:`predict` steps
        without them."""
        return self.inner.estimate_arrays(meas, detected)

    def trace_arrays(self, meas: FloatArray, detected: BoolArray) -> dict[str, npt.NDArray[Any]]:
        """No ego poses: the inner agent's camera-frame trace (its filter internals included)."""
        return self.inner.trace_arrays(meas, detected)

    def estimate(self, ds: WindowsDataset, direction: Direction | None = None) -> FloatArray:
        """Batched world-frame estimates over a windows dataset (its ``T_world_cam``), in forward
        time; ``direction`` as :meth:`Agent.estimate` (default: the inner agent's)."""
        d = direction or self.default_direction
        own = getattr(self.inner, "estimate_world_dataset", None)
        if own is not None:  # needs the dataset itself (rts-oracle: the detector's hidden states)
            return np.asarray(own(ds, d), dtype=np.float64)
        if d == "forward":
            return self.estimate_world(np.asarray(ds.meas), np.asarray(ds.detected), ds.T_world_cam)
        if d == "backward":
            rev = self.estimate_world(
                np.ascontiguousarray(ds.meas[:, ::-1]),
                np.ascontiguousarray(ds.detected[:, ::-1]),
                np.ascontiguousarray(ds.T_world_cam[:, ::-1]),
            )
            return np.ascontiguousarray(rev[:, ::-1])
        raise ValueError(f"unknown direction {d!r}; valid: forward, backward")

    def trace(self, ds: WindowsDataset, direction: Direction = "forward") -> dict[str, npt.NDArray[Any]]:
        """:meth:`Agent.trace` in the world frame (:func:`world_trace`): measurement,
        prior, innovation, gain, covariance, posterior and ground truth in the world frame of each
        stream (``coordinates == "world"``), ``posterior_camera`` the camera-frame estimate. A
        dataset without ego motion (every pose the identity) is the camera frame: the full trace of
        the agent run there."""
        if np.array_equal(ds.T_world_cam, np.broadcast_to(np.eye(4), ds.T_world_cam.shape)):
            inner = self.inner
            if isinstance(inner, KalmanAgent) and inner.world_spec is not None:
                inner = KalmanAgent(inner.world_spec, smoother=inner.smoother)
            return inner.trace(ds, direction)
        return world_trace(self, ds, direction)

    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: npt.NDArray[np.bool_] | None = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], Any]:
        """One step on a KalPose-v0 observation with ego poses (``ego_pose=True``): the batched
        world-frame estimate over the visible window, at the current step (``state`` is passed
        through). A DeepKalPose agent runs the branch of the observation's ``direction``.

        Without the ego poses in the observation the camera counts as still (as in
        :meth:`estimate_arrays`): the inner agent steps in the camera frame (a warning says so)."""
        if OBS_WINDOW_EGO not in observation:
            warnings.warn(
                f"{self.name}: the observation has no ego poses ({OBS_WINDOW_EGO!r}; make the env with "
                "ego_pose=True): stepping in the camera frame",
                stacklevel=2,
            )
            return self.inner.predict(observation, state, episode_start, deterministic)
        window, mask, step, single = batch_observation(observation)
        b, t = mask.shape
        poses = np.asarray(observation[OBS_WINDOW_EGO], dtype=np.float64).reshape(b, t, 4, 4)
        meas = np.where(mask[..., None], window, 0.0)
        rows = np.arange(b)
        k = np.clip(step, 0, t - 1)
        if _is_deepkalpose(self.inner):
            backward = observation_backward(observation, b)
            if backward is None:
                raise ValueError(
                    f"DeepKalPose needs the stream direction: the observation has no {OBS_DIRECTION!r} entry"
                )
            fwd_agent, bwd_agent, _ = self.inner.debug_branches()
            est = np.zeros((b, t, 4))
            for flag, branch_agent in ((False, fwd_agent), (True, bwd_agent)):
                sel = backward == flag
                if sel.any():
                    est[sel] = world_estimate(branch_agent, meas[sel], mask[sel], poses[sel])
        else:
            est = self.estimate_world(meas, mask, poses)
        out = est[rows, k].astype(np.float32)
        return (out[0] if single else out), state


def world_trace_arrays(agent: Agent, meas: Any, detected: Any, T_world_cam: Any) -> Trace:
    """The trace of ``agent`` (a world-frame agent or the agent it wraps) filtering in the world
    frame, in stream order: ``measurement``, ``detected``, ``posterior`` and the filter's internals
    in the world frame, ``posterior_camera`` (the camera-frame estimate: what ``agent.estimate``
    gives), ``T_ref_cam`` (N, T, 4, 4) and ``coordinates`` = ``"world"``.

    The filter internals live in the world frame too, and are returned there: for a Kalman filter
    or RTS smoother (the default ``kalpose debug`` agent, ``kf-cv-tuned``, is one) those of
    :func:`agents.traces.kalman_internals` with the noise it runs with there (the world fit
    ``SCENARIO@world`` when it has one) and R moved into the world by the camera's rotation; the
    posterior is the estimate in the world frame, ``posterior_camera`` the same moved back. An
    agent that is not a Kalman filter shows what its own ``trace_arrays`` gives on the moved
    measurements (an EDLKF: its learned prior and gain there); one with its own world-frame model
    (the robust smoothers) shows its posterior only. The measurement is moved into the same frame,
    so every column of one table is in one frame."""
    inner = agent.inner if isinstance(agent, WorldFrameAgent) else agent
    z, valid = check_windows(meas, detected)
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (*z.shape[:2], 4, 4):
        raise ValueError(f"T_world_cam must have shape {(*z.shape[:2], 4, 4)}, got {T.shape}")
    T_ref = relative_to_first(T)
    zw = np.where(valid[..., None], poses_to_world(z, T_ref), 0.0)
    post_cam = world_estimate(inner, z, valid, T)
    tr: Trace = {}
    if isinstance(inner, KalmanAgent):
        spec = inner.world_spec if inner.world_spec is not None else inner.spec
        tr.update(kalman_internals(spec, zw, valid, smoother=inner.smoother, T_filter_cam=T_ref))
    elif getattr(inner, "estimate_world_frame", None) is None and not callable(
        getattr(inner, "debug_branches", None)
    ):  # an agent that simply sees the moved measurements: its own internals there
        own = inner.trace_arrays(zw, valid)
        tr.update({k: v for k, v in own.items() if k not in ("measurement", "detected", "posterior")})
    tr.update(
        {
            "measurement": np.where(valid[..., None], zw, np.nan),
            "detected": valid,
            "posterior": poses_to_world(post_cam, T_ref),
            "posterior_camera": post_cam,
            "T_ref_cam": T_ref,
            "coordinates": np.array("world"),
        }
    )
    return tr


def world_trace(agent: Agent, ds: WindowsDataset, direction: Direction = "forward") -> Trace:
    """:func:`world_trace_arrays` on a dataset's windows (their ``T_world_cam``), in the stream
    order of ``direction`` (step 0 of ``backward`` is the last frame, and the world is the camera
    frame of that frame), plus ``gt`` (in the world frame, as every pose column), ``error``
    (camera-frame posterior − camera-frame gt, yaw wrapped) and ``frame`` (T,) (forward-time index
    of each step). The error is the camera-frame one (what the metrics score); its translation
    norm and yaw are the same in either frame (a rigid move)."""
    from kalpose_env.metrics import pose_errors

    if direction not in ("forward", "backward"):
        raise ValueError(f"unknown direction {direction!r}; valid: forward, backward")
    order = np.arange(ds.window) if direction == "forward" else np.arange(ds.window)[::-1]
    tr = world_trace_arrays(
        agent,
        np.ascontiguousarray(ds.meas[:, order]),
        np.ascontiguousarray(ds.detected[:, order]),
        np.ascontiguousarray(ds.T_world_cam[:, order]),
    )
    inner: Any = getattr(agent, "inner", agent)
    by_dataset = getattr(inner, "estimate_world_dataset", None)
    if by_dataset is not None:  # needs the dataset (rts-oracle)
        post = np.asarray(by_dataset(ds, direction), dtype=np.float64)[:, order]
        tr["posterior_camera"] = post
        tr["posterior"] = poses_to_world(post, tr["T_ref_cam"])
    gt = np.asarray(ds.gt[:, order], dtype=np.float64)
    tr["gt"] = poses_to_world(gt, tr["T_ref_cam"])
    tr["gt_camera"] = gt
    tr["error"] = pose_errors(tr["posterior_camera"], gt)
    tr["frame"] = order
    return tr


def in_frame(agent: Agent, frame: str) -> Agent:
    """``agent`` running in ``frame`` (:data:`~kalpose_env.ego.FRAMES`): wrapped for ``"world"``,
    unwrapped for ``"camera"``."""
    check_frame(frame)
    if frame == "world":
        return agent if isinstance(agent, WorldFrameAgent) else WorldFrameAgent(agent)
    return agent.inner if isinstance(agent, WorldFrameAgent) else agent


def _make_agent_hook(agent: Agent, frame: str | None) -> Agent:
    return in_frame(agent, frame if frame is not None else default_frame(agent.name))


set_frame_hook(_make_agent_hook)

__all__ = [
    "DEFAULT_FRAMES",
    "FRAMES",
    "WorldFrameAgent",
    "default_frame",
    "in_frame",
    "world_estimate",
    "world_trace",
    "world_trace_arrays",
]
