"""Train the RL noise tuner with torchrl PPO and a recurrent (GRU / LSTM) actor.

``kalpose tune-rl --algo torchrl-ppo`` (same :class:`~train.rl_common.Args` and outputs as the SB3
trainer, :mod:`train.rl_sb3`).
Reads top to bottom:

1. Envs — ``GymEnv("KalPoseTuning-v0")`` × ``n_envs`` in a ``SerialEnv`` (in-process), with
   ``InitTracker`` (marks episode starts: ``is_init``, which resets the recurrent state),
   ``RewardSum`` (episode returns for the curve) and the RNN's ``make_tensordict_primer()``
   (declares the recurrent state so that the collector carries it from step to step).
2. Actor — :class:`~agents.rl_tuned.policies.RecurrentActor`'s three parts wrapped as TensorDict
   modules: ``observation → embed → GRUModule/LSTMModule → head → (loc, scale)`` and a
   ``ProbabilisticActor`` with a ``TanhNormal`` on [-1, 1]. The torch parameters are shared with
   the plain actor, which is what gets saved (safetensors) and what the agent runs.
   The last layer starts near 0, so the first policy is (almost) the base filter.
3. Critic — an MLP on the observation (``ValueOperator``).
4. ``Collector`` (torchrl 0.15's name of ``SyncDataCollector``) → batches ``[n_envs, n_steps]``,
   ``GAE`` on them, ``ClipPPOLoss`` on whole env rows in recurrent mode
   (``set_recurrent_mode(True)``: the RNN replays each row as a sequence, resetting at ``is_init``).
5. Curve (CSV, atomic) and model files like the SB3 trainer.

``import torchrl`` switches multiprocessing to spawn: the module only imports torchrl inside
:func:`train_torchrl`, and scripts guard their entry with ``if __name__ == "__main__":``.
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any, Final

from train.rl_common import (
    Args,
    Curve,
    Evaluator,
    base_spec,
    check_args,
    env_kwargs,
    planned_steps,
    train_windows,
    write_meta,
)

if TYPE_CHECKING:
    from agents.rl_tuned.policies import RecurrentActor

# TensorDict keys of the actor (one place).
OBS_KEY: Final[str] = "observation"
EMBED_KEY: Final[str] = "embed"
RNN_OUT_KEY: Final[str] = "rnn_out"
LOC_KEY: Final[str] = "loc"
SCALE_KEY: Final[str] = "scale"
ACTION_KEY: Final[str] = "action"


def _collector_class() -> Any:
    """``SyncDataCollector`` where it exists, else torchrl 0.15's ``Collector`` (same thing)."""
    import torchrl.collectors as c

    return getattr(c, "SyncDataCollector", None) or c.Collector


def build_modules(net: RecurrentActor, args: Args, action_spec: Any = None) -> tuple[Any, Any, Any]:
    """``(actor, critic, rnn_module)`` torchrl modules around ``net`` (parameters shared)."""
    from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
    from torch import nn
    from torchrl.modules import MLP, GRUModule, LSTMModule, ProbabilisticActor, TanhNormal, ValueOperator

    embed = TensorDictModule(net.embed, in_keys=[OBS_KEY], out_keys=[EMBED_KEY])
    if net.config.rnn == "gru":
        rnn: Any = GRUModule(gru=net.rnn, in_key=EMBED_KEY, out_key=RNN_OUT_KEY)
    else:
        rnn = LSTMModule(lstm=net.rnn, in_key=EMBED_KEY, out_key=RNN_OUT_KEY)
    bias = math.exp(args.log_std_init)
    head = TensorDictModule(
        nn.Sequential(net.head, NormalParamExtractor(scale_mapping=f"biased_softplus_{bias:.4f}")),
        in_keys=[RNN_OUT_KEY],
        out_keys=[LOC_KEY, SCALE_KEY],
    )
    actor = ProbabilisticActor(
        TensorDictSequential(embed, rnn, head),
        in_keys=[LOC_KEY, SCALE_KEY],
        out_keys=[ACTION_KEY],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
    )
    h = args.hidden
    critic = ValueOperator(
        MLP(in_features=net.config.obs_dim, out_features=1, num_cells=[h, h], activation_class=nn.Tanh),
        in_keys=[OBS_KEY],
    )
    return actor, critic, rnn


def make_env(args: Args, kwargs: dict[str, Any], rnn: Any) -> Any:
    """``n_envs`` GymEnvs of KalPoseTuning-v0 in a SerialEnv with the transforms of step 1."""
    from torchrl.envs import Compose, GymEnv, InitTracker, RewardSum, SerialEnv, StepCounter, TransformedEnv

    import agents.rl_tuned  # noqa: F401  (registers KalPoseTuning-v0)

    def one() -> Any:
        return GymEnv("KalPoseTuning-v0", **kwargs)

    env = TransformedEnv(SerialEnv(args.n_envs, one), Compose(InitTracker(), StepCounter(), RewardSum()))
    env.append_transform(rnn.make_tensordict_primer())
    env.set_seed(args.seed)
    return env


def train_torchrl(args: Args) -> dict[str, Any]:
    """Train the recurrent actor with torchrl PPO; returns the training summary."""
    import torch
    from torchrl.modules import set_recurrent_mode
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE
    from tqdm import tqdm

    from agents.rl_tuned.policies import (
        ActorConfig,
        RecurrentActor,
        TorchPolicy,
        model_stem,
        save_torch_actor,
    )
    from agents.rl_tuned.tuner import OBS_DIM, TunerConfig

    check_args(args)
    total = planned_steps(args)  # said before anything is built
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    train = train_windows(args.scenario)
    spec, source = base_spec(args, train)
    stem = model_stem(args.algo, args.scenario, args.out, args.reward)
    curve = Curve(stem.parent / f"{stem.name}-curve.csv")
    evaluator = Evaluator(args, spec, train)

    # 2. actor (plain torch, shared with the torchrl modules) and critic
    acfg = ActorConfig(
        OBS_DIM, TunerConfig(args.action_scale, args.flip_gate).action_dim, args.hidden // 2, args.rnn
    )
    net = RecurrentActor(acfg)
    with torch.no_grad():  # start at (almost) the base filter
        last = net.head[-1]
        assert isinstance(last, torch.nn.Linear)
        last.weight.mul_(0.01)
        last.bias.zero_()
    _, _, rnn0 = build_modules(net, args)
    env = make_env(args, env_kwargs(args, spec, train), rnn0)
    actor, critic, _ = build_modules(net, args, env.action_spec)

    # 4. collector, advantage, loss
    frames = args.n_envs * args.n_steps
    collector = _collector_class()(env, actor, frames_per_batch=frames, total_frames=total, split_trajs=False)
    gae = GAE(gamma=args.gamma, lmbda=args.gae_lambda, value_network=critic, average_gae=True)
    loss_fn = ClipPPOLoss(actor, critic, clip_epsilon=0.2, entropy_bonus=False, critic_coeff=0.5)
    optim = torch.optim.Adam(loss_fn.parameters(), lr=args.lr)
    rows = max(1, args.batch_size // args.n_steps)

    t0 = time.perf_counter()
    steps = 0
    next_eval = args.eval_every
    loss0 = evaluator(TorchPolicy(net))
    best = (loss0, 0, {k: v.clone() for k, v in net.state_dict().items()})
    net.train()
    curve.add(env_steps=0, wall_s=0.0, eval_loss=loss0, base_eval_loss=evaluator.base_loss)
    bar = tqdm(total=total, disable=not args.progress, desc="torchrl-ppo", unit="step")
    for data in collector:
        # data: [n_envs, n_steps] (time last)
        steps += data.numel()
        bar.update(data.numel())
        with torch.no_grad():
            gae(data)
        for _ in range(args.n_epochs):
            perm = torch.randperm(data.shape[0])
            for i in range(0, data.shape[0], rows):
                sub = data[perm[i : i + rows]]
                with set_recurrent_mode(True):
                    out = loss_fn(sub)
                loss = out["loss_objective"] + out["loss_critic"]
                optim.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(loss_fn.parameters(), 0.5)
                optim.step()
        collector.update_policy_weights_()
        done = data["next", "done"].squeeze(-1)
        rets = data["next", "episode_reward"].squeeze(-1)[done]
        row: dict[str, float] = dict(
            env_steps=steps,
            wall_s=time.perf_counter() - t0,
            train_episode_return=float(rets.mean()) if rets.numel() else float("nan"),
        )
        if steps >= next_eval:
            row["eval_loss"] = evaluator(TorchPolicy(net))
            row["base_eval_loss"] = evaluator.base_loss
            if row["eval_loss"] < best[0]:
                best = (row["eval_loss"], steps, {k: v.clone() for k, v in net.state_dict().items()})
            net.train()
            next_eval = steps + args.eval_every
        curve.add(**row)
    bar.close()
    collector.shutdown()
    wall = time.perf_counter() - t0
    final = evaluator(TorchPolicy(net))
    curve.add(env_steps=steps, wall_s=wall, eval_loss=final, base_eval_loss=evaluator.base_loss)
    if final < best[0]:
        best = (final, steps, {k: v.clone() for k, v in net.state_dict().items()})
    net.load_state_dict(best[2])
    path = save_torch_actor(net, stem)
    summary = {
        "env_steps": int(steps),
        "steps_requested": int(args.steps),
        "wall_s": wall,
        "final_eval_loss": final,
        "best_eval_loss": best[0],
        "best_env_steps": best[1],
        "base_eval_loss": evaluator.base_loss,
        "eval_windows": evaluator.windows.n_windows,
        "model": path.name,
        "curve": curve.path.name,
    }
    write_meta(args, spec, source, stem, summary, acfg.to_dict())
    return summary


def deterministic_rollout(net: RecurrentActor, args: Args, kwargs: dict[str, Any], n_frames: int) -> Any:
    """Roll the torchrl actor (deterministic: ``tanh(loc)``) for ``n_frames`` per env (a test aid)."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    _, _, rnn0 = build_modules(net, args)
    env = make_env(args, kwargs, rnn0)
    actor, _, _ = build_modules(net, args, env.action_spec)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        td = env.rollout(n_frames, actor, break_when_any_done=False)
    env.close()
    return td
