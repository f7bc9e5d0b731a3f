"""``KalPoseTuning-v0``: KalPose-v0 where the action sets the noise of a Kalman filter, not the pose."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium import spaces

from agents.base import OBS_DETECTED, OBS_MEASUREMENT, OBS_STEP, OBS_WINDOW, OBS_WINDOW_MASK
from agents.inputs import first_valid
from agents.kalman.axis_step import AxisState
from agents.kalman.spec import KFSpec
from agents.rl_tuned.tuner import OBS_CLIP, OBS_DIM, NoiseTuner, Probe, TunerConfig, tuned_base_spec
from kalpose_env.env import KalPoseEnv, ObsType
from kalpose_env.geometry import POSE_DIM
from kalpose_env.metrics import check_reward, frame_reward
from kalpose_env.scenarios import SCENARIOS

TuningObs = npt.NDArray[np.float32]


class KalPoseTuningEnv(gym.Env[TuningObs, npt.NDArray[np.float32]]):
    """Tune a Kalman filter's noise frame by frame; the filter's estimate is scored by KalPose-v0.

    A wrapper by composition: it owns an inner ``KalPose-v0`` (``self.env``) and is itself the
    unwrapped env (so that checkers, SB3 and torchrl see one plain environment).

    ## Description

    The wrapper holds one model-based constant-velocity KF (the base: ``kf-cv-tuned``'s fitted
    noise for the scenario). At each step the action multiplies the base process and measurement
    noise stds for translation and yaw (and optionally moves the heading-flip gate), the wrapper
    runs one KF predict/update with them on the current detection and submits the filtered pose
    to the inner ``KalPose-v0``. An all-zero action is the base filter exactly. See
    :mod:`agents.rl_tuned.tuner` for the equations.

    ## Action Space

    ``Box(-1, 1, (4,), float32)`` = ``[q_trans, q_yaw, r_trans, r_yaw]``, or ``(5,)`` with
    ``flip_gate=True`` (``+ gate``). Component a scales a noise std by ``exp(action_scale · a)``;
    the gate is ``π/2 · (1 + a)``. Values outside [-1, 1] are clipped.

    ## Observation Space

    ``Box(-10, 10, (13,), float32)``, computed with the base noise before the action is chosen
    (only what a filter may know, never the ground truth):

    | Index | Feature               | Meaning                                                  |
    |-------|-----------------------|----------------------------------------------------------|
    | 0–3   | `nu_*`                | innovation of the detection / √ diag S (0 if none)       |
    | 4–7   | `logstd_*`            | ½ log diag S, innovation log-std (0 before the track)    |
    | 8     | `depth`               | measured depth (else predicted) / 50 m                   |
    | 9     | `detected`            | 1 if the detector saw the car in this frame               |
    | 10    | `started`             | 1 once the filter has a track (first detection seen)     |
    | 11    | `step_fraction`       | k / (T − 1)                                              |
    | 12    | `cos_yaw_innovation`  | cos of the yaw innovation (−1: a heading flip)           |

    ## Rewards

    The inner env's reward of the filter's estimate, chosen by ``reward=`` (KalPose-v0's Rewards):
    ``"paper"`` (default) ``-(|Δx| + |Δy| + |Δz| + 1 - cos Δyaw)``; ``"iou3d"`` 1 if the estimated
    box (the estimate with the frame's ground-truth size) has 3D IoU > 0.7 with the true box, else
    0; ``"acc"`` 1 if the yaw error is < π/18 and the relative translation error < 5 %, else 0.

    With ``relative_reward=True`` the wrapper also runs the base filter (action 0) on the same
    window and the reward is the difference: inner reward − the base filter's reward of the
    frame (``info["base_reward"]``). The base filter's rewards do not depend on the actions,
    so this subtracts a per-window constant from the return and leaves the optimal policy
    unchanged, while removing most of the variance that comes from how hard a window is
    (the training scripts use it; the observation is unaffected).

    ## Starting State

    As KalPose-v0 (``sampling``, ``options={"index": i}``); the filter restarts with every episode.

    ## Episode End

    * Termination: the inner episode terminates (all T frames estimated); ``info`` is the inner
      env's (``episode_metrics``, ``estimates``) plus ``kf_action`` (the scaled action).
    * Truncation: never.

    Every step's ``info`` is the inner KalPose-v0's, so ``info["gt"]`` is the frame's ground
    truth (with ``base_reward`` under ``relative_reward``): for scoring, never for the policy,
    whose observation is the 13 filter features alone.

    ## Arguments

    ```python
    import gymnasium as gym
    import agents.rl_tuned  # registers KalPoseTuning-v0

    env = gym.make("KalPoseTuning-v0", scenario="synthetic-mono", split="subtrain",
                   sampling="random", action_scale=2.0, flip_gate=False)
    ```

    * ``scenario``: a key of :data:`kalpose_env.scenarios.SCENARIOS` (source, detector, base KF).
    * ``base_spec``: a :class:`~agents.kalman.KFSpec` to use instead of ``kf-cv-tuned``'s.
    * ``action_scale``, ``flip_gate``: the :class:`~agents.rl_tuned.tuner.TunerConfig`.
    * ``relative_reward``: reward relative to the base filter (see Rewards).
    * ``reward``: ``paper`` (default), ``iou3d`` or ``acc`` (see Rewards); the inner env is built
      with it, and a given ``env`` must have been built with the same one.
    * ``env``: a ready KalPose-v0 to wrap; else the remaining keywords (``split``, ``sampling``,
      ``dataset``, ``render_mode``, ...) build one.

    ## Version History

    * v0: initial release.
    """

    def __init__(
        self,
        env: gym.Env[ObsType, npt.NDArray[np.float32]] | None = None,
        *,
        scenario: str = "synthetic-mono",
        base_spec: KFSpec | None = None,
        action_scale: float | None = None,
        flip_gate: bool = False,
        relative_reward: bool = False,
        reward: str = "paper",
        **kwargs: Any,
    ) -> None:
        check_reward(reward)
        if env is None:
            if scenario not in SCENARIOS:
                raise ValueError(f"unknown scenario {scenario!r}; valid: {', '.join(SCENARIOS)}")
            sc = SCENARIOS[scenario]
            if kwargs.get("dataset") is None:  # a given dataset carries its own source and detector
                kwargs.setdefault("source", sc.source)
                kwargs.setdefault("detector", sc.detector)
                kwargs.setdefault("split", "subtrain")
            env = KalPoseEnv(reward=reward, **kwargs)
        self.env = env
        base = env.unwrapped
        if not isinstance(base, KalPoseEnv):
            raise TypeError("KalPoseTuningEnv wraps a KalPose-v0 environment")
        if base.reward != reward:
            raise ValueError(f"reward={reward!r} but the given KalPose-v0 env has reward={base.reward!r}")
        self.reward = reward
        self.base_env = base
        self.metadata = base.metadata
        self.render_mode = base.render_mode
        self.scenario = scenario
        cfg = (
            TunerConfig(flip_gate=flip_gate) if action_scale is None else TunerConfig(action_scale, flip_gate)
        )
        self.tuner = NoiseTuner(base_spec if base_spec is not None else tuned_base_spec(scenario), cfg)
        self.action_space = spaces.Box(-1.0, 1.0, (cfg.action_dim,), np.float32)
        self.observation_space = spaces.Box(-OBS_CLIP, OBS_CLIP, (OBS_DIM,), np.float32)
        self.relative_reward = relative_reward
        # one window: the tuner's one-track state in plain floats (agents.kalman.axis_step)
        self._kf: AxisState = self.tuner.reset(None)
        self._shadow: AxisState = self.tuner.reset(None)
        self._probe: Probe | None = None
        self._base_obs: ObsType | None = None

    def _observe(self, obs: ObsType) -> TuningObs:
        self._base_obs = obs
        self._probe = self.tuner.probe(self._kf, obs[OBS_MEASUREMENT], obs[OBS_DETECTED][0] > 0.5)
        k = float(obs[OBS_STEP][0])
        return self.tuner.features(self._kf, self._probe, k, self.base_env.T)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[TuningObs, dict[str, Any]]:
        super().reset(seed=seed)
        obs, info = self.env.reset(seed=seed, options=options)
        self._kf = self.tuner.reset(None)
        self._shadow = self.tuner.reset(None)
        return self._observe(obs), info

    def step(self, action: npt.ArrayLike) -> tuple[TuningObs, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._probe is None or self._base_obs is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != self.tuner.action_dim or not np.isfinite(a).all():
            raise ValueError(f"action must be {self.tuner.action_dim} finite values, got {np.shape(action)}")
        pose = self.tuner.step(self._kf, self._probe, a)
        if not self._kf.started:
            pose = _first_valid_of(self._base_obs)
        base_pose = None
        if self.relative_reward:
            bo = self._base_obs
            probe = self.tuner.probe(self._shadow, bo[OBS_MEASUREMENT], bo[OBS_DETECTED][0] > 0.5)
            base_pose = self.tuner.step(self._shadow, probe, np.zeros_like(a))
            if not self._shadow.started:
                base_pose = _first_valid_of(bo)
        obs, reward, terminated, truncated, info = self.env.step(pose.astype(np.float32))
        info["kf_action"] = np.clip(a, -1.0, 1.0)
        if base_pose is not None:
            dims = self.base_env.dataset.dims[info["index"], info["frame"]]
            est = base_pose.astype(np.float32).astype(np.float64)[None]
            base_reward = float(frame_reward(self.reward, est, info["gt"][None], dims[None])[0])
            info["base_reward"] = base_reward
            reward = float(reward) - base_reward
        out = self._observe(obs)
        if terminated or truncated:
            self._probe = None
        return out, reward, terminated, truncated, info

    def render(self) -> str | npt.NDArray[np.uint8] | None:  # type: ignore[override]
        """The inner KalPose-v0's rendering (``ansi`` table or ``rgb_array`` bird's-eye view)."""
        out: Any = self.env.render()
        return out  # type: ignore[no-any-return]

    def close(self) -> None:
        self.env.close()


def _first_valid_of(obs: ObsType) -> npt.NDArray[np.float64]:
    """First valid measurement of the observed window (zeros if none): the pre-track output."""
    w = np.asarray(obs[OBS_WINDOW], dtype=np.float64).reshape(1, -1, POSE_DIM)
    m = np.asarray(obs[OBS_WINDOW_MASK]).reshape(1, -1) > 0.5
    return first_valid(w, m)[0][0]


def make_tuning_env(**kwargs: Any) -> KalPoseTuningEnv:
    """Entry point of ``KalPoseTuning-v0`` (keywords as :class:`KalPoseTuningEnv`)."""
    return KalPoseTuningEnv(**kwargs)
