"""What an RL library needs from KalPose-v0: a residual action, a normalised flat observation, a
reward relative to the measurement.

``KalPose-v0`` itself is the supervised task stated as an env: the action is the pose estimate in
metres and radians (a ±1000 box), the observation a ``Dict`` of raw metres, the return the summed
paper loss (heavy-tailed: a window with no detection at all costs hundreds). A policy-gradient
learner started from scratch on that explores a 1000 m box and drowns in return variance. The
wrappers below restate the same task, with the same optimum, in the form PPO and friends expect:

* :class:`ResidualAction` — the action ``a ∈ [-1, 1]^4`` is a correction of the **anchor** ``r̄_k``,
  the ``raw`` agent's estimate of the frame (the measurement if detected, else the mean of the
  window's visible detections, the paper's substitution)::

      x̂_k = r̄_k + s ⊙ a,      s = residual_scale = (1 m, 0.5 m, 5 m, 0.1 rad)  (default)

  so ``a = 0`` is ``raw`` exactly and the box is the size of a detector's error, not of the world.
  With ``relative_reward=True`` the reward becomes ``r(x̂_k) − r(r̄_k)``: the env's reward minus
  the reward the anchor would have earned on the same frame (``info["anchor_reward"]``). The
  anchor's reward does not depend on the action, so the optimal policy is unchanged, but the
  per-window difficulty (and the −300 of a window the detector never saw) drops out of the return.
* :class:`RelativeObservation` — a flat ``Box`` of what a filter may know, centred on the anchor
  and scaled to O(1): for each offset ``o = j − k ∈ [−(T−1), T−1]`` of a window frame ``j`` from the
  current frame ``k``, ``[(r_j − r̄_k)_xyz / scale_xyz, wrap(θ_j − θ̄_k) / π, mask_j]`` (zeros
  where ``j`` lies outside the window or is not visible), then ``k / (T − 1)``, ``detected_k``,
  the anchor depth / 50 m and the stream direction. Offsets instead of positions make the
  features shift-invariant: a smoothing kernel learned at one step applies at every step. Values
  are clipped to ``[-clip, clip]``.

:func:`make_rl_env` builds ``RelativeObservation(ResidualAction(KalPose-v0))``; it is registered
as ``KalPoseResidual-v0`` (``gym.make("KalPoseResidual-v0", split="subtrain", ...)``: the
wrapper options ``residual_scale``, ``relative_reward``, ``clip``, the rest goes to KalPose-v0).
``info["gt"]`` is still there — it is the env's, for scoring, and a policy must never read it.

With Stable-Baselines3 (the README's example, ``benchmarks/rl_from_scratch.py``)::

    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    venv = make_vec_env("KalPoseResidual-v0", n_envs=8, seed=0,
                        env_kwargs={"shards": 8, "sampling": "random", "relative_reward": True})
    venv = VecNormalize(venv, norm_obs=False, norm_reward=True)  # obs already O(1)
    model = PPO("MlpPolicy", venv).learn(200_000)

``make_vec_env`` wraps every sub-env in SB3's ``Monitor``, so ``ep_info_buffer`` (and the logged
``rollout/ep_rew_mean``) holds the real, unnormalised episode returns while PPO trains on the
normalised reward; at evaluation time use ``venv.training = False`` (or the raw env) so that the
statistics stay fixed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Final, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium import spaces

from kalpose_env.env import KalPoseEnv, ObsType
from kalpose_env.geometry import POSE_DIM, YAW, Z, angle_diff
from kalpose_env.metrics import frame_reward
from kalpose_env.windows import WindowsDataset, mean_substitute

#: Default ``residual_scale``: metres for x, y, z, radians for the yaw — a few times a mono
#: detector's typical error (median |Δ| on synthetic subtrain: 0.11 m, 0.06 m, 0.67 m, 0.03 rad).
#: A heading flip (π) is beyond the yaw's reach: a wider yaw box made PPO's yaw noisier
#: (Mederr 3.6° at 0.5 rad against 1.7° at 0.1 rad, raw 1.5°).
RESIDUAL_SCALE: Final[tuple[float, float, float, float]] = (1.0, 0.5, 5.0, 0.1)
#: Default translation scale of :class:`RelativeObservation` (metres per unit, per axis).
OBS_SCALE: Final[tuple[float, float, float]] = (1.0, 0.5, 5.0)
#: Features per window offset in :class:`RelativeObservation`: dx, dy, dz, dyaw, mask.
PER_OFFSET: Final[int] = 5
#: Extra features after the offsets: step fraction, detected, anchor depth / 50 m, direction.
EXTRA: Final[int] = 4
RESIDUAL_ENV_ID: Final[str] = "KalPoseResidual-v0"


def _base(env: gym.Env[Any, Any]) -> KalPoseEnv:
    base = env.unwrapped
    if not isinstance(base, KalPoseEnv):
        raise TypeError(f"expected a KalPose-v0 environment, got {type(base).__name__}")
    return base


def anchors(
    window: npt.ArrayLike, mask: npt.ArrayLike, step: npt.ArrayLike, detected: npt.ArrayLike
) -> npt.NDArray[np.float64]:
    """The ``raw`` agent's estimate of the current frame of each observation, (N, 4): the
    measurement ``window[n, step[n]]`` if ``detected[n]``, else the mean of the window's visible
    detections (:func:`~kalpose_env.windows.mean_substitute`; zeros if there are none).

    ``window`` (N, T, 4), ``mask`` (N, T) bool, ``step`` (N,) int, ``detected`` (N,) bool.
    """
    w = np.asarray(window, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    k = np.asarray(step, dtype=np.int64)
    subst = mean_substitute(np.where(m[..., None], w, 0.0), m)
    rows = np.arange(len(w))
    out = subst[rows, k]
    det = np.asarray(detected, dtype=bool)
    out[det] = w[rows[det], k[det]]
    return out


def _batch(obs: ObsType) -> tuple[npt.NDArray[Any], ...]:
    window = np.asarray(obs["window"], dtype=np.float64)[None]
    mask = (np.asarray(obs["window_mask"]) > 0.5)[None]
    step = np.rint(np.asarray(obs["step"], dtype=np.float64).reshape(1)).astype(np.int64)
    detected = np.asarray(obs["detected"]).reshape(1) > 0.5
    direction = np.asarray(obs["direction"], dtype=np.float64).reshape(1)
    return window, mask, step, detected, direction


def anchor_of(obs: ObsType) -> npt.NDArray[np.float64]:
    """:func:`anchors` of one KalPose-v0 observation, (4,)."""
    window, mask, step, detected, _ = _batch(obs)
    return anchors(window, mask, step, detected)[0]


def relative_features(
    window: npt.ArrayLike,
    mask: npt.ArrayLike,
    step: npt.ArrayLike,
    detected: npt.ArrayLike,
    direction: npt.ArrayLike,
    obs_scale: Any = OBS_SCALE,
    clip: float = 10.0,
) -> npt.NDArray[np.float32]:
    """The :class:`RelativeObservation` of N observations at once, (N, (2T − 1)·5 + 4) float32
    (arguments as :func:`anchors`, plus ``direction`` (N,): 0 forward, 1 backward)."""
    w = np.asarray(window, dtype=np.float64)
    m = np.asarray(mask, dtype=bool)
    k = np.asarray(step, dtype=np.int64)
    n, t, _ = w.shape
    scale = _scale(obs_scale, 3, "obs_scale")
    anchor = anchors(w, m, k, detected)
    rel = np.zeros((n, t, PER_OFFSET))
    rel[..., :3] = (w[..., :3] - anchor[:, None, :3]) / scale
    rel[..., 3] = angle_diff(w[..., YAW], anchor[:, None, YAW]) / np.pi
    rel[..., 4] = 1.0
    rel[~m] = 0.0
    feats = np.zeros((n, 2 * t - 1, PER_OFFSET))
    slots = np.arange(t)[None, :] - k[:, None] + (t - 1)  # offset o = j - k at slot o + T - 1
    feats[np.arange(n)[:, None], slots] = rel
    extra = np.stack(
        [
            k / max(t - 1, 1),
            np.asarray(detected, dtype=np.float64),
            anchor[:, Z] / 50.0,
            np.asarray(direction, dtype=np.float64),
        ],
        axis=1,
    )
    out = np.concatenate([feats.reshape(n, -1), extra], axis=1)
    return np.clip(out, -clip, clip).astype(np.float32)


def _scale(values: Any, n: int, name: str) -> npt.NDArray[np.float64]:
    s = np.asarray(values, dtype=np.float64).reshape(-1)
    if s.shape != (n,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise ValueError(f"{name} must be {n} finite positive numbers, got {values!r}")
    return s


class ResidualAction(gym.Wrapper[ObsType, npt.NDArray[np.float32], ObsType, npt.NDArray[np.float32]]):
    """Action ``a ∈ [-1, 1]^4`` → estimate ``anchor + residual_scale ⊙ a`` (see the module doc).

    ``info`` of each step adds ``anchor`` (4,) and, with ``relative_reward``, ``env_reward`` (the
    inner reward) and ``anchor_reward``; the returned reward is then their difference.
    Out-of-box actions are clipped to [-1, 1]; a wrong shape or a non-finite value raises
    ``ValueError`` (as the inner env does).
    """

    def __init__(
        self,
        env: gym.Env[ObsType, npt.NDArray[np.float32]],
        residual_scale: Any = RESIDUAL_SCALE,
        relative_reward: bool = False,
    ) -> None:
        super().__init__(env)
        self.base = _base(env)
        self.residual_scale = _scale(residual_scale, POSE_DIM, "residual_scale")
        self.relative_reward = bool(relative_reward)
        self.action_space = spaces.Box(-1.0, 1.0, (POSE_DIM,), np.float32)
        self._anchor: npt.NDArray[np.float64] | None = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[ObsType, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._anchor = anchor_of(obs)
        return obs, info

    def pose(self, action: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The estimate an action stands for at the current frame."""
        if self._anchor is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action)
        if a.shape != (POSE_DIM,):
            raise ValueError(f"action must have shape ({POSE_DIM},), got {a.shape}")
        if a.dtype.kind not in "iuf" or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite real numbers, got {a.tolist()}")
        return self._anchor + self.residual_scale * np.clip(a.astype(np.float64), -1.0, 1.0)

    def step(self, action: npt.ArrayLike) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        pose = self.pose(action)
        anchor = self._anchor
        assert anchor is not None
        obs, reward, terminated, truncated, info = self.env.step(pose.astype(np.float32))
        info["anchor"] = anchor
        if self.relative_reward:
            dims = self.base.dataset.dims[info["index"], info["frame"]]
            ref = anchor.astype(np.float32).astype(np.float64)  # as the env receives it
            base = float(frame_reward(self.base.reward, ref[None], info["gt"][None], dims[None])[0])
            info["env_reward"] = float(reward)
            info["anchor_reward"] = base
            reward = float(reward) - base
        if not terminated:
            self._anchor = anchor_of(obs)
        return obs, reward, terminated, truncated, info


class RelativeObservation(gym.ObservationWrapper[npt.NDArray[np.float32], npt.NDArray[np.float32], ObsType]):
    """KalPose-v0's ``Dict`` observation as one flat, anchor-centred, O(1) ``Box`` (module doc).

    Shape ``((2T − 1) · 5 + 4,)`` float32 in ``[-clip, clip]``.
    """

    def __init__(self, env: gym.Env[ObsType, Any], obs_scale: Any = OBS_SCALE, clip: float = 10.0) -> None:
        super().__init__(env)
        base = _base(env)
        self.T = base.T
        self.obs_scale = _scale(obs_scale, 3, "obs_scale")
        if not np.isfinite(clip) or clip <= 0:
            raise ValueError(f"clip must be a positive number, got {clip!r}")
        self.clip = float(clip)
        n = (2 * self.T - 1) * PER_OFFSET + EXTRA
        self.observation_space = spaces.Box(-self.clip, self.clip, (n,), np.float32)

    def observation(self, observation: ObsType) -> npt.NDArray[np.float32]:
        window, mask, step, detected, direction = _batch(observation)
        return relative_features(window, mask, step, detected, direction, self.obs_scale, self.clip)[0]


def make_rl_env(
    residual_scale: Any = RESIDUAL_SCALE,
    relative_reward: bool = False,
    obs_scale: Any = OBS_SCALE,
    clip: float = 10.0,
    env: gym.Env[ObsType, npt.NDArray[np.float32]] | None = None,
    **kwargs: Any,
) -> gym.Env[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """``RelativeObservation(ResidualAction(KalPose-v0(**kwargs)))`` (or around a given ``env``);
    the entry point of ``KalPoseResidual-v0``."""
    inner = env if env is not None else KalPoseEnv(**kwargs)
    if env is not None and kwargs:
        raise TypeError(f"give either env= or KalPose-v0 keywords, not both: {sorted(kwargs)}")
    return RelativeObservation(ResidualAction(inner, residual_scale, relative_reward), obs_scale, clip)


PolicyFn = Callable[[npt.NDArray[np.float32]], npt.NDArray[np.floating]]


def residual_estimates(
    policy: PolicyFn,
    ds: WindowsDataset,
    direction: str = "forward",
    residual_scale: Any = RESIDUAL_SCALE,
    obs_scale: Any = OBS_SCALE,
    clip: float = 10.0,
) -> npt.NDArray[np.float64]:
    """What stepping ``KalPoseResidual-v0`` (``context="window"``) with ``policy`` over every
    window of ``ds`` gives, computed in batches: ``policy`` maps (N, D) observations to (N, 4)
    actions (e.g. ``lambda o: model.predict(o, deterministic=True)[0]`` of an SB3 model).
    Returns the estimates (N, T, 4) in forward time. The observations do not depend on the
    actions, so step k of every window is one batch."""
    if direction not in ("forward", "backward"):
        raise ValueError(f"unknown direction {direction!r}; valid: forward, backward")
    scale = _scale(residual_scale, POSE_DIM, "residual_scale")
    src = ds if direction == "forward" else ds.reversed()
    det = np.asarray(src.detected, dtype=bool)
    window = np.where(det[..., None], np.asarray(src.meas, dtype=np.float32), 0.0).astype(np.float64)
    n, t = det.shape
    est = np.zeros((n, t, POSE_DIM))
    back = np.full(n, float(direction == "backward"))
    for k in range(t):
        step = np.full(n, k)
        obs = relative_features(window, det, step, det[:, k], back, obs_scale, clip)
        act = np.clip(np.asarray(policy(obs), dtype=np.float32).reshape(n, POSE_DIM), -1.0, 1.0).astype(
            np.float64
        )
        anchor = anchors(window, det, step, det[:, k])
        est[:, k] = (anchor + scale * act).astype(np.float32)  # what the env receives
    return est if direction == "forward" else np.ascontiguousarray(est[:, ::-1])
