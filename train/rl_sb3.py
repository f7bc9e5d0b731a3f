"""Train an RL noise tuner for the Kalman filter with stable-baselines3: PPO or RecurrentPPO.

``kalpose tune-rl --algo ppo|recurrent-ppo`` (the knobs are :class:`~train.rl_common.Args`).
Reads top to bottom:

1. The base filter and the vectorised ``KalPoseTuning-v0`` envs on the scenario's ``subtrain``
   windows (:mod:`train.rl_common`).
2. PPO (``MlpPolicy``) or RecurrentPPO (``MlpLstmPolicy``) with a progress bar and a callback that
   writes the learning curve (CSV, atomically): training episode return and, every
   ``eval_every`` steps, the deterministic policy's mean paper loss on fixed subtrain windows
   next to the base filter's.
3. The model kept is the evaluated policy with the lowest loss (best-of-curve, training data
   only): an SB3 zip, with its JSON sidecar (tuner config, base spec, training summary).

``--algo torchrl-ppo`` is :mod:`train.rl_torchrl` (same Args, same outputs); :func:`train.rl_tune.run`
dispatches. Shipped models (``agents/rl_models/``) are made by one command with the defaults::

    kalpose tune-rl --algo all --scenario all --out agents/rl_models
"""

from __future__ import annotations

import io
import time
from pathlib import Path
from typing import Any

import numpy as np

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


def _make_model(args: Args, venv: Any) -> Any:
    """PPO / RecurrentPPO with the hyper-parameters of ``args``."""
    common: dict[str, Any] = dict(
        learning_rate=args.lr,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        gamma=args.gamma,
        gae_lambda=args.gae_lambda,
        seed=args.seed,
        device="cpu",
        verbose=0,
    )
    h = args.hidden
    if args.algo == "ppo":
        from stable_baselines3 import PPO

        kw = dict(net_arch=dict(pi=[h, h], vf=[h, h]), log_std_init=args.log_std_init)
        model: Any = PPO("MlpPolicy", venv, policy_kwargs=kw, **common)
    else:
        from sb3_contrib import RecurrentPPO

        kw = dict(net_arch=dict(pi=[h], vf=[h]), lstm_hidden_size=h // 2, log_std_init=args.log_std_init)
        model = RecurrentPPO("MlpLstmPolicy", venv, policy_kwargs=kw, **common)
    # Our own curve is the log; without a logger of its own SB3 makes an empty /tmp/SB3-<date>
    # folder on every learn().
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


def save_sb3_bytes(data: bytes, stem: Path) -> Path:
    """Write an SB3 zip (``model.save`` into a buffer) to ``<stem>.zip`` atomically."""
    from kalpose_env.atomic import atomic_write_bytes

    return atomic_write_bytes(stem.with_suffix(".zip"), data)


def train_sb3(args: Args) -> dict[str, Any]:
    """Train PPO / RecurrentPPO; returns the training summary (also in the JSON sidecar)."""
    import torch
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    import agents.rl_tuned  # noqa: F401  (registers KalPoseTuning-v0)
    from agents.rl_tuned.policies import SB3Policy, model_stem

    check_args(args)
    total = planned_steps(args)  # said before anything is built
    torch.set_num_threads(1)
    train = train_windows(args.scenario)
    spec, source = base_spec(args, train)
    stem = model_stem(args.algo, args.scenario, args.out, args.reward)
    curve = Curve(stem.parent / f"{stem.name}-curve.csv")
    evaluator = Evaluator(args, spec, train)
    venv = make_vec_env(
        "KalPoseTuning-v0", n_envs=args.n_envs, seed=args.seed, env_kwargs=env_kwargs(args, spec, train)
    )
    model = _make_model(args, venv)
    t0 = time.perf_counter()

    class CurveCallback(BaseCallback):
        """After every rollout: log the training return; every ``eval_every`` steps: evaluate."""

        def __init__(self) -> None:
            super().__init__()
            self.next_eval = 0
            self.best = (float("inf"), 0, b"")  # (eval loss, env steps, SB3 zip bytes)

        def consider(self, loss: float) -> None:
            if loss < self.best[0]:
                buf = io.BytesIO()
                self.model.save(buf)
                self.best = (loss, self.num_timesteps, buf.getvalue())

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            buf = self.model.ep_info_buffer
            ret = float(np.mean([e["r"] for e in buf])) if buf else float("nan")
            row: dict[str, float] = dict(
                env_steps=self.num_timesteps, wall_s=time.perf_counter() - t0, train_episode_return=ret
            )
            if self.num_timesteps >= self.next_eval:
                row["eval_loss"] = evaluator(SB3Policy(self.model))
                row["base_eval_loss"] = evaluator.base_loss
                self.next_eval = self.num_timesteps + args.eval_every
                self.consider(row["eval_loss"])
            curve.add(**row)

    cb = CurveCallback()
    model.learn(total_timesteps=total, callback=cb, progress_bar=args.progress)
    wall = time.perf_counter() - t0
    final = evaluator(SB3Policy(model))
    cb.consider(final)
    curve.add(
        env_steps=model.num_timesteps,
        wall_s=wall,
        eval_loss=final,
        base_eval_loss=evaluator.base_loss,
    )
    path = save_sb3_bytes(cb.best[2], stem)
    summary = {
        "env_steps": int(model.num_timesteps),
        "steps_requested": int(args.steps),
        "wall_s": wall,
        "final_eval_loss": final,
        "best_eval_loss": cb.best[0],
        "best_env_steps": cb.best[1],
        "base_eval_loss": evaluator.base_loss,
        "eval_windows": evaluator.windows.n_windows,
        "model": path.name,
        "curve": curve.path.name,
    }
    write_meta(args, spec, source, stem, summary, None)
    venv.close()
    return summary
