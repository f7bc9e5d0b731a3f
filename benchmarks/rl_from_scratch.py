"""RL from scratch on KalPose-v0: does SB3 PPO, trained directly on the env, beat the raw detector?

Plain ``KalPose-v0`` is a poor RL problem as it stands (PPO for 3,000 steps: return −178.6 against
−6.9 for raw): the action is a pose in a ±1000 m box, the observation raw metres, the return
heavy-tailed (3.3 % of the synthetic subtrain windows hold no detection at all). This script trains
on the same task restated by :mod:`kalpose_env.rl_wrappers` (``KalPoseResidual-v0``):

* the action ``a ∈ [-1, 1]^4`` corrects the raw estimate: ``x̂ = r̄ + (1 m, 0.5 m, 5 m, 0.1 rad) ⊙ a``
  (``a = 0`` is ``raw``);
* the observation is the window relative to that anchor, by offset from the current frame, O(1);
* the reward is relative to the anchor's (``r(x̂) − r(r̄)``: same optimum, no per-window offset),
  then scaled by SB3's ``VecNormalize`` (``norm_reward``; the observation is already normalised);
  SB3's ``Monitor`` (added by ``make_vec_env``) records the unnormalised episode returns;
* ``gamma = 0``: an action never changes a later observation, so each step is its own bandit.

Training reads the ``subtrain`` windows (random sampling, one shard per sub-env); the learning
curve is the deterministic policy on a fixed spread of ``--curve-windows`` subval windows every
``--curve-every`` steps; the reported numbers are the *final* policy (no checkpoint is picked
by a subval score) on every subval window, beside ``raw`` on the same windows: the mean episode
return under KalPose-v0's own reward, and the paper's metrics on the detected frames. The
batched evaluation (:func:`kalpose_env.rl_wrappers.residual_estimates`) is exactly what stepping
the env gives (tested).

    python benchmarks/rl_from_scratch.py                 # ~6 min on one core: prints the table,
                                                         # writes docs/fig_rl_from_scratch.png
    python benchmarks/rl_from_scratch.py --steps 20000   # a quick look
"""

from __future__ import annotations

import argparse
import io
import sys
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Args:
    """Options of the run (each one a ``--flag`` of the same name)."""

    scenario: str = "synthetic-mono"
    """Windows to train on (subtrain) and to score on (subval)."""
    steps: int = 150_000
    """Environment steps of PPO training."""
    n_envs: int = 8
    """Sub-envs of the vector env (one shard of the subtrain windows each)."""
    seed: int = 0
    """Seeds the sub-envs (seed + i), the policy init and PPO's sampling."""
    n_steps: int = 256
    """Rollout length per sub-env (a PPO batch is n_steps × n_envs steps)."""
    batch_size: int = 512
    """PPO minibatch."""
    n_epochs: int = 10
    """PPO epochs per rollout."""
    lr: float = 3e-4
    """Adam learning rate."""
    log_std_init: float = -1.0
    """Initial log std of the Gaussian policy (in action units: σ 0.37 = 1.8 m in z)."""
    hidden: int = 128
    """Units of each of the two hidden layers of policy and value MLPs."""
    curve_every: int = 20_000
    """Evaluate the learning curve every this many steps."""
    curve_windows: int = 500
    """Subval windows of the learning curve (evenly spread)."""
    figure: str = "docs/fig_rl_from_scratch.png"
    """Where the learning curve is written (relative to the repository root)."""
    out: str = "runs/rl_from_scratch/result.json"
    """The numbers and the curve as JSON (relative to the repository root)."""


def parse_args(argv: list[str] | None = None) -> Args:
    d = Args()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in fields(Args):
        default = getattr(d, f.name)
        p.add_argument(f"--{f.name.replace('_', '-')}", type=type(default), default=default)
    return Args(**vars(p.parse_args(argv)))


def scores(est: npt.NDArray[np.float64], ds: Any) -> dict[str, float]:
    """Mean episode return (KalPose-v0's paper reward, every frame), the same over windows with a
    detection, and the paper's metrics on the detected frames."""
    from kalpose_env.metrics import evaluate, paper_loss

    ret = -paper_loss(est, ds.gt).sum(axis=1)
    seen = ds.detected.any(axis=1)
    m = evaluate(est, ds.gt, ds.detected, ds.depth, ds.occlusion, "detected")
    return {
        "mean_return": float(ret.mean()),
        "mean_return_seen": float(ret[seen].mean()),
        "median_return": float(np.median(ret)),
        "ared_pct": float(m["ared_pct"]),  # type: ignore[arg-type]
        "acc_pi6_pct": float(m["acc_pi6_pct"]),  # type: ignore[arg-type]
        "mederr_deg": float(m["mederr_deg"]),  # type: ignore[arg-type]
    }


def main(argv: list[str] | None = None) -> int:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    import kalpose_env  # registers KalPoseResidual-v0
    from kalpose_env.rl_wrappers import residual_estimates
    from kalpose_env.windows import scenario_windows

    args = parse_args(argv)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    train_ds = scenario_windows(args.scenario, "subtrain")
    val_ds = scenario_windows(args.scenario, "subval")
    curve_ds = val_ds.spread(args.curve_windows)

    def zero(obs: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        return np.zeros((len(obs), 4), np.float32)

    raw_curve = scores(residual_estimates(zero, curve_ds), curve_ds)
    venv = make_vec_env(
        kalpose_env.RESIDUAL_ENV_ID,
        n_envs=args.n_envs,
        seed=args.seed,
        env_kwargs={
            "dataset": train_ds,
            "sampling": "random",
            "shards": args.n_envs,
            "relative_reward": True,
        },
    )
    venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=0.0)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        learning_rate=args.lr,
        gamma=0.0,
        gae_lambda=1.0,
        seed=args.seed,
        policy_kwargs={"net_arch": [args.hidden, args.hidden], "log_std_init": args.log_std_init},
        device="cpu",
        verbose=0,
    )

    def policy(m: Any) -> Any:
        return lambda obs: m.predict(obs, deterministic=True)[0]

    curve: list[dict[str, float]] = []

    class Curve(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.next = 0

        def _on_step(self) -> bool:
            if self.num_timesteps >= self.next:
                s = scores(residual_estimates(policy(self.model), curve_ds), curve_ds)
                train_ret = [e["r"] for e in (self.model.ep_info_buffer or [])]
                curve.append(
                    {
                        "env_steps": float(self.num_timesteps),
                        **s,
                        "train_relative_return": float(np.mean(train_ret)) if train_ret else float("nan"),
                    }
                )
                print(
                    f"{self.num_timesteps:>8} steps: subval[{curve_ds.n_windows}] return "
                    f"{s['mean_return']:8.2f} (raw {raw_curve['mean_return']:.2f}), "
                    f"ARED {s['ared_pct']:.2f} % (raw {raw_curve['ared_pct']:.2f}), "
                    f"{time.perf_counter() - t_start:.0f} s",
                    flush=True,
                )
                self.next += args.curve_every
            return True

    t_train = time.perf_counter()
    model.learn(total_timesteps=args.steps, callback=Curve())
    train_s = time.perf_counter() - t_train
    final_curve = scores(residual_estimates(policy(model), curve_ds), curve_ds)
    curve.append(
        {"env_steps": float(model.num_timesteps), **final_curve, "train_relative_return": float("nan")}
    )
    ppo = scores(residual_estimates(policy(model), val_ds), val_ds)
    raw = scores(residual_estimates(zero, val_ds), val_ds)
    result = {
        "args": asdict(args),
        "n_train_windows": train_ds.n_windows,
        "n_eval_windows": val_ds.n_windows,
        "env_steps": int(model.num_timesteps),
        "train_wall_s": train_s,
        "total_wall_s": time.perf_counter() - t_start,
        "ppo": ppo,
        "raw": raw,
        "raw_curve": raw_curve,
        "curve": curve,
    }
    out = ROOT / args.out
    from kalpose_env.atomic import atomic_write_bytes, atomic_write_json

    atomic_write_json(out, result)
    fig = learning_curve_figure(curve, raw_curve, curve_ds.n_windows, args)
    atomic_write_bytes(ROOT / args.figure, fig)
    print(
        f"\nSB3 PPO from scratch on {kalpose_env.RESIDUAL_ENV_ID} ({args.scenario}), "
        f"{result['env_steps']:,} env steps in {train_s:.0f} s; final policy on all "
        f"{val_ds.n_windows} subval windows:\n"
    )
    print("| | mean return | mean return (windows with a detection) | ARED % | Acc(π/6) % | Mederr ° |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, s in (("raw", raw), ("PPO", ppo)):
        print(
            f"| {name} | {s['mean_return']:.2f} | {s['mean_return_seen']:.2f} | {s['ared_pct']:.2f} | "
            f"{s['acc_pi6_pct']:.2f} | {s['mederr_deg']:.2f} |"
        )
    print(
        f"\nPPO − raw: return {ppo['mean_return'] - raw['mean_return']:+.2f} per episode "
        f"({100 * (ppo['mean_return'] / raw['mean_return'] - 1):+.1f} % loss), ARED "
        f"{ppo['ared_pct'] - raw['ared_pct']:+.2f} points; wrote {out} and {ROOT / args.figure}"
    )
    return 0


def learning_curve_figure(
    curve: list[dict[str, float]], raw: dict[str, float], n_windows: int, args: Args
) -> bytes:
    """Two panels against env steps: mean episode return (higher is better) and ARED (lower is
    better) of the deterministic policy on the curve windows, raw as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    x = np.array([c["env_steps"] for c in curve])
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.4))
    for ax, key, label, better in (
        (axes[0], "mean_return", "mean episode return", "higher is better"),
        (axes[1], "ared_pct", "ARED % (detected frames)", "lower is better"),
    ):
        ax.plot(x, [c[key] for c in curve], "o-", color="#1f77b4", ms=3, label="PPO, deterministic policy")
        ax.axhline(raw[key], color="#d62728", ls="--", lw=1.2, label="raw (the action 0)")
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v / 1000:.0f}k"))
        ax.set_ylabel(f"{label} — {better}")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2, fontsize=8, frameon=False)
    fig.suptitle(
        f"SB3 PPO from scratch on KalPoseResidual-v0 ({args.scenario}), "
        f"{n_windows} subval windows, seed {args.seed}"
    )
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


if __name__ == "__main__":
    sys.exit(main())
