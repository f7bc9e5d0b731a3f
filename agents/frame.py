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
camera-frame output. The scores stay in the camera frame (the paper's metrics).

What each kind of agent does inside (one dispatch, :meth:`WorldFrameAgent.estimate_world`):

* Kalman filters and RTS smoothers (:class:`~agents.kalman.agent.KalmanAgent`) also move their
  measurement noise: R is a property of the camera (its depth error grows along the camera's z),
  so it is evaluated at the prediction's camera depth and turned into the world
  (:func:`~agents.kalman.estimate.estimate_poses_world`).
* DeepKalPose (:class:`~agents.deepkalpose.agent.DeepKalPoseAgent`): each branch runs in the world
  frame of its own stream (forward: the first frame, backward: the last), as it would stepping the
  env, and the COB chooses between the camera-frame results on the camera-frame measurements
  (its rule is "the branch that starts nearer to the camera").
* Every other agent (raw, the EDLKF branches, the RL tuners, …) simply sees the moved
  measurements. The RL tuners' filters evaluate their depth-dependent noise at the world-frame
  depth, an approximation (they were trained in the camera frame).

A window without any detection gets the inner agent's camera-frame output (nothing to move).

Step by step (``predict``) the agent needs the ego poses in the observation: make the env with
``ego_pose=True`` (keys ``T_world_cam`` and ``window_T_world_cam``). It runs the batched world-frame
estimate over the part of the window the observation shows and returns the current step's
estimate (exact, O(T) per step); a DeepKalPose agent runs the branch of the episode's stream
direction (as :class:`~kalpose_env.env.BidirectionalEpisodes` alternates them).

Which frame each agent uses by default is :data:`DEFAULT_FRAMES` (measured, see the README);
``make_agent(name, frame="world" | "camera")`` overrides it.
"""

from __future__ import annotations

from typing import Any, Final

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
)
from agents.deepkalpose.agent import DeepKalPoseAgent, EDLKFAgent
from agents.inputs import check_windows
from agents.kalman.agent import KalmanAgent
from agents.kalman.estimate import estimate_poses_world
from kalpose_env.ego import (
    FRAMES,
    check_frame,
    identity_poses,
    poses_to_camera,
    poses_to_world,
    relative_to_first,
)
from kalpose_env.windows import WindowsDataset

#: The default frame of each agent that does not use the camera frame (the others: ``"camera"``).
DEFAULT_FRAMES: Final[dict[str, str]] = {}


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
        return estimate_poses_world(agent.spec, z, valid, T, smoother=agent.smoother)
    if isinstance(agent, DeepKalPoseAgent):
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

    ``estimate(ds)`` reads the windows' ``T_world_cam``; ``estimate_arrays(meas, detected)`` has no
    ego poses and treats the camera as still (the identity: exactly the inner agent's output);
    :meth:`estimate_world` takes them explicitly.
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

    def training_cost(self) -> dict[str, Any] | None:
        return self.inner.training_cost()

    @property
    def default_direction(self) -> Direction:
        """The stream direction :meth:`estimate` uses by default (a backward EDLKF: backward)."""
        return self.inner.branch if isinstance(self.inner, EDLKFAgent) else "forward"

    def estimate_world(self, meas: FloatArray, detected: BoolArray, T_world_cam: FloatArray) -> FloatArray:
        """Camera-frame estimates (N, T, 4), filtered in the world frame given the ego poses."""
        return world_estimate(self.inner, meas, detected, T_world_cam)

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        n, t = np.shape(detected)[:2]
        return self.estimate_world(meas, detected, identity_poses(n, t))

    def estimate(self, ds: WindowsDataset, direction: Direction | None = None) -> FloatArray:
        """Batched world-frame estimates over a windows dataset (its ``T_world_cam``), in forward
        time; ``direction`` as :meth:`Agent.estimate` (default: the inner agent's)."""
        d = direction or self.default_direction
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
        """:meth:`Agent.trace` with the world-frame estimate as ``posterior`` (no filter internals:
        those of the inner agent live in the world frame)."""
        from kalpose_env.metrics import pose_errors

        est = self.estimate(ds, direction)
        order = np.arange(ds.window) if direction == "forward" else np.arange(ds.window)[::-1]
        gt = np.asarray(ds.gt[:, order])
        post = est[:, order]
        return {
            "measurement": np.asarray(ds.meas[:, order], dtype=np.float64),
            "detected": np.asarray(ds.detected[:, order], dtype=bool),
            "posterior": post,
            "gt": gt,
            "error": pose_errors(post, gt),
            "frame": order,
        }

    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: npt.NDArray[np.bool_] | None = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], Any]:
        """One step on a KalPose-v0 observation with ego poses (``ego_pose=True``): the batched
        world-frame estimate over the visible window, at the current step (``state`` is passed
        through). A DeepKalPose agent runs the branch of the observation's ``direction``."""
        if OBS_WINDOW_EGO not in observation:
            raise ValueError(
                f"a world-frame agent needs the ego poses in the observation ({OBS_WINDOW_EGO!r}): "
                "make the env with ego_pose=True"
            )
        window, mask, step, single = batch_observation(observation)
        b, t = mask.shape
        poses = np.asarray(observation[OBS_WINDOW_EGO], dtype=np.float64).reshape(b, t, 4, 4)
        meas = np.where(mask[..., None], window, 0.0)
        rows = np.arange(b)
        k = np.clip(step, 0, t - 1)
        if isinstance(self.inner, DeepKalPoseAgent):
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


def in_frame(agent: Agent, frame: str) -> Agent:
    """``agent`` running in ``frame`` (:data:`~kalpose_env.ego.FRAMES`): wrapped for ``"world"``,
    unwrapped for ``"camera"``."""
    check_frame(frame)
    if frame == "world":
        return agent if isinstance(agent, WorldFrameAgent) else WorldFrameAgent(agent)
    return agent.inner if isinstance(agent, WorldFrameAgent) else agent


__all__ = ["DEFAULT_FRAMES", "FRAMES", "WorldFrameAgent", "default_frame", "in_frame", "world_estimate"]
