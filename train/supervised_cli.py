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
from typing import Any, Final

from agents.edlkf import GAINS, INITS, MISSED
from train.cli_args import (
    KalposeParser,
    existing_dir,
    int_at_least,
    non_negative_float,
    non_negative_int,
    open_fraction,
    output_dir,
    positive_float,
    positive_int,
    run_main,
)
from train.commands import command_help
from train.supervised import ALL_ROLES, TrainArgs, distributed, run_launched, ship_weights
from train.supervised.config import COB_DATA, KNOWN_ROLES, LOSSES, LR_SCHEDULES, RECIPES, SELECTIONS


def unit_fraction(text: str) -> float:
    """A number in [0, 1]."""
    value = non_negative_float(text)
    if value > 1.0:
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {text!r}")
    return value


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


def _parse_roles(text: str | tuple[str, ...]) -> tuple[str, ...]:
    if isinstance(text, tuple):
        return text
    if text.strip() == "all":
        return ALL_ROLES
    return tuple(r.strip() for r in text.split(",") if r.strip())


def role_list(text: str) -> tuple[str, ...]:
    """``--roles``: comma-separated roles of :data:`~train.supervised.ALL_ROLES`, or ``all``."""
    roles = _parse_roles(text)
    if not roles:
        raise argparse.ArgumentTypeError(f"needs at least one role, got {text!r}")
    unknown = [r for r in roles if r not in KNOWN_ROLES]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown role(s) {', '.join(unknown)}; valid: {', '.join(KNOWN_ROLES)}, all"
        )
    return roles


def set_item(text: str) -> str:
    """One ``--set KEY=VALUE`` item (checked for the ``=``; the key is checked by the EDLKF config)."""
    if "=" not in text or not text.split("=", 1)[0].strip():
        raise argparse.ArgumentTypeError(f"expects KEY=VALUE, got {text!r}")
    return text


def thread_count(text: str) -> int:
    """``--threads``: 1 or 2 (the machines have two cores)."""
    value = positive_int(text)
    if value > 2:
        raise argparse.ArgumentTypeError(f"must be 1 or 2 (torch threads per process), got {text!r}")
    return value


def _scenarios() -> list[str]:
    from kalpose_env.scenarios import SCENARIOS

    return list(SCENARIOS)


#: ``kalpose train`` options that default to the recipe's value (None = not given): TrainArgs field
#: → namespace attribute.
RECIPE_OPTIONS: Final[dict[str, str]] = {
    "iterations": "iterations",
    "lr": "lr",
    "loss": "loss",
    "lr_schedule": "lr_schedule",
    "warmup": "warmup",
    "lr_final": "lr_final",
    "fresh_data": "fresh_data",
    "select": "select",
    "cob_data": "cob_data",
}
#: ``kalpose train`` options that are EDLKF config switches (added after the recipe's, before --set).
EDLKF_OPTIONS: Final[tuple[str, ...]] = ("init", "gain", "gain_bound", "missed")


def args_from_namespace(ns: argparse.Namespace) -> TrainArgs:
    """The :class:`~train.supervised.TrainArgs` of a parsed ``kalpose train`` command line: the
    ``--recipe``'s fields, under the options given (an option left out takes the recipe's value)."""
    given = {f: getattr(ns, a) for f, a in RECIPE_OPTIONS.items() if getattr(ns, a, None) is not None}
    switches = tuple((k, getattr(ns, k)) for k in EDLKF_OPTIONS if getattr(ns, k, None) is not None)
    return TrainArgs.from_recipe(
        getattr(ns, "recipe", "paper"),
        **given,
        scenario=ns.scenario,
        roles=_parse_roles(ns.roles),
        batch_size=ns.batch_size,
        weight_decay=ns.weight_decay,
        clip=ns.clip,
        window=ns.window,
        val_fraction=ns.val_fraction,
        val_every=ns.val_every,
        save_every=ns.save_every,
        seed=ns.seed,
        data_seed=ns.data_seed,
        out=None if ns.out is None else str(ns.out),
        resume=ns.resume,
        jobs=ns.jobs,
        threads=ns.threads,
        edlkf=(*switches, *_parse_set(ns.set)),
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


def refuse_existing_run(args: TrainArgs) -> None:
    """A new training run (no ``--resume``) must not write into a folder that already holds one:
    its new forward branch would sit beside the old backward branch and COB, a mix no single run
    made. ``ValueError`` naming the folder and what is in it; ``--resume`` continues such a run."""
    run = args.run_dir()
    if args.resume or not run.is_dir():
        return
    held = sorted(p.name for p in run.iterdir())
    if held:
        shown = ", ".join(held[:5]) + (f", … ({len(held)} entries)" if len(held) > 5 else "")
        raise ValueError(
            f"--out {run} is not empty ({shown}): a new run there would mix with what is there; add "
            "--resume to continue the run in it, or give a new (or empty) --out"
        )


def _train_cmd(ns: argparse.Namespace) -> int:
    args = args_from_namespace(ns)
    refuse_existing_run(args)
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
    scenarios = _scenarios()
    t = subparsers.add_parser("train", help=command_help("train"))
    t.add_argument(
        "--scenario", default=d.scenario, choices=scenarios, help="scenario whose subtrain is used"
    )
    t.add_argument(
        "--roles",
        type=role_list,
        default=",".join(d.roles),
        help=f"comma-separated from {', '.join(KNOWN_ROLES)}, or all (the paper's: {', '.join(ALL_ROLES)})",
    )
    t.add_argument(
        "--recipe",
        default=d.recipe,
        choices=tuple(RECIPES),
        help="paper (default: the paper's settings) or improved (issue #11's fixes); the options "
        "below override single switches",
    )
    t.add_argument(
        "--iterations",
        type=positive_int,
        default=None,
        help=f"optimiser steps per EDLKF; default: the recipe's (paper {d.iterations})",
    )
    t.add_argument("--batch-size", type=positive_int, default=d.batch_size, help="windows per step")
    t.add_argument(
        "--lr", type=positive_float, default=None, help=f"Adam learning rate; default: the recipe's ({d.lr})"
    )
    t.add_argument(
        "--loss",
        default=None,
        choices=LOSSES,
        help="training loss: paper (L1 + 1 - cos), mse, or yaw-l1 (L1 with |wrapped yaw error|)",
    )
    t.add_argument(
        "--lr-schedule",
        default=None,
        choices=LR_SCHEDULES,
        help="constant (paper) or cosine (linear warm-up, then cosine decay to --lr-final x lr)",
    )
    t.add_argument("--warmup", type=non_negative_int, default=None, help="warm-up iterations (cosine)")
    t.add_argument(
        "--lr-final", type=unit_fraction, default=None, help="final lr of the cosine, a fraction of --lr"
    )
    t.add_argument(
        "--fresh-data",
        type=non_negative_int,
        default=None,
        help="0 (paper): one draw of the training windows; N: a new draw every N epochs",
    )
    t.add_argument(
        "--cob-data",
        default=None,
        choices=COB_DATA,
        help="learned COB trained on the branches' own training windows (train, paper) or on a fresh "
        "draw of them no branch saw (fresh; simulated detectors and linear-gaussian)",
    )
    t.add_argument(
        "--select",
        default=None,
        choices=SELECTIONS,
        help="model selection: val-loss (paper), val-mse (held-out MSE) or last (final weights)",
    )
    t.add_argument("--init", default=None, choices=INITS, help="EDLKF x_0: zero (paper) or first measurement")
    t.add_argument("--gain", default=None, choices=GAINS, help="EDLKF gain: full 4x4 (paper) or diagonal")
    t.add_argument(
        "--gain-bound",
        type=non_negative_float,
        default=None,
        help="EDLKF gain bound b (0: unbounded, paper; > 0.5: diagonal in (0, b), off-diagonal in (-b, b))",
    )
    t.add_argument(
        "--missed",
        default=None,
        choices=MISSED,
        help="EDLKF missed frames: mean (paper substitution) or skip (predict only, mask to the gain)",
    )
    t.add_argument(
        "--weight-decay", type=non_negative_float, default=d.weight_decay, help="Adam weight decay"
    )
    t.add_argument("--clip", type=positive_float, default=d.clip, help="gradient-norm clipping threshold")
    t.add_argument(
        "--window", type=int_at_least(2), default=d.window, help="frames per window T (at least 2)"
    )
    t.add_argument(
        "--val-fraction", type=open_fraction, default=d.val_fraction, help="share of subtrain tracks held out"
    )
    t.add_argument(
        "--val-every", type=positive_int, default=d.val_every, help="iterations between validations"
    )
    t.add_argument(
        "--save-every", type=positive_int, default=d.save_every, help="iterations between resumable states"
    )
    t.add_argument(
        "--seed", type=non_negative_int, default=d.seed, help="weight init, batch order, val split"
    )
    t.add_argument("--data-seed", type=non_negative_int, default=d.data_seed, help="windows dataset seed")
    t.add_argument("--out", type=output_dir, default=None, help="run directory; default: runs/train/SCENARIO")
    t.add_argument("--resume", action="store_true", help="continue from ROLE.state checkpoints")
    t.add_argument("--jobs", type=positive_int, default=d.jobs, help="roles trained in parallel processes")
    t.add_argument(
        "--threads", type=thread_count, default=d.threads, help="torch threads per process (1 or 2)"
    )
    t.add_argument(
        "--set",
        type=set_item,
        nargs="*",
        default=None,
        help="EDLKF config overrides, e.g. init=first missed=skip; default: none",
    )
    t.add_argument(
        "--cob-iterations", type=positive_int, default=d.cob_iterations, help="optimiser steps of the COB"
    )
    t.add_argument(
        "--cob-per",
        default=d.cob_per,
        choices=("frame", "window"),
        help="learned COB weights per frame or window",
    )
    t.add_argument("--ship", action="store_true", help="copy the best weights into agents/weights/")
    t.add_argument("--no-progress", action="store_true", help="no progress bars")
    t.add_argument(
        "--max-windows", type=positive_int, default=None, help="use only N training windows; default: all"
    )
    t.add_argument(
        "--n-tracks", type=positive_int, default=None, help="linear-gaussian tracks per split; default: 2000"
    )
    t.add_argument(
        "--detections",
        default=None,
        help="directory of KITTI tracking result files (NNNN.txt) to train on: kitti-file needs it, "
        "kitti-pointrcnn reads its own by default",
    )
    t.add_argument(
        "--sequences",
        type=non_negative_int,
        nargs="+",
        default=None,
        help="training sequences; default: subtrain",
    )
    t.add_argument(
        "--val-sequences",
        type=non_negative_int,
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
    s = subparsers.add_parser("ship-weights", help=command_help("ship-weights"))
    s.add_argument("--run", type=existing_dir, required=True, help="training run directory")
    s.add_argument("--scenario", required=True, choices=scenarios, help="scenario the run was trained on")
    s.add_argument("--roles", type=role_list, default="all", help="roles to ship (comma-separated, or all)")
    s.set_defaults(func=_ship_cmd)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m train.supervised …`` (what torchrun launches): the ``train`` subcommand's options."""
    p = KalposeParser(prog="python -m train.supervised")
    sub = p.add_subparsers(dest="command")
    add_cli(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("train", "ship-weights"):
        argv = ["train", *argv]
    return run_main(p, argv)
