"""``kalpose train-fused``: train ``deepkalpose-fused`` (:mod:`train.fused`) for one or more seeds."""

from __future__ import annotations

import argparse
import shlex
from typing import Any

from train.cli_args import (
    int_list,
    non_negative_float,
    non_negative_int,
    output_dir,
    positive_float,
    positive_int,
)
from train.commands import command_help


def _scenarios() -> list[str]:
    from kalpose_env.scenarios import SCENARIOS

    return [s for s, sc in SCENARIOS.items() if sc.detector != "file"]


def command_line(ns: argparse.Namespace, out: Any) -> str:
    """The command, every option spelled out, that reproduces this training (kept in the checkpoint)."""
    argv = ["kalpose", "train-fused", "--scenario", ns.scenario, "--seeds", ",".join(map(str, ns.seeds))]
    opts = ("epochs", "batch_size", "lr", "filter_weight", "hidden", "max_windows", "loss", "yaw_weight")
    for opt in (*opts, "missed_weight", "threads"):
        argv += ["--" + opt.replace("_", "-"), str(getattr(ns, opt))]
    argv += ["--out", str(out)] + (["--ship"] if ns.ship else [])
    return shlex.join(argv)


def _train_fused_cmd(ns: argparse.Namespace) -> int:
    import torch  # here, not at the top: the parser (kalpose --help) imports no torch

    from train.fused import FusedTrainConfig, train_seeds

    torch.set_num_threads(ns.threads)
    if ns.loss is None:
        ns.loss = "mse" if ns.scenario == "linear-gaussian" else "ared"
    cfg = FusedTrainConfig(
        scenario=ns.scenario,
        epochs=ns.epochs,
        batch_size=ns.batch_size,
        lr=ns.lr,
        filter_weight=ns.filter_weight,
        hidden=ns.hidden,
        max_windows=ns.max_windows,
        loss=ns.loss,
        yaw_weight=ns.yaw_weight,
        missed_weight=ns.missed_weight,
    )
    out = ns.out or output_dir(f"runs/fused/{ns.scenario}")
    for p in train_seeds(cfg, list(ns.seeds), out, do_ship=ns.ship, command=command_line(ns, out)):
        print(f"wrote {p}")
    return 0


def add_fused_cli(subparsers: Any) -> None:
    """Add ``train-fused`` to the ``kalpose`` command line."""
    from train.fused import FusedTrainConfig

    d = FusedTrainConfig()
    t = subparsers.add_parser(
        "train-fused",
        help=command_help("train-fused"),
        description="Writes OUT/seedK/fused.{json,safetensors} per training seed "
        "(score it with `kalpose compare --weights OUT/seedK --agents deepkalpose-fused`).",
    )
    t.add_argument(
        "--scenario", default=d.scenario, choices=_scenarios(), help="scenario whose subtrain is used"
    )
    t.add_argument("--seeds", type=int_list, default=(0,), help="training seeds, comma-separated")
    t.add_argument("--epochs", type=positive_int, default=d.epochs, help="epochs (fresh detector noise each)")
    t.add_argument("--batch-size", type=positive_int, default=d.batch_size, help="windows per step")
    t.add_argument("--lr", type=positive_float, default=d.lr, help="peak AdamW learning rate (cosine decay)")
    t.add_argument(
        "--filter-weight",
        type=non_negative_float,
        default=d.filter_weight,
        help="λ_f of the forward pass's MSE",
    )
    t.add_argument("--hidden", type=positive_int, default=d.hidden, help="GRU width")
    t.add_argument(
        "--max-windows",
        type=non_negative_int,
        default=d.max_windows,
        help="training windows per epoch (0: all)",
    )
    t.add_argument(
        "--loss",
        choices=("mse", "ared"),
        default=None,
        help="mse (the metric on linear-gaussian) or ared (ARED + λ_ψ |Δψ|); "
        "default: mse on linear-gaussian, ared elsewhere",
    )
    t.add_argument("--yaw-weight", type=non_negative_float, default=d.yaw_weight, help="λ_ψ of the ared loss")
    t.add_argument(
        "--missed-weight",
        type=non_negative_float,
        default=d.missed_weight,
        help="ared loss weight of missed frames",
    )
    t.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    t.add_argument("--out", type=output_dir, default=None, help="run directory; default runs/fused/SCENARIO")
    t.add_argument("--ship", action="store_true", help="also write each seed's weights into agents/weights/")
    t.set_defaults(func=_train_fused_cmd)
