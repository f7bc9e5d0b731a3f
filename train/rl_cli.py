"""Command-line wiring of the RL trainers: ``kalpose tune-rl`` and ``kalpose finetune-rl``.

Each subcommand is an argparse parser whose defaults come from the trainer's dataclass
(:class:`~train.rl_common.Args`, :class:`~train.rl_finetune.FinetuneArgs`), and a handler that
loops over ``all`` / ``both``, builds the dataclass, runs the trainer (:func:`train.rl_tune.run`,
:func:`train.rl_finetune.finetune`) and prints one line per run. The trainers know nothing of
argparse; this module imports them, never the reverse.
"""

from __future__ import annotations

import argparse
from typing import Any

from kalpose_env.metrics import REWARDS
from kalpose_env.scenarios import SCENARIOS
from train.cli_args import non_negative_int, output_dir, positive_float, positive_int
from train.commands import command_help
from train.rl_common import ALGO_NAMES, SHIPPED_SCENARIOS, Args
from train.rl_finetune_args import ROLES, FinetuneArgs
from train.rl_tune import run


def _tune_cmd(ns: argparse.Namespace) -> int:
    algos = ALGO_NAMES if ns.algo == "all" else (ns.algo,)
    scenarios = SHIPPED_SCENARIOS if ns.scenario == "all" else (ns.scenario,)
    for algo in algos:
        for scenario in scenarios:
            args = Args(
                algo=algo,
                scenario=scenario,
                steps=ns.steps,
                seed=ns.seed,
                out=str(ns.out),
                n_envs=ns.n_envs,
                action_scale=ns.action_scale,
                flip_gate=ns.flip_gate,
                rnn=ns.rnn,
                relative_reward=not ns.raw_reward,
                reward=ns.reward,
                progress=not ns.no_progress,
            )
            s = run(args)
            print(
                f"{algo} on {scenario}: {s['env_steps']} env steps in {s['wall_s']:.1f} s; "
                f"subtrain eval loss {s['best_eval_loss']:.4f} (saved, step {s['best_env_steps']}; "
                f"final {s['final_eval_loss']:.4f}; base kf-cv-tuned {s['base_eval_loss']:.4f}); "
                f"wrote {args.out}/{s['model']}"
            )
    return 0


def add_tune_cli(subparsers: Any) -> None:
    """Add the ``tune-rl`` subcommand to ``kalpose``'s subparsers."""
    d = Args()
    p = subparsers.add_parser("tune-rl", help=command_help("tune-rl"))
    algos = [*ALGO_NAMES, "all"]
    p.add_argument("--algo", default=d.algo, choices=algos, help="ppo, recurrent-ppo, torchrl-ppo or all")
    p.add_argument(
        "--scenario",
        default=d.scenario,
        choices=[*SCENARIOS, "all"],
        help=f"windows to train on; all: {' and '.join(SHIPPED_SCENARIOS)}",
    )
    p.add_argument("--steps", type=positive_int, default=d.steps, help="environment steps")
    p.add_argument("--seed", type=non_negative_int, default=d.seed, help="policy and sampling seed")
    p.add_argument(
        "--out",
        type=output_dir,
        default=d.out,
        help="output directory (agents/rl_models for the shipped ones)",
    )
    p.add_argument("--n-envs", type=positive_int, default=d.n_envs, help="parallel environments")
    p.add_argument(
        "--action-scale",
        type=positive_float,
        default=d.action_scale,
        help="a noise std is scaled by exp(action-scale × action)",
    )
    p.add_argument("--flip-gate", action="store_true", help="let the policy move the heading-flip gate")
    p.add_argument("--rnn", default=d.rnn, choices=["gru", "lstm"], help="torchrl-ppo actor cell")
    p.add_argument("--raw-reward", action="store_true", help="train on the raw KalPose-v0 reward")
    p.add_argument(
        "--reward",
        default=d.reward,
        choices=list(REWARDS),
        help="KalPose-v0 reward: paper (default), iou3d (3D IoU > 0.7 hit), acc (yaw + 5%% translation hit)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_tune_cmd)


def _finetune_cmd(ns: argparse.Namespace) -> int:
    from train.rl_finetune import finetune  # torch: imported when the command runs, not to build the parser

    roles = ROLES if ns.role == "both" else (ns.role,)
    for role in roles:
        args = FinetuneArgs(
            scenario=ns.scenario,
            role=role,
            train_seed=ns.train_seed,
            seed=ns.seed,
            steps=ns.steps,
            n_envs=ns.n_envs,
            lr=ns.lr,
            episodes_per_env=ns.episodes_per_env,
            minibatch_episodes=ns.minibatch_episodes,
            n_epochs=ns.n_epochs,
            critic_warmup=ns.critic_warmup,
            eval_every=ns.eval_every,
            out=str(ns.out),
            ship=ns.ship,
            reward=ns.reward,
            progress=not ns.no_progress,
        )
        if ns.init_std is not None:
            args.init_std = tuple(float(v) for v in ns.init_std)  # type: ignore[assignment]
        s = finetune(args)
        verdict = (
            f"improved at {s['best_env_steps']} env steps"
            if s["improved"]
            else "no improvement: kept the supervised weights"
        )
        print(
            f"{role} on {args.scenario}: {s['env_steps']} env steps in {s['wall_s']:.0f} s; "
            f"held-out val loss supervised {s['val_loss_supervised']:.4f} → final "
            f"{s['val_loss_final']:.4f}, best {s['val_loss_best']:.4f} ({verdict}); wrote {args.out}"
        )
    return 0


def add_finetune_cli(subparsers: Any) -> None:
    """Add ``finetune-rl`` to ``kalpose``'s subparsers."""
    d = FinetuneArgs()
    p = subparsers.add_parser("finetune-rl", help=command_help("finetune-rl"))
    p.add_argument("--scenario", default=d.scenario, choices=list(SCENARIOS), help="windows to train on")
    p.add_argument("--role", default=d.role, choices=[*ROLES, "both"], help="EDLKF branch to fine-tune")
    p.add_argument(
        "--train-seed", type=non_negative_int, default=d.train_seed, help="shipped supervised seed to start"
    )
    p.add_argument("--seed", type=non_negative_int, default=d.seed, help="policy and sampling seed")
    p.add_argument("--steps", type=positive_int, default=d.steps, help="environment steps (frames)")
    p.add_argument("--n-envs", type=positive_int, default=d.n_envs, help="parallel environments")
    p.add_argument("--lr", type=positive_float, default=d.lr, help="EDLKF learning rate")
    p.add_argument(
        "--episodes-per-env", type=positive_int, default=d.episodes_per_env, help="episodes per env per batch"
    )
    p.add_argument(
        "--minibatch-episodes", type=positive_int, default=d.minibatch_episodes, help="episodes per minibatch"
    )
    p.add_argument("--n-epochs", type=positive_int, default=d.n_epochs, help="PPO epochs per batch")
    p.add_argument(
        "--critic-warmup", type=non_negative_int, default=d.critic_warmup, help="critic-only batches first"
    )
    p.add_argument(
        "--eval-every", type=positive_int, default=d.eval_every, help="frames between held-out evaluations"
    )
    p.add_argument("--out", type=output_dir, default=d.out, help="output directory")
    p.add_argument("--ship", action="store_true", help="copy to agents/weights/SCENARIO_ROLE-rl[-REWARD].*")
    p.add_argument(
        "--reward",
        default=d.reward,
        choices=list(REWARDS),
        help="KalPose-v0 reward: paper (default; ROLE-rl), iou3d or acc (ROLE-rl-iou3d, ROLE-rl-acc)",
    )
    p.add_argument(
        "--init-std",
        type=positive_float,
        nargs=4,
        default=None,
        metavar=("X", "Y", "Z", "YAW"),
        help=f"initial σ of the Gaussian actor (m, m, m, rad; default {' '.join(map(str, d.init_std))})",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_finetune_cmd)
