"""RL-tuned Kalman filter agents: ``rl-ppo``, ``rl-recurrent-ppo``, ``rl-torchrl-ppo``, and the same
tuners trained on a hit-or-miss reward, ``rl-ppo-iou3d``, ``rl-ppo-acc``, ... (KalPose-v0's ``reward=``;
their models are ``<algo>-<scenario>-<reward>.*`` beside the paper-reward ones).

Each agent wraps its own :class:`~agents.rl_tuned.tuner.NoiseTuner` (the base KF the policy was
trained on, read from the model's JSON) and a :class:`~agents.rl_tuned.policies.NoisePolicy`.

* batched — :meth:`RLTunedAgent.estimate_arrays` runs the N windows in lock-step: per frame one
  probe, one policy call on the (N, OBS_DIM) batch, one scaled KF step. O(T) policy calls.
* step by step — :meth:`RLTunedAgent.predict` on KalPose-v0 observations (single or vectorised):
  the state is an :class:`RLState` (filter state + policy state). On ``KalPoseTuning-v0``
  observations (arrays) it returns the policy's noise action instead, so the agent is also a
  policy of the tuning env.

Frames before a window's first valid detection output that first detection (as ``kf-cv-tuned``),
windows without any detection output zeros.

Factory keywords: ``scenario`` (selects the shipped model), ``train_seed`` (which shipped training
seed: 0 in ``agents/rl_models/``, K > 0 in ``agents/rl_models/seedK/``), ``model_dir`` (a directory
of trained models, e.g. ``kalpose tune-rl --out DIR``; overrides ``train_seed``); the other common
keywords of :func:`agents.make_agent` are ignored, any other is refused.
Agents loaded from the shipped models expose ``train_seeds`` (every shipped seed of that algorithm
and scenario), so ``kalpose compare`` reports them as mean ± std over seeds like the EDLKF agents.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from agents.base import (
    OBS_DETECTED,
    OBS_MEASUREMENT,
    OBS_STEP,
    OBS_WINDOW,
    OBS_WINDOW_MASK,
    Agent,
    BoolArray,
    FloatArray,
    ObsDict,
    episode_starts,
    observation_steps,
    register_agent,
    require_observation_keys,
)
from agents.inputs import check_windows, first_valid
from agents.kalman.axis_step import AxisState
from agents.kalman.spec import KFSpec
from agents.rl_tuned.policies import (
    ALGOS,
    MODELS_DIR,
    NoisePolicy,
    ZeroPolicy,
    agent_name,
    load_policy,
    model_stem,
    read_model,
)
from agents.rl_tuned.tuner import OBS_FEATURES, NoiseTuner, TunerConfig, spec_from_dict
from kalpose_env.geometry import POSE_DIM


@dataclass
class RLState:
    """Step-by-step state of n envs: the filter's :class:`~agents.kalman.axis_step.AxisState` and
    the policy's state."""

    kf: AxisState
    policy: Any


class RLTunedAgent(Agent):
    """A KF whose noise a policy sets frame by frame (see the module docstring)."""

    name = "rl-tuned"
    #: ``predict`` also takes the tuning env's observation vectors (module docstring).
    array_observations = True

    def __init__(self, spec: KFSpec, policy: NoisePolicy, config: TunerConfig | None = None) -> None:
        self.tuner = NoiseTuner(spec, config)
        self.policy = policy
        #: The training summary of the model's JSON sidecar (env_steps, wall_s, eval losses).
        self.train_summary: dict[str, Any] = {}

    @property
    def spec(self) -> KFSpec:
        return self.tuner.spec

    def training_cost(self) -> dict[str, Any] | None:
        """Training wall time and environment steps of the loaded model (its JSON sidecar); the
        base filter's ML fit is not counted."""
        s = self.train_summary
        return {
            "wall_s": float(s["wall_s"]) if "wall_s" in s else None,
            "frames": 0,
            "env_steps": int(s["env_steps"]) if "env_steps" in s else None,
            "parts": {},
        }

    def run(self, meas: FloatArray, detected: BoolArray) -> tuple[FloatArray, npt.NDArray[np.float32]]:
        """Estimates (N, T, 4) and the actions taken (N, T, A), batched over windows."""
        z, d = check_windows(meas, detected)
        n, t, _ = z.shape
        kf = self.tuner.reset(n)
        pstate: Any = None
        est = np.zeros((n, t, POSE_DIM))
        started = np.zeros((n, t), dtype=bool)
        actions = np.zeros((n, t, self.tuner.action_dim), np.float32)
        start = np.ones(n, dtype=bool)
        for k in range(t):
            probe = self.tuner.probe(kf, z[:, k], d[:, k])
            obs = self.tuner.features(kf, probe, k, t)
            act, pstate = self.policy.act(obs, pstate, start)
            start = np.zeros(n, dtype=bool)
            est[:, k] = self.tuner.step(kf, probe, act)
            started[:, k] = kf.started
            actions[:, k] = act
        return _backfill(est, started), actions

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        return self.run(meas, detected)[0]

    def predict(
        self,
        observation: ObsDict | npt.NDArray[np.float32],
        state: Any = None,
        episode_start: npt.NDArray[np.bool_] | None = None,
        deterministic: bool = False,
    ) -> tuple[npt.NDArray[np.float32], Any]:
        """One step on a KalPose-v0 observation (→ pose) or a tuning observation (→ noise action).

        ``state`` is the :class:`RLState` of the previous call (None: new tracks); the filter
        and the policy of envs at step 0 (``step`` of a KalPose-v0 observation, ``step_fraction``
        0 of a tuning one) or flagged by ``episode_start`` (n_envs,) restart (:mod:`agents.base`).
        """
        if not isinstance(observation, dict):
            obs = np.asarray(observation, np.float32)
            single = obs.ndim == 1
            obs2 = obs.reshape(-1, obs.shape[-1])
            first = obs2[:, _STEP_FRACTION] == 0.0 if obs2.shape[-1] == len(OBS_FEATURES) else None
            start = _starts(episode_start, len(obs2), state is None, first)
            act, new = self.policy.act(obs2, state, start)
            return (act[0] if single else act), new
        require_observation_keys(observation, (OBS_MEASUREMENT, OBS_DETECTED, OBS_WINDOW), self.name)
        z = np.asarray(observation[OBS_MEASUREMENT], dtype=np.float64)
        single = z.ndim == 1
        z = z.reshape(-1, POSE_DIM)
        n = len(z)
        det = np.asarray(observation[OBS_DETECTED]).reshape(n) > 0.5
        window = np.asarray(observation[OBS_WINDOW], dtype=np.float64).reshape(n, -1, POSE_DIM)
        t = window.shape[1]
        steps = observation_steps(observation, n, t)
        if steps is None:
            raise ValueError(f"the observation has no {OBS_STEP!r} entry (KalPose-v0 observations do)")
        k = steps.astype(np.float64)
        fresh = not isinstance(state, RLState) or state.kf.n != n
        start = _starts(episode_start, n, fresh, steps == 0)
        if fresh:
            kf, pstate = self.tuner.reset(n), None
        else:
            assert isinstance(state, RLState)
            kf = state.kf.copy()
            self.tuner.reset_where(kf, start)
            pstate = state.policy
        probe = self.tuner.probe(kf, z, det)
        obs = self.tuner.features(kf, probe, k, t)
        act, pstate = self.policy.act(obs, pstate, start)
        pose = self.tuner.step(kf, probe, act)
        if not kf.started.all():
            mask = np.asarray(observation[OBS_WINDOW_MASK]).reshape(n, -1) > 0.5
            pre, _ = first_valid(window, mask)
            pose[~kf.started] = pre[~kf.started]
        out = pose.astype(np.float32)
        return (out[0] if single else out), RLState(kf, pstate)


#: Index of ``step_fraction`` (k / (T − 1), 0 at an episode's first step) in a tuning observation.
_STEP_FRACTION = OBS_FEATURES.index("step_fraction")


def _starts(
    episode_start: npt.NDArray[np.bool_] | None, n: int, fresh: bool, first: BoolArray | None = None
) -> npt.NDArray[np.bool_]:
    """Envs that start an episode: all on a fresh state, else ``first`` (step 0) or ``episode_start``."""
    if fresh:
        return np.ones(n, dtype=bool)
    step0 = None if first is None else np.where(first, 0, 1).astype(np.int64)
    return episode_starts(step0, episode_start, n)


def _backfill(est: FloatArray, started: BoolArray) -> FloatArray:
    """Frames before a track starts get the pose of its first started frame (its first valid
    detection); windows that never start stay 0 — as ``KalmanAgent``'s batched output."""
    n, t = started.shape
    has: BoolArray = np.asarray(started.any(axis=1))
    first = np.argmax(started, axis=1)
    first_pose = est[np.arange(n), first]
    pre = (np.arange(t)[None, :] < first[:, None]) & has[:, None]
    out = np.where(pre[..., None], first_pose[:, None, :], est)
    out[~has] = 0.0
    return np.asarray(out)


# --------------------------------------------------------------------------------------------
# factories
# --------------------------------------------------------------------------------------------


def seed_model_dir(train_seed: int) -> Path:
    """Directory of the shipped models of one training seed (0: ``rl_models/``, K: ``seedK/``)."""
    if train_seed < 0:
        raise ValueError(f"train_seed must be >= 0, got {train_seed}")
    return MODELS_DIR if train_seed == 0 else MODELS_DIR / f"seed{train_seed}"


def shipped_rl_seeds(algo: str, scenario: str, reward: str = "paper") -> list[int]:
    """Training seeds with a shipped model of ``algo`` for ``scenario`` and ``reward`` (sorted)."""
    found = (int(d.name[4:]) for d in MODELS_DIR.glob("seed*") if d.is_dir() and d.name[4:].isdigit())
    seeds = [0, *sorted(found)]
    return [
        s
        for s in seeds
        if model_stem(algo, scenario, seed_model_dir(s), reward).with_suffix(".json").exists()
    ]


def load_rl_agent(
    algo: str, scenario: str, model_dir: str | Path | None = None, train_seed: int = 0, reward: str = "paper"
) -> RLTunedAgent:
    """The trained agent of ``algo`` for ``scenario`` and ``reward`` from ``model_dir`` (default:
    the shipped model of training seed ``train_seed``)."""
    stem = model_stem(algo, scenario, model_dir or seed_model_dir(train_seed), reward)
    art = read_model(stem)
    meta = art.meta
    check_model_identity(art.path, meta, algo, scenario, reward)
    spec = spec_from_dict(meta["base_spec"])
    config = TunerConfig.from_dict(meta["tuner"], f"{art.path}: tuner")
    agent = RLTunedAgent(spec, load_policy(algo, art), config)
    agent.name = agent_name(algo, reward)
    agent.train_seed = train_seed if model_dir is None else int(meta["args"].get("seed", 0))
    agent.train_seeds = [] if model_dir is not None else shipped_rl_seeds(algo, scenario, reward)
    agent.train_summary = dict(meta.get("train", {}))
    return agent


def check_model_identity(path: Path, meta: dict[str, Any], algo: str, scenario: str, reward: str) -> None:
    """Refuse a stored tuner whose recorded algorithm, scenario or reward is not the one asked for.

    A model file is found by its name (``<algo>-<scenario>[-<reward>]``): a PPO model copied or
    renamed to ``recurrent-ppo-…`` would otherwise load under ``rl-recurrent-ppo`` (SB3 may even
    load it), and one trained on ``kitti-mono`` would run as ``synthetic-mono``'s. A sidecar that
    does not record a field (none shipped) is not judged on it.

    Raises:
        ValueError: naming the file, what it records and what was asked for.
    """
    for field, want in (("algo", algo), ("scenario", scenario), ("reward", reward)):
        have = meta.get(field, meta.get("args", {}).get(field))
        if field == "reward" and have is None:
            have = "paper"  # sidecars of the paper-reward tuners predate the field
        if have is not None and have != want:
            raise ValueError(
                f"{path}: the model records {field} {have!r}, but {agent_name(algo, reward)} for "
                f"{scenario!r} needs {field} {want!r}: the file was renamed or copied from another model; "
                f"use the agent of its own {field} or train one (kalpose tune-rl --algo {algo} "
                f"--scenario {scenario}{'' if reward == 'paper' else f' --reward {reward}'})"
            )


def zero_agent(spec: KFSpec, config: TunerConfig | None = None) -> RLTunedAgent:
    """The tuner with the all-zero policy: must equal the base filter exactly."""
    cfg = config or TunerConfig()
    return RLTunedAgent(spec, ZeroPolicy(cfg.action_dim), cfg)


def _factory(algo: str, reward: str = "paper") -> Any:
    def make(
        *, scenario: str | None = None, model_dir: str | None = None, train_seed: int = 0, **_: Any
    ) -> Agent:
        if scenario is None:
            raise ValueError(
                f"{agent_name(algo, reward)} needs scenario= (its trained model is per scenario)"
            )
        return load_rl_agent(algo, scenario, model_dir, train_seed, reward)

    return make


def register() -> None:
    """Register ``rl-ppo``, ``rl-recurrent-ppo``, ``rl-torchrl-ppo`` and their ``-iou3d`` / ``-acc``
    reward variants (repeat-safe)."""
    from kalpose_env.metrics import REWARDS

    for algo in ALGOS:
        for reward in REWARDS:
            register_agent(agent_name(algo, reward), _factory(algo, reward))
