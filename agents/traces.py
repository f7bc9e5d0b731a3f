"""Per-step traces of an agent that filters in the world frame (``kalpose debug --frame world``).

A world-frame agent (:class:`~agents.frame.WorldFrameAgent`) filters each window in the camera
frame of the stream's first frame (the "world" of :mod:`agents.frame`)::

    T_ref_cam[k] = T_world_cam[0]⁻¹ T_world_cam[k]      (stream order: frame 0 of the stream)
    r^w_k = T_ref_cam[k] ⊙ r_k                          the measurement in that frame

so its filter internals live there too. :func:`world_trace_arrays` returns them *in the world
frame*, labelled so (``coordinates == "world"``): for a Kalman filter or RTS smoother (the default
``kalpose debug`` agent, ``kf-cv-tuned``, is one), with the noise it runs with there (the world fit
``SCENARIO@world`` when it has one) and R moved into the world by the camera's rotation
(:class:`~agents.kalman.filter.MeasurementFrame`):

    prior        H x⁻_k                           (x⁻_k = F x_{k-1}, after a heading-flip turn)
    innovation   y_k = r^w_k − H x⁻_k             (yaw wrapped; 0 where nothing was measured)
    gain         H K_k,   K_k = P⁻_k Hᵀ S_k⁻¹,  S_k = H P⁻_k Hᵀ + R^w_k   (0 where no update)
    covariance   H P_k Hᵀ                         (the smoothed P for an RTS smoother)
    posterior    the estimate in the world frame, ``posterior_camera`` the same moved back

An agent that is not a Kalman filter shows what its own ``trace_arrays`` gives on the moved
measurements (an EDLKF: its learned prior and gain there); one with its own world-frame model (the
robust smoothers) shows its posterior only. The measurement and the ground truth are moved into
the same frame, so every column of one table is in one frame. The error is the camera-frame one
(what the metrics score); its translation norm and yaw are the same in either frame (a rigid move).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from agents.base import Agent, BoolArray, Direction, FloatArray
from agents.inputs import check_windows
from agents.kalman.agent import KalmanAgent
from agents.kalman.filter import kf_filter
from agents.kalman.smoother import rts_smooth
from agents.kalman.spec import KFSpec
from kalpose_env.ego import poses_to_world, relative_to_first
from kalpose_env.windows import WindowsDataset

Trace = dict[str, npt.NDArray[Any]]


def kalman_internals(
    spec: KFSpec,
    meas: FloatArray,
    detected: BoolArray,
    *,
    smoother: bool = False,
    T_filter_cam: FloatArray | None = None,
) -> Trace:
    """``prior``, ``innovation``, ``gain``, ``covariance`` and ``flipped`` of the Kalman filter
    ``spec`` over ``meas`` (N, T, 4) (module docstring), in the frame of ``meas``; ``T_filter_cam``:
    the camera's poses in that frame (None: ``meas`` is camera-frame)."""
    r = kf_filter(meas, detected, spec, T_filter_cam=T_filter_cam)
    H = spec.H
    HP = np.einsum("md,ntde->ntme", H, np.nan_to_num(r.P_prior))  # H P⁻
    S_safe = np.where(r.updated[..., None, None], r.S, np.eye(r.S.shape[-1]))
    Kt = np.linalg.solve(S_safe, HP)  # Kᵀ = S⁻¹ H P⁻ (S symmetric)
    gain = np.where(r.updated[..., None, None], np.einsum("md,ntkd->ntmk", H, Kt), 0.0)
    P = rts_smooth(r, spec).P if smoother else r.P
    return {
        "prior": np.einsum("md,ntd->ntm", H, np.nan_to_num(r.x_prior)),
        "innovation": np.asarray(r.y),
        "gain": gain,
        "covariance": np.einsum("md,ntde,ke->ntmk", H, np.nan_to_num(P), H),
        "flipped": np.asarray(r.flipped),
    }


def world_trace_arrays(agent: Agent, meas: Any, detected: Any, T_world_cam: Any) -> Trace:
    """The trace of ``agent`` (a world-frame agent or the agent it wraps) filtering in the world
    frame, in stream order (module docstring): ``measurement``, ``detected``, ``posterior`` and the
    filter's internals in the world frame, ``posterior_camera`` (the camera-frame estimate: what
    ``agent.estimate`` gives), ``T_ref_cam`` (N, T, 4, 4) and ``coordinates`` = ``"world"``."""
    from agents.frame import WorldFrameAgent, world_estimate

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
    of each step)."""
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
