"""``kalpose train-hybrid``: train ``hybrid-rts`` (:mod:`train.hybrid`) for one or more training seeds."""

from __future__ import annotations

import argparse
from typing import Any

from train.cli_args import int_list, non_negative_float, output_dir, positive_float, positive_int
from train.commands import command_help


def _scenarios() -> list[str]:
    from kalpose_env.scenarios import SCENARIOS

    return [s for s, sc in SCENARIOS.items() if sc.source != "linear-gaussian"]


def _train_hybrid_cmd(ns: argparse.Namespace) -> int:
    import torch  # here, not at the top: the parser (kalpose --help) imports no torch

    from train.hybrid import HybridTrainConfig, train_seeds

    torch.set_num_threads(ns.threads)
    cfg = HybridTrainConfig(
        scenario=ns.scenario,
        draws=ns.draws,
        epochs=ns.epochs,
        batch_size=ns.batch_size,
        lr=ns.lr,
        yaw_weight=ns.yaw_weight,
        missed_weight=ns.missed_weight,
        hidden=ns.hidden,
        detections=ns.detections,
    )
    out = ns.out or output_dir(f"runs/hybrid/{ns.scenario}")
    for p in train_seeds(cfg, list(ns.seeds), out, do_ship=ns.ship):
        print(f"wrote {p}")
    return 0


def add_hybrid_cli(subparsers: Any) -> None:
    """Add ``train-hybrid`` and ``train-hybrid-noise`` to the ``kalpose`` command line."""
    from train.hybrid import HybridTrainConfig

    d = HybridTrainConfig()
    t = subparsers.add_parser(
        "train-hybrid",
        help=command_help("train-hybrid"),
        description="Writes OUT/seedK/hybrid-rts.{json,safetensors} per training seed "
        "(score it with `kalpose compare --weights OUT/seedK --agents hybrid-rts`).",
    )
    t.add_argument(
        "--scenario", default=d.scenario, choices=_scenarios(), help="scenario whose subtrain is used"
    )
    t.add_argument("--seeds", type=int_list, default=(0,), help="training seeds, comma-separated")
    t.add_argument(
        "--draws", type=positive_int, default=d.draws, help="detector-noise draws (simulated detectors)"
    )
    t.add_argument("--epochs", type=positive_int, default=d.epochs, help="epochs (one draw each)")
    t.add_argument("--batch-size", type=positive_int, default=d.batch_size, help="windows per step")
    t.add_argument("--lr", type=positive_float, default=d.lr, help="peak AdamW learning rate (cosine decay)")
    t.add_argument(
        "--yaw-weight", type=non_negative_float, default=d.yaw_weight, help="λ of the wrapped-L1 yaw term"
    )
    t.add_argument(
        "--missed-weight",
        type=non_negative_float,
        default=d.missed_weight,
        help="loss weight of missed frames",
    )
    t.add_argument("--hidden", type=positive_int, default=d.hidden, help="GRU width")
    t.add_argument("--detections", default=None, help="detections directory (file-detector scenarios)")
    t.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    t.add_argument("--out", type=output_dir, default=None, help="run directory; default runs/hybrid/SCENARIO")
    t.add_argument("--ship", action="store_true", help="copy each seed's weights into agents/weights/")
    t.set_defaults(func=_train_hybrid_cmd)

    from train.hybrid_noise import NoiseTrainConfig

    dn = NoiseTrainConfig()
    n = subparsers.add_parser(
        "train-hybrid-noise",
        help=command_help("train-hybrid-noise"),
        description="Writes OUT/seedK/hybrid-rts-noise.{json,safetensors} per training seed "
        "(score it with `kalpose compare --weights OUT/seedK --agents hybrid-rts-noise`).",
    )
    n.add_argument(
        "--scenario", default=dn.scenario, choices=_scenarios(), help="scenario whose subtrain is used"
    )
    n.add_argument("--seeds", type=int_list, default=(0,), help="training seeds, comma-separated")
    n.add_argument(
        "--draws", type=positive_int, default=dn.draws, help="detector-noise draws (simulated detectors)"
    )
    n.add_argument("--epochs", type=positive_int, default=dn.epochs, help="epochs (one draw each)")
    n.add_argument("--batch-size", type=positive_int, default=dn.batch_size, help="windows per step")
    n.add_argument("--lr", type=positive_float, default=dn.lr, help="peak AdamW learning rate (cosine decay)")
    n.add_argument("--hidden", type=positive_int, default=dn.hidden, help="GRU width")
    n.add_argument(
        "--no-score", action="store_true", help="do not feed the detector's confidence to the network"
    )
    n.add_argument("--detections", default=None, help="detections directory (file-detector scenarios)")
    n.add_argument("--threads", type=positive_int, default=1, help="torch threads")
    n.add_argument(
        "--out", type=output_dir, default=None, help="run directory; default runs/hybrid-noise/SCENARIO"
    )
    n.add_argument("--ship", action="store_true", help="copy each seed's weights into agents/weights/")
    n.set_defaults(func=_train_noise_cmd)


def _train_noise_cmd(ns: argparse.Namespace) -> int:
    import torch  # here, not at the top: the parser (kalpose --help) imports no torch

    from train.hybrid_noise import NoiseTrainConfig, train_seeds

    torch.set_num_threads(ns.threads)
    cfg = NoiseTrainConfig(
        scenario=ns.scenario,
        draws=ns.draws,
        epochs=ns.epochs,
        batch_size=ns.batch_size,
        lr=ns.lr,
        hidden=ns.hidden,
        detections=ns.detections,
        score=not ns.no_score,
    )
    out = ns.out or output_dir(f"runs/hybrid-noise/{ns.scenario}")
    for p in train_seeds(cfg, list(ns.seeds), out, do_ship=ns.ship):
        print(f"wrote {p}")
    return 0
