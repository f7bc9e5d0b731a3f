"""The agents that run EDLKF networks: one branch (:class:`EDLKFAgent`) or DeepKalPose's
forward + backward pair with a COB (:class:`DeepKalPoseAgent`), batched and step by step.

Both are SB3-style recurrent policies on KalPose-v0 (``predict`` with the EDLKF
:class:`~agents.edlkf.network.Carry` as numpy arrays in ``state``) and give the same numbers as
their batched ``estimate_arrays``. Which weights they load is :mod:`agents.deepkalpose.factories`.

Stepping reads the stream direction from the observation (KalPose-v0's ``direction``: 0 forward,
1 backward), the only place SB3's ``evaluate_policy`` lets a policy see it:

* a one-branch agent (``edlkf-forward``, ``edlkf-backward``, …) refuses an episode streamed in the
  other direction (ValueError) instead of running its network on the reversed stream;
* DeepKalPose runs, per episode, the branch of that episode's direction: the forward network on
  forward episodes, the backward network on backward ones. On a one-direction env that is one
  branch only (its return is that branch's, no COB); the COB needs both episodes of a window,
  which :class:`kalpose_env.env.BidirectionalEpisodes` runs and combines (``info["combined"]``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from agents.base import (
    OBS_DIRECTION,
    Agent,
    BoolArray,
    Direction,
    FloatArray,
    ObsDict,
    batch_observation,
    observation_backward,
)
from agents.deepkalpose.cob import LearnedCOB
from agents.deepkalpose.shipped import training_cost
from agents.edlkf.network import EDLKF, Carry, run_batched
from agents.inputs import check_windows
from kalpose_env.cob import CobFn, empirical_cob

State = tuple[npt.NDArray[Any], ...]


def _obs_tensors(observation: ObsDict) -> tuple[Tensor, Tensor, Tensor, bool]:
    window, mask, step, single = batch_observation(observation)
    window, mask = check_windows(window, mask)
    w = torch.as_tensor(window, dtype=torch.float32)
    return w, torch.as_tensor(mask), torch.as_tensor(step), single


def _backward_rows(observation: ObsDict, b: int, who: str) -> npt.NDArray[np.bool_]:
    backward = observation_backward(observation, b)
    if backward is None:
        raise ValueError(
            f"{who} needs the stream direction: the observation has no {OBS_DIRECTION!r} entry "
            "(KalPose-v0 observations carry it: 0 forward, 1 backward)"
        )
    return backward


def _reset_rows(step: Tensor, episode_start: npt.NDArray[np.bool_] | None) -> Tensor:
    reset = step == 0
    if episode_start is not None:
        reset = reset | torch.as_tensor(np.asarray(episode_start, dtype=bool).reshape(-1))
    return reset


def _carry_from_state(state: Any, b: int) -> Carry | None:
    if state is None:
        return None
    parts = [torch.as_tensor(np.asarray(a)) for a in state]
    if len(parts) != len(Carry._fields) or parts[0].shape[0] != b:
        return None
    return Carry(*parts)


def _state_from_carry(carry: Carry) -> State:
    return tuple(t.detach().numpy().copy() for t in carry)


class LoggedTraining(Agent):
    """An agent whose networks were trained with logs beside their checkpoints."""

    #: Checkpoint stems of the networks this agent runs (set by the factories).
    cost_paths: Sequence[Path] = ()

    def training_cost(self) -> dict[str, Any] | None:
        return training_cost(self.cost_paths) if self.cost_paths else None


class EDLKFAgent(LoggedTraining):
    """One EDLKF as an agent: batched over windows and a recurrent one-step policy.

    ``estimate_arrays`` runs the network on the windows *in the order given* (stream order), as
    ``predict`` does on the env's stream. ``branch="backward"`` only changes the default direction
    of :meth:`estimate` (reversed windows, output flipped back), so ``kalpose compare`` scores the
    backward branch the way it is meant to run.
    """

    def __init__(self, model: EDLKF, branch: Direction = "forward", source: str = "") -> None:
        self.model = model.eval()
        self.branch: Direction = branch
        self.source = source

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        return run_batched(self.model, meas, detected)

    def estimate(self, ds: Any, direction: Direction | None = None) -> FloatArray:
        return super().estimate(ds, direction or self.branch)

    @torch.no_grad()
    def trace_arrays(self, meas: FloatArray, detected: BoolArray) -> dict[str, npt.NDArray[Any]]:
        """Base trace plus the EDLKF's ``prior`` (FSP output), ``innovation`` and gain ``K``."""
        m, det = check_windows(meas, detected)
        tr = self.model.forward_trace(torch.as_tensor(m, dtype=torch.float32), torch.as_tensor(det))
        out: dict[str, npt.NDArray[Any]] = {
            "measurement": m,
            "detected": det,
            **{k: v.double().numpy() for k, v in tr.items()},
        }
        return out

    @torch.no_grad()
    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: npt.NDArray[np.bool_] | None = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], Any]:
        """One EDLKF step per env; ``state`` is the :class:`~agents.edlkf.Carry` as numpy arrays.

        Refuses (ValueError) an observation streamed against this branch's direction; an
        observation without ``direction`` is taken as this branch's.
        """
        w, m, k, single = _obs_tensors(observation)
        backward = observation_backward(observation, w.shape[0])
        if backward is not None and bool((backward != (self.branch == "backward")).any()):
            other = "forward" if self.branch == "backward" else "backward"
            raise ValueError(
                f"{self.name} is the {self.branch} EDLKF branch but the env streams {other} "
                f"episodes: use direction={self.branch!r} (or the {other} branch, or DeepKalPose "
                "with kalpose_env.env.BidirectionalEpisodes for both)"
            )
        carry = _carry_from_state(state, w.shape[0])
        x, carry = self.model.step_window(carry, w, m, k, _reset_rows(k, episode_start))
        out = x.numpy().astype(np.float32)
        return (out[0] if single else out), _state_from_carry(carry)


class DeepKalPoseAgent(LoggedTraining):
    """Forward + backward EDLKF and a COB (``"empirical"`` or a :class:`LearnedCOB`).

    ``estimate_arrays(meas, detected)`` (forward time): forward net on the windows, backward net on
    the reversed windows (flipped back), then the COB. ``predict`` steps each episode with the
    branch of the observation's ``direction`` (module doc): the episodes of
    :class:`~kalpose_env.env.BidirectionalEpisodes` give both branches, whose COB that wrapper
    applies; on a one-direction env it is that single branch.
    """

    def __init__(self, forward: EDLKF, backward: EDLKF, cob: LearnedCOB | None = None) -> None:
        self.forward_model = forward.eval()
        self.backward_model = backward.eval()
        self.cob_model = cob.eval() if cob is not None else None
        self.cob: CobFn = cob.as_cob() if cob is not None else empirical_cob

    def debug_branches(self) -> tuple[Agent, Agent, CobFn]:
        """``(forward agent, backward agent, COB)`` for ``kalpose debug``."""
        return EDLKFAgent(self.forward_model), EDLKFAgent(self.backward_model, "backward"), self.cob

    def branches(self, meas: FloatArray, detected: BoolArray) -> tuple[FloatArray, FloatArray]:
        """``(forward, backward)`` estimates (N, T, 4), both in forward time."""
        m, det = check_windows(meas, detected)
        fwd = run_batched(self.forward_model, m, det)
        bwd = run_batched(self.backward_model, m[:, ::-1], det[:, ::-1])[:, ::-1]
        return fwd, np.ascontiguousarray(bwd)

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        m, det = check_windows(meas, detected)
        fwd, bwd = self.branches(m, det)
        combined, _ = self.cob(fwd, bwd, m, det)
        return np.asarray(combined, dtype=np.float64)

    @torch.no_grad()
    def predict(
        self,
        observation: ObsDict,
        state: Any = None,
        episode_start: npt.NDArray[np.bool_] | None = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], Any]:
        """Step the branch of each env's stream direction; state = (backward (B,), forward
        carry…, backward carry…). An observation without ``direction`` is refused."""
        w, m, k, single = _obs_tensors(observation)
        b = w.shape[0]
        reset = _reset_rows(k, episode_start)
        branch = torch.as_tensor(_backward_rows(observation, b, self.name))
        n = len(Carry._fields)
        if state is None or len(state) != 1 + 2 * n or np.asarray(state[0]).shape[0] != b:
            fc = bc = None
        else:
            fc, bc = _carry_from_state(state[1 : 1 + n], b), _carry_from_state(state[1 + n :], b)
        xf, fc = self.forward_model.step_window(fc, w, m, k, reset)
        xb, bc = self.backward_model.step_window(bc, w, m, k, reset)
        x = torch.where(branch.view(-1, 1), xb, xf)
        out = x.numpy().astype(np.float32)
        new_state = (branch.numpy().copy(), *_state_from_carry(fc), *_state_from_carry(bc))
        return (out[0] if single else out), new_state
