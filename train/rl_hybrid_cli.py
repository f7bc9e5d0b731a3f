"""``kalpose finetune-rl-hybrid``: RL fine-tuning of ``hybrid-rts`` on a hit-or-miss reward
(:mod:`train.rl_hybrid`) for one or more training seeds."""

from __future__ import annotations

import argparse
from typing import Any

from train.cli_args import int_list, output_dir, positive_float, positive_int
from train.commands import command_help


def _scenarios() -> list[str]:
    from kalpose_env.scenarios import SCENARIOS

    return [s for s, sc in SCENARIOS.items() if sc.source != "linear-gaussian"]


def _cmd(ns: argparse.Namespace) -> int:
    import torch  # here, not at the top: the parser (kalpose --help) imports no torch

    from train.rl_hybrid import RLHybridConfig, finetune_seeds

    torch.set_num_threads(ns.threads)
    cfg = RLHybridConfig(
        scenario=ns.scenario,
        reward=ns.reward,
        iterations=ns.iterations,
        windows_per_iter=ns.windows_per_iter,
        samples=ns.samples,
        ppo_epochs=ns.ppo_epochs,
        minibatch=ns.minibatch,
        lr=ns.lr,
        std_lr=ns.std_lr,
        learn_std=ns.learn_std,
        init_std=tuple(ns.init_std),  # type: ignore[arg-type]
        clip=ns.clip,
        draws=ns.draws,
        start=None if ns.start is None else str(ns.start),
        detections=ns.detections,
    )
    out = ns.out or output_dir(f"runs/rl-hybrid/{ns.scenario}")
    for p in finetune_seeds(cfg, list(ns.seeds), out, do_ship=ns.ship):
        print(f"wrote {p}")
    return 0


def _two_or_more(text: str) -> int:
    value = positive_int(text)
    if value < 2:
        raise argparse.ArgumentTypeError(f"must be an integer >= 2, got {text!r}")
    return value


def _clip(text: str) -> float:
    value = positive_float(text)
    if value >= 1.0:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), got {text!r}")
    return value


def add_rl_hybrid_cli(subparsers: Any) -> None:
    """Add ``finetune-rl-hybrid`` to the ``kalpose`` command line."""
    from agents.hybrid.rl import RL_REWARDS
    from train.rl_hybrid import RLHybridConfig

    d = RLHybridConfig()
    p = subparsers.add_parser(
        "finetune-rl-hybrid",
        help=command_help("finetune-rl-hybrid"),
        description="Writes OUT/seedK/hybrid-rts-rl-REWARD.{json,safetensors,log.csv} per training seed, "
        "starting from the shipped hybrid-rts weights of seed K (score it with `kalpose compare "
        "--weights OUT/seedK --agents hybrid-rts-rl-iou3d`).",
    )
    p.add_argument(
        "--scenario", default=d.scenario, choices=_scenarios(), help="scenario whose subtrain is used"
    )
    p.add_argument("--reward", default=d.reward, choices=list(RL_REWARDS), help="iou3d (3D IoU > 0.7) or acc")
    p.add_argument(
        "--seeds", type=int_list, default=(0,), help="training seeds (and start seeds), comma-separated"
    )
    p.add_argument("--iterations", type=positive_int, default=d.iterations, help="PPO iterations (batches)")
    p.add_argument(
        "--windows-per-iter", type=positive_int, default=d.windows_per_iter, help="windows per batch"
    )
    p.add_argument(
        "--samples", type=_two_or_more, default=d.samples, help="actions sampled per window (K >= 2)"
    )
    p.add_argument("--ppo-epochs", type=positive_int, default=d.ppo_epochs, help="PPO passes per batch")
    p.add_argument("--minibatch", type=positive_int, default=d.minibatch, help="windows per PPO step")
    p.add_argument("--lr", type=positive_float, default=d.lr, help="Adam learning rate of the network")
    p.add_argument("--std-lr", type=positive_float, default=d.std_lr, help="Adam learning rate of log σ")
    p.add_argument("--learn-std", action="store_true", help="learn σ too (default: fixed at --init-std)")
    p.add_argument(
        "--init-std",
        type=positive_float,
        nargs=4,
        default=list(d.init_std),
        metavar=("X", "Y", "Z", "YAW"),
        help="initial σ in the network's units (a position unit is 0.05 × depth m, a yaw unit 0.2 rad)",
    )
    p.add_argument("--clip", type=_clip, default=d.clip, help="PPO clip ε")
    p.add_argument("--draws", type=positive_int, default=d.draws, help="detector-noise draws")
    p.add_argument("--start", type=str, default=None, help="start checkpoint (default: shipped hybrid-rts)")
    p.add_argument("--detections", default=None, help="detections directory (file-detector scenarios)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    p.add_argument(
        "--out", type=output_dir, default=None, help="run directory; default runs/rl-hybrid/SCENARIO"
    )
    p.add_argument(
        "--ship", action="store_true", help="copy each seed's weights and curve into agents/weights/"
    )
    p.set_defaults(func=_cmd)
