"""What the two RL noise-tuner trainers share (``kalpose tune-rl``): :class:`Args`, the base filter,
the training envs' keywords, the evaluation, the learning curve and the model's JSON sidecar.

1. :class:`Args` — every knob, with its meaning (:func:`check_args` rejects bad ones by name).
2. The base filter — ``kf-cv-tuned``'s spec for the scenario (:func:`base_spec`); the policy's
   action 0 is this filter.
3. ``KalPoseTuning-v0`` env keywords on the scenario's ``subtrain`` windows (:func:`env_kwargs`,
   random windows).
4. :class:`Evaluator` — the deterministic policy's evaluation loss on fixed subtrain windows
   (batched, the same code path as ``kalpose compare``) next to the base filter's: the mean paper
   loss for ``reward="paper"``, the miss rate ``1 − hit rate`` for ``iou3d`` / ``acc`` (detected
   frames; :func:`eval_loss`); :class:`Curve`
   — the learning curve (CSV of :data:`CURVE_FIELDS`, rewritten atomically).
5. :func:`write_meta` — the JSON sidecar (tuner config, base spec, training summary) that
   :func:`agents.rl_tuned.load_rl_agent` reads beside the model.

The trainers are :mod:`train.rl_sb3` (PPO, RecurrentPPO) and :mod:`train.rl_torchrl` (torchrl PPO
with a GRU / LSTM actor); :func:`train.rl_tune.run` picks one by ``Args.algo``.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

if TYPE_CHECKING:  # the CLI parser imports this module: keep torch / SB3 / agents lazy
    from agents.kalman.spec import KFSpec
    from agents.rl_tuned.agent import RLTunedAgent
    from agents.rl_tuned.policies import NoisePolicy
    from kalpose_env.windows import WindowsDataset

#: The ``--algo`` choices (= :data:`agents.rl_tuned.policies.ALGOS`' keys; a test checks it).
ALGO_NAMES: Final[tuple[str, ...]] = ("ppo", "recurrent-ppo", "torchrl-ppo")
#: Scenarios a tuner can be trained on (KITTI detection files need a directory: not here).
TRAIN_SCENARIOS: Final[tuple[str, ...]] = ("synthetic-mono", "kitti-mono", "linear-gaussian")
#: Scenarios with shipped models (``--scenario all``).
SHIPPED_SCENARIOS: Final[tuple[str, ...]] = ("synthetic-mono", "kitti-mono")
CURVE_FIELDS: Final[tuple[str, ...]] = (
    "env_steps",
    "wall_s",
    "train_episode_return",
    "eval_loss",
    "base_eval_loss",
)


@dataclass
class Args:
    """Arguments of one training run (``kalpose tune-rl --help``)."""

    algo: str = "ppo"
    """``ppo`` (SB3 MlpPolicy), ``recurrent-ppo`` (sb3-contrib MlpLstmPolicy) or ``torchrl-ppo``."""
    scenario: str = "synthetic-mono"
    """Scenario (source + detector) whose ``subtrain`` windows the policy is trained on."""
    steps: int = 60_000
    """Environment steps (frames) to train for, summed over the vectorised envs."""
    seed: int = 0
    """Seed of the policy initialisation, the env window sampling and the action noise."""
    out: str = "runs/rl"
    """Directory for ``<algo>-<scenario>.{zip|safetensors,json}`` and ``…-curve.csv``."""
    n_envs: int = 8
    """Vectorised environments (in-process: two cores do not pay for subprocesses)."""
    action_scale: float = 2.0
    """Largest |log-scale| of a noise std at action ±1 (e² ≈ 7.4×)."""
    flip_gate: bool = False
    """Add a fifth action component: the heading-flip gate π/2 · (1 + a)."""
    reward: str = "paper"
    """KalPose-v0 reward the policy is trained on: ``paper`` (minus the paper loss), ``iou3d`` (1 if
    the box's 3D IoU > 0.7) or ``acc`` (1 if yaw error < π/18 and relative translation error < 5 %).
    The model is ``<algo>-<scenario>-<reward>`` (agent ``rl-<algo>-<reward>``) unless ``paper``; model
    selection then reads the miss rate on the eval windows."""
    relative_reward: bool = True
    """Train on the reward relative to the base filter (a policy-invariant baseline, see
    :class:`~agents.rl_tuned.env.KalPoseTuningEnv`); False: the raw KalPose-v0 reward."""
    eval_windows: int = 1024
    """Fixed subtrain windows for the learning curve's deterministic evaluation; the saved model
    is the evaluated policy with the lowest loss on them (best-of-curve, training data only)."""
    eval_every: int = 5_000
    """Evaluate every this many environment steps."""
    lr: float = 1e-4
    """Adam learning rate."""
    gamma: float = 0.9
    """Discount: a noise choice matters for the next few frames of a 20-frame window."""
    gae_lambda: float = 0.9
    """GAE λ."""
    n_steps: int = 128
    """Rollout length per env between updates (SB3 ``n_steps``; torchrl frames per env)."""
    batch_size: int = 256
    """Minibatch size in frames (torchrl: rounded to whole env rows of ``n_steps``)."""
    n_epochs: int = 5
    """PPO epochs per rollout."""
    hidden: int = 64
    """Width of the MLP layers (and of the LSTM / GRU: ``hidden // 2``)."""
    rnn: str = "gru"
    """torchrl-ppo only: recurrent cell of the actor, ``gru`` or ``lstm``."""
    log_std_init: float = -2.5
    """Initial log std of the Gaussian action noise (SB3; torchrl: the scale's initial log).
    Small on purpose: noise ε in a log-scale inflates the *expected* noise (E e^{2sε} > 1), the
    stochastic policy's mean learns to compensate, and the deterministic policy then drifts
    worse than the base filter (seen with -1.0 / -1.5)."""
    max_fit_windows: int = 2000
    """Windows for fitting the base filter when no stored ``kf-cv-tuned`` fit exists."""
    progress: bool = True
    """Show a progress bar."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form notes stored in the JSON sidecar."""


def check_args(args: Args) -> None:
    """Raise ValueError on an unknown algorithm / scenario or a non-positive size."""
    if args.algo not in ALGO_NAMES:
        raise ValueError(f"unknown algo {args.algo!r}; valid: {', '.join(ALGO_NAMES)}")
    if args.scenario not in TRAIN_SCENARIOS:
        raise ValueError(f"unknown scenario {args.scenario!r}; valid: {', '.join(TRAIN_SCENARIOS)}")
    from kalpose_env.metrics import check_reward

    check_reward(args.reward)
    if args.rnn not in ("gru", "lstm"):
        raise ValueError(f"unknown rnn {args.rnn!r}; valid: gru, lstm")
    for name in ("steps", "n_envs", "n_steps", "batch_size", "n_epochs", "eval_windows", "eval_every"):
        if getattr(args, name) <= 0:
            raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")


log = logging.getLogger(__name__)


def whole_batches(steps: int, per_batch: int, what: str = "environment steps", unit: str = "") -> int:
    """``steps`` rounded up to whole collected batches of ``per_batch`` (what PPO collects: SB3
    runs whole rollouts, torchrl's collector whole batches), logged as a warning before training
    when that is more than asked; the trainers store both numbers."""
    total = -(-int(steps) // int(per_batch)) * int(per_batch)
    if total != steps:
        log.warning(
            "--steps %d is not a whole number of batches of %d %s%s: training runs %d %s",
            steps,
            per_batch,
            what,
            f" ({unit})" if unit else "",
            total,
            what,
        )
    return total


def planned_steps(args: Args) -> int:
    """The environment steps a tuner runs for ``args``: ``--steps`` rounded up to whole rollouts of
    ``n_envs × n_steps`` (``--steps 512`` with the defaults 8 × 128 runs 1,024)."""
    return whole_batches(
        args.steps, args.n_envs * args.n_steps, unit=f"--n-envs {args.n_envs} × --n-steps {args.n_steps}"
    )


def train_windows(scenario: str) -> WindowsDataset:
    """The scenario's ``subtrain`` windows (the only split training touches)."""
    from kalpose_env.windows import scenario_windows

    return scenario_windows(scenario, "subtrain")


def base_spec(args: Args, train: WindowsDataset) -> tuple[KFSpec, str]:
    """``kf-cv-tuned``'s spec for the scenario and where it came from.

    "stored": the fit in ``agents/params/kf_tuned.json`` (what ``kf-cv-tuned`` uses). Otherwise a fit
    on ``max_fit_windows`` subtrain windows ("fitted", minutes), cached in
    ``<out>/base-<scenario>.json`` ("cached") so that later runs reuse it.
    """
    import json

    from agents.kalman.agent import make_tuned
    from agents.kalman.params import load_tuned
    from agents.rl_tuned.tuner import spec_from_dict, spec_to_dict
    from kalpose_env.atomic import atomic_write_json

    if load_tuned(args.scenario, "cv", "paper-kf") is not None:
        return make_tuned("cv", scenario=args.scenario).spec, "stored"
    cache = Path(args.out) / f"base-{args.scenario}.json"
    if cache.exists():
        with cache.open() as fh:
            return spec_from_dict(json.load(fh)), "cached"
    warnings.warn(
        f"no stored kf-cv-tuned fit for {args.scenario}: fitting one on {args.max_fit_windows} "
        "subtrain windows (store it with `python -m agents.kalman SCENARIO` to share it)",
        stacklevel=2,
    )
    spec = make_tuned("cv", scenario=args.scenario, train=train.spread(args.max_fit_windows)).spec
    atomic_write_json(cache, spec_to_dict(spec))
    return spec, "fitted"


def env_kwargs(args: Args, spec: KFSpec, train: WindowsDataset) -> dict[str, Any]:
    """Keywords of ``gym.make("KalPoseTuning-v0", ...)`` for training envs."""
    return {
        "scenario": args.scenario,
        "base_spec": spec,
        "dataset": train,
        "sampling": "random",
        "action_scale": args.action_scale,
        "flip_gate": args.flip_gate,
        "relative_reward": args.relative_reward,
        "reward": args.reward,
    }


def eval_loss(est: np.ndarray, ds: WindowsDataset, reward: str = "paper") -> float:
    """The evaluation loss of estimates ``est`` (N, T, 4) over the detected frames of ``ds``: the mean
    paper loss for ``reward="paper"``, else ``1 −`` the mean 0/1 reward (the miss rate)."""
    from kalpose_env.metrics import frame_reward, paper_loss

    det = np.asarray(ds.detected)
    if reward == "paper":
        return float(paper_loss(est, ds.gt)[det].mean())
    return float(
        1.0 - frame_reward(reward, est[det], np.asarray(ds.gt)[det], np.asarray(ds.dims)[det]).mean()
    )


def mean_eval_loss(agent: RLTunedAgent, ds: WindowsDataset, reward: str = "paper") -> float:
    """:func:`eval_loss` of the agent's batched deterministic estimates on ``ds``."""
    est = agent.estimate_arrays(np.asarray(ds.meas), np.asarray(ds.detected))
    return eval_loss(est, ds, reward)


class Curve:
    """The learning curve: rows of :data:`CURVE_FIELDS`, rewritten atomically as CSV each time."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows: list[dict[str, float]] = []

    def add(self, **row: float) -> None:
        self.rows.append({k: float(row.get(k, float("nan"))) for k in CURVE_FIELDS})
        from kalpose_env.atomic import atomic_write_csv

        atomic_write_csv(self.path, CURVE_FIELDS, self.rows)


class Evaluator:
    """Deterministic batched evaluation of a policy on fixed subtrain windows."""

    def __init__(self, args: Args, spec: KFSpec, train: WindowsDataset) -> None:
        from agents.rl_tuned.agent import zero_agent
        from agents.rl_tuned.tuner import TunerConfig

        self.spec = spec
        self.reward = args.reward
        self.config = TunerConfig(args.action_scale, args.flip_gate)
        self.windows = train.spread(args.eval_windows)
        self.base_loss = mean_eval_loss(zero_agent(spec, self.config), self.windows, self.reward)

    def __call__(self, policy: NoisePolicy) -> float:
        from agents.rl_tuned.agent import RLTunedAgent

        return mean_eval_loss(RLTunedAgent(self.spec, policy, self.config), self.windows, self.reward)


def write_meta(
    args: Args, spec: KFSpec, source: str, stem: Path, summary: dict[str, Any], actor: dict[str, Any] | None
) -> Path:
    """The sidecar ``<stem>.json`` that :func:`agents.rl_tuned.load_rl_agent` reads (after the model
    file: the store hashes both, :mod:`kalpose_env.store`)."""
    from agents.rl_tuned.policies import payload_suffix, save_rl_model
    from agents.rl_tuned.tuner import TunerConfig, spec_to_dict

    meta: dict[str, Any] = {
        "algo": args.algo,
        "scenario": args.scenario,
        "reward": args.reward,
        "tuner": TunerConfig(args.action_scale, args.flip_gate).to_dict(),
        "base_spec": spec_to_dict(spec),
        "base_source": source,
        "args": {k: v for k, v in asdict(args).items() if k != "extra"},
        "train": summary,
        "notes": args.extra,
    }
    if actor is not None:
        meta["actor"] = actor
    # the model file was written first; the store re-reads it so the sidecar carries its hash
    return save_rl_model(stem, meta, stem.with_suffix(payload_suffix(args.algo)).read_bytes())
