"""Command-line wiring of ``kalpose train`` and ``kalpose ship-weights`` (and ``python -m train.supervised``).

Each subcommand is an argparse parser whose defaults come from :class:`~train.supervised.TrainArgs`,
a handler that turns the parsed namespace into ``TrainArgs`` (:func:`args_from_namespace`) and
calls the trainer, and the lines it prints. The trainer (:mod:`train.supervised`) knows nothing of
argparse; this module imports it, never the reverse.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from train.supervised import ALL_ROLES, TrainArgs, distributed, run_launched, ship_weights


def _parse_set(items: Sequence[str] | None) -> tuple[tuple[str, Any], ...]:
    out: list[tuple[str, Any]] = []
    for item in items or ():
        if "=" not in item:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            val: Any = json.loads(v)
        except json.JSONDecodeError:
            val = v
        out.append((k.strip(), val))
    return tuple(out)


def _parse_roles(text: str) -> tuple[str, ...]:
    if text.strip() == "all":
        return ALL_ROLES
    return tuple(r.strip() for r in text.split(",") if r.strip())


def args_from_namespace(ns: argparse.Namespace) -> TrainArgs:
    """The :class:`~train.supervised.TrainArgs` of a parsed ``kalpose train`` command line."""
    return TrainArgs(
        scenario=ns.scenario,
        roles=_parse_roles(ns.roles),
        iterations=ns.iterations,
        batch_size=ns.batch_size,
        lr=ns.lr,
        weight_decay=ns.weight_decay,
        clip=ns.clip,
        window=ns.window,
        val_fraction=ns.val_fraction,
        val_every=ns.val_every,
        save_every=ns.save_every,
        seed=ns.seed,
        data_seed=ns.data_seed,
        out=ns.out,
        resume=ns.resume,
        jobs=ns.jobs,
        threads=ns.threads,
        edlkf=_parse_set(ns.set),
        cob_iterations=ns.cob_iterations,
        cob_per=ns.cob_per,
        ship=ns.ship,
        progress=not ns.no_progress,
        max_windows=ns.max_windows,
        n_tracks=ns.n_tracks,
        detections=ns.detections,
        sequences=tuple(ns.sequences) if ns.sequences else None,
        val_sequences=tuple(ns.val_sequences) if ns.val_sequences else None,
        kitti_root=ns.kitti_root,
        loss_frames=ns.loss_frames,
    )


def _train_cmd(ns: argparse.Namespace) -> int:
    args = args_from_namespace(ns)
    summary = run_launched(args)
    if distributed()[0] == 0:
        for role, res in summary["roles"].items():
            print(
                f"{role:>18}: best val loss {res['best_val']:.4f} at iteration {res['best_iteration']} "
                f"({res['seconds']:.0f} s)"
            )
        print(f"total {summary['seconds']:.0f} s; run directory {args.run_dir()}")
        for p in summary.get("shipped", []):
            print(f"shipped {p}")
    return 0


def _ship_cmd(ns: argparse.Namespace) -> int:
    for p in ship_weights(ns.run, ns.scenario, _parse_roles(ns.roles)):
        print(f"shipped {p}")
    return 0


def add_cli(subparsers: Any) -> None:
    """Add ``train`` and ``ship-weights`` to the ``kalpose`` command line."""
    d = TrainArgs()
    t = subparsers.add_parser("train", help="train the EDLKF branches and the learned COB (DeepKalPose)")
    t.add_argument("--scenario", default=d.scenario, help="synthetic-mono, kitti-mono, linear-gaussian …")
    t.add_argument(
        "--roles", default=",".join(d.roles), help=f"comma-separated from {', '.join(ALL_ROLES)}, or all"
    )
    t.add_argument("--iterations", type=int, default=d.iterations)
    t.add_argument("--batch-size", type=int, default=d.batch_size)
    t.add_argument("--lr", type=float, default=d.lr)
    t.add_argument("--weight-decay", type=float, default=d.weight_decay)
    t.add_argument("--clip", type=float, default=d.clip)
    t.add_argument("--window", type=int, default=d.window)
    t.add_argument("--val-fraction", type=float, default=d.val_fraction)
    t.add_argument("--val-every", type=int, default=d.val_every)
    t.add_argument("--save-every", type=int, default=d.save_every)
    t.add_argument("--seed", type=int, default=d.seed)
    t.add_argument("--data-seed", type=int, default=d.data_seed)
    t.add_argument("--out", default=None, help="run directory (default runs/train/SCENARIO)")
    t.add_argument("--resume", action="store_true", help="continue from ROLE.state checkpoints")
    t.add_argument("--jobs", type=int, default=d.jobs, help="roles trained in parallel processes")
    t.add_argument("--threads", type=int, default=d.threads, help="torch threads per process (≤ 2)")
    t.add_argument(
        "--set", nargs="*", default=None, help="EDLKF config overrides, e.g. init=first missed=skip"
    )
    t.add_argument("--cob-iterations", type=int, default=d.cob_iterations)
    t.add_argument("--cob-per", default=d.cob_per, help="learned COB weights per frame or window")
    t.add_argument("--ship", action="store_true", help="copy the best weights into agents/weights/")
    t.add_argument("--no-progress", action="store_true")
    t.add_argument("--max-windows", type=int, default=None)
    t.add_argument("--n-tracks", type=int, default=None, help="linear-gaussian tracks per split")
    t.add_argument(
        "--detections",
        default=None,
        help="directory of KITTI tracking result files (NNNN.txt) to train on: kitti-file needs it, "
        "kitti-pointrcnn reads its own by default",
    )
    t.add_argument(
        "--sequences", type=int, nargs="+", default=None, help="training sequences; default: subtrain"
    )
    t.add_argument(
        "--val-sequences",
        type=int,
        nargs="+",
        default=None,
        help="validate on these sequences, held out of training; default: --val-fraction of the tracks",
    )
    t.add_argument("--kitti-root", default=None, help="KITTI tracking root (or KALPOSE_KITTI_ROOT)")
    t.add_argument(
        "--loss-frames",
        default=d.loss_frames,
        choices=("all", "detected"),
        help="frames the loss averages over: all (paper) or detected (what the protocol scores)",
    )
    t.set_defaults(func=_train_cmd)
    s = subparsers.add_parser("ship-weights", help="copy a training run's best weights into agents/weights/")
    s.add_argument("--run", required=True, help="training run directory")
    s.add_argument("--scenario", required=True)
    s.add_argument("--roles", default="all")
    s.set_defaults(func=_ship_cmd)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m train.supervised …`` (what torchrun launches): the ``train`` subcommand's options."""
    p = argparse.ArgumentParser(prog="python -m train.supervised")
    sub = p.add_subparsers(dest="command")
    add_cli(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("train", "ship-weights"):
        argv = ["train", *argv]
    ns = p.parse_args(argv)
    return int(ns.func(ns))
