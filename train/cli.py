"""KalPose: filter, smooth and score noisy 3D vehicle detections (DeepKalPose, Kalman filters, RL).

Commands ('kalpose COMMAND --help' lists each one's options with their choices and defaults):

  evaluate   compare      score agents on the same windows; --json, or --out for tables 1-5 and figures
             windows      build a windows dataset and print its summary
             calibrate    the simulated mono detector's errors beside the real detector's table
             debug        one window step by step (measurement, prior, gain, posterior) [+ --plot]
             demo         every agent on the embedded synthetic scenes with the shipped weights
  train      train        the EDLKF branches and the learned COB (DeepKalPose), supervised
             train-hybrid hybrid-rts: a learned correction of the robust smoother, on fresh noise
             train-hybrid-noise  hybrid-rts-noise: a learned per-frame error scale for that smoother
             train-fused  deepkalpose-fused: a learned forward filter and RTS smoother, end to end
             ship-weights copy a training run's best weights into agents/weights/
             fit-kf       fit the model-based KF / RTS noise on subtrain
             tune-rl      train an RL noise tuner for the Kalman filter (SB3 PPO, RecurrentPPO, torchrl)
             finetune-rl  fine-tune a supervised EDLKF branch with torchrl PPO on the env's reward
             finetune-rl-hybrid  hybrid-rts fine-tuned by PPO on a hit-or-miss reward (3D IoU > 0.7)
  files      detect       write the simulated mono detector's KITTI tracking result files
             fit          fit a smoother's noise to a detector from its result files alone (no labels)
             smooth       smooth KITTI tracking result files (self-fitted by default; no ground truth)
             ap           KITTI AP (Car, 2D / BEV / 3D) of a folder of detection files

Errors (a bad option value, a missing file, a corrupt checkpoint, a malformed KITTI line) are one
line on stderr and exit status 2; option values are checked before any work starts. Progress goes
to stderr through logging (-v for more, -q for warnings only); results to stdout.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Final

from train.cli_args import (
    KalposeParser,
    flatten,
    int_at_least,
    int_list,
    name_list,
    non_negative_int,
    output_dir,
    output_file,
    positive_int,
    run_main,
    sequence_items,
)
from train.commands import LAZY_COMMANDS

log = logging.getLogger("kalpose")

# The top of train/'s import flow: the parser is built from the small commands below and from the
# *_cli.py modules that wire each trainer's subcommands (supervised_cli, rl_cli). No module of
# train/ imports this one; only the entry points do (the `kalpose` script, train/__main__.py).


def _refuse_no_effect(command: str, pairs: Sequence[tuple[str, bool, str]]) -> None:
    """Refuse options that would do nothing in this combination (``ValueError``: one line, status 2):
    each ``(option, given, why)`` with ``given`` true is named with ``why``."""
    for option, given, why in pairs:
        if given:
            raise ValueError(f"{command}: {option} has no effect {why}; drop it")


#: Agents with no training seeds, weights or fits of a run: ``--train-seeds`` / ``--weights`` /
#: ``--train-sequences`` change nothing when every compared agent is one of them.
UNTRAINED_AGENTS = frozenset({"raw", "kf-cv", "rts-cv", "kf-ca", "kf-true", "rts-true"})


def _file_detector(scenario: str) -> bool:
    from kalpose_env.scenarios import SCENARIOS

    return SCENARIOS[scenario].detector == "file"


def _compare(ns: argparse.Namespace) -> int:
    from train.evaluate import CompareArgs, format_table, run_compare, write_result

    untrained = set(ns.agents) <= UNTRAINED_AGENTS
    _refuse_no_effect(
        "compare",
        [
            (
                "--detections",
                ns.detections is not None and not _file_detector(ns.scenario),
                f"on scenario {ns.scenario} (its detector is simulated, not read from files)",
            ),
            ("--train-seeds", ns.train_seeds is not None and untrained, "for untrained agents only"),
            ("--weights", ns.weights is not None and untrained, "for untrained agents only"),
            ("--train-sequences", bool(ns.train_sequences) and untrained, "for untrained agents only"),
            (
                "--no-figures",
                ns.no_figures and not ns.out,
                "without --out (the console table has no figures)",
            ),
            ("--no-ap", ns.no_ap and not ns.out, "without --out (Table 1, the AP, is written with --out)"),
        ],
    )
    if not ns.out and ns.train_seeds is not None and len(ns.train_seeds) > 1:
        raise ValueError(
            f"compare: --train-seeds {','.join(map(str, ns.train_seeds))} without --out: the console "
            "table scores one training seed; give one (--train-seeds 1) or --out DIR for mean +- std "
            "over seeds"
        )

    args = CompareArgs(
        scenario=ns.scenario,
        agents=ns.agents,
        split=ns.split,
        protocol=ns.protocol,
        detections=ns.detections,
        sequences=flatten(ns.sequences),
        windows=ns.windows,
        seed=ns.seed,
        kitti_root=ns.kitti_root,
        window=ns.window,
        frame=ns.frame,
        train_sequences=flatten(ns.train_sequences),
        weights=ns.weights,
        train_seed=None if ns.out or ns.train_seeds is None else ns.train_seeds[0],
        reference=ns.reference,
        detector_seeds=ns.detector_seeds,
    )
    if ns.out:  # one run, one set of numbers: the console shows results.md's table
        from train.evaluate import report_result, report_table, run_full_report

        seeds = (0, 1, 2) if ns.train_seeds is None else ns.train_seeds
        full = run_full_report(args, ns.out, seeds, figures=not ns.no_figures, ap=not ns.no_ap)
        print(report_table(full, args.protocol))
        if ns.json:
            print(f"wrote {write_result(report_result(full, args.protocol), ns.json)}")
        print(f"wrote {ns.out}/results.json, {ns.out}/results.md and figures")
        return 0
    result = run_compare(args)
    print(format_table(result))
    if ns.json:
        path = write_result(result, ns.json)
        print(f"wrote {path}")
    return 0


def _windows(ns: argparse.Namespace) -> int:
    import numpy as np

    from kalpose_env.windows import build_windows

    ds = build_windows(
        ns.source,
        ns.detector,
        ns.window,
        ns.stride,
        ns.split,
        ns.seed,
        **({"kitti_root": ns.kitti_root} if ns.kitti_root else {}),
    )
    det = ds.detected
    print(
        f"{ds.source}/{ds.config.detector} split {ds.config.split}: {ds.n_windows} windows of "
        f"{ds.window} frames from {len(np.unique(ds.sequence))} sequences; detected "
        f"{100 * det.mean():.1f} % of frames; depth median {np.median(ds.depth):.1f} m, "
        f"p90 {np.percentile(ds.depth, 90):.1f} m"
    )
    return 0


def _calibrate(ns: argparse.Namespace) -> int:
    from kalpose_env import calibration

    idle = bool(ns.kitti_root) and ns.source != "kitti"
    _refuse_no_effect("calibrate", [("--kitti-root", idle, f"with --source {ns.source}")])
    argv = ["--source", ns.source, "--seed", str(ns.seed)]
    if ns.kitti_root:
        argv += ["--kitti-root", ns.kitti_root]
    return int(calibration.main(argv))


def _demo(ns: argparse.Namespace) -> int:
    """The main job (:mod:`train.demo`): the recommended agents on synthetic-mono, then the real
    PointRCNN files smoothed and scored with AP."""
    from train.demo import DemoArgs, closing_lines, run_demo

    args = DemoArgs(
        out=Path(ns.out),
        seed=ns.seed,
        windows=ns.windows,
        files=not ns.no_files,
        retrain=ns.retrain,
        retrain_iterations=ns.retrain_iterations,
    )
    result = run_demo(args)
    print(result["table2"])
    if "files_table" in result:
        print()
        print(result["files_table"])
    print()
    print("\n".join(closing_lines(args.out, args.files)))
    return 0


def _debug(ns: argparse.Namespace) -> int:
    from rich.console import Console

    from train.debug import debug_window, report
    from train.evaluate import CompareArgs, scenario_windows, weights_kwargs

    _refuse_no_effect(
        "debug",
        [
            (
                "--detections",
                ns.detections is not None and not _file_detector(ns.scenario),
                f"on scenario {ns.scenario} (its detector is simulated, not read from files)",
            )
        ],
    )
    args = CompareArgs(
        scenario=ns.scenario,
        split=ns.split,
        detections=ns.detections,
        sequences=flatten(ns.sequences),
        seed=ns.seed,
        kitti_root=ns.kitti_root,
    )
    run_kw = weights_kwargs(ns.weights, ns.scenario, [ns.agent]) if ns.agent != "raw" else {}
    ds = scenario_windows(args)
    train = scenario_windows(args, split="subtrain") if ns.agent != "raw" else None
    result = debug_window(
        ds,
        ns.window,
        ns.agent,
        ns.plot,
        direction=ns.direction,
        frame=ns.frame,
        scenario=ns.scenario,
        train=train,
        model=ds.model,
        seed=ns.seed,
        **run_kw,
    )
    console = Console()  # the terminal's width (COLUMNS, else 80 when not a terminal)
    for part in report(result):
        console.print(part)
    return 0


def _fit_kf(ns: argparse.Namespace, rest: Sequence[str]) -> int:
    from agents.kalman.fit_cli import main as fit_main

    return int(fit_main([ns.scenario, *rest]))


def _scenarios() -> list[str]:
    from kalpose_env.scenarios import SCENARIOS

    return list(SCENARIOS)


#: ``build_parser(ALL)``: every command built in full (the tests read every option of every command).
ALL: Final[str] = "*"


def build_parser(command: str | None = ALL) -> argparse.ArgumentParser:
    """The ``kalpose`` parser: the commands above and those of the *_cli.py modules
    (:data:`train.commands.LAZY_COMMANDS`). ``command``: build that one in full and the other
    lazy commands as stubs with their help line, so their modules are not imported (None: every
    lazy command a stub, for ``kalpose --help``); :data:`ALL` (default): every command in full."""
    from kalpose_env.metrics import PROTOCOLS
    from kalpose_env.scenarios import SPLITS
    from kalpose_env.window_options import DETECTORS, SOURCES
    from train.cli_args import agent_names, one_name

    scenarios = _scenarios()
    p = KalposeParser(prog="kalpose", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    c = sub.add_parser("compare", help="score agents on the same windows and print the table")
    c.add_argument("--scenario", default="synthetic-mono", choices=scenarios, help="windows to score on")
    c.add_argument(
        "--agents",
        type=name_list(agent_names, "agent"),
        default="raw",
        help="comma-separated agent names (see the README's agent table)",
    )
    c.add_argument(
        "--split",
        default=None,
        help="subtrain, subval or all (kitti-pointrcnn: also heldout), or test: the locked test split "
        "of the simulated scenarios (subval's sequences with scene and detector seeds used nowhere "
        "in development), which only compare reads; default: the scenario's "
        "(subval; kitti-pointrcnn: heldout)",
    )
    c.add_argument(
        "--protocol",
        default="detected",
        choices=PROTOCOLS,
        help="frames scored: the detected ones (paper) or all",
    )
    c.add_argument(
        "--detections",
        default=None,
        help="directory of KITTI result files (kitti-file; kitti-pointrcnn: replaces its own for scoring)",
    )
    c.add_argument(
        "--weights",
        default=None,
        help="training-run directory: learned agents' checkpoints (kalpose train --out RUN) and "
        "RUN/kf_tuned.json fits (kalpose fit-kf --out RUN) instead of the shipped ones; default: shipped",
    )
    c.add_argument(
        "--sequences",
        type=sequence_items,
        nargs="*",
        default=None,
        help="sequence indices, e.g. 1 4 11; default: every sequence of the split",
    )
    c.add_argument(
        "--windows", type=positive_int, default=None, help="score N evenly spread windows; default: all"
    )
    c.add_argument("--window", type=int_at_least(2), default=20, help="frames per window T (paper: 20)")
    c.add_argument(
        "--frame",
        choices=("camera", "world"),
        default=None,
        help="filter every agent in the camera or the world frame (ego motion removed; scores stay "
        "in the camera frame); default: each agent's own default frame",
    )
    c.add_argument("--seed", type=non_negative_int, default=0, help="data (scene and detector) seed")
    c.add_argument(
        "--kitti-root",
        default=None,
        help="KITTI tracking root; default: $KALPOSE_KITTI_ROOT or data/kitti_tracking",
    )
    c.add_argument("--json", type=output_file, default=None, help="write the results JSON to this file")
    c.add_argument(
        "--out",
        type=output_dir,
        default=None,
        help="write results.json, results.md (tables 1-5) and figures into this folder",
    )
    c.add_argument(
        "--train-seeds",
        type=int_list,
        default=None,
        help="training seeds of learned agents: with --out, the seeds whose mean +- std is reported "
        "(default: 0,1,2); without --out, one seed whose weights the table scores (default: 0)",
    )
    c.add_argument("--no-figures", action="store_true", help="skip the PNG figures (with --out)")
    c.add_argument(
        "--no-ap",
        action="store_true",
        help="skip Table 1, the KITTI AP of raw and smoothed detections (with --out)",
    )
    c.add_argument(
        "--train-sequences",
        type=sequence_items,
        nargs="*",
        default=None,
        help="sequences of the training windows; default: as --sequences",
    )
    c.add_argument(
        "--reference",
        type=one_name(agent_names, "agent"),
        default="raw",
        help="agent the interval table pairs every other with (its difference on the same "
        "bootstrap-resampled tracks); must be among --agents unless raw (default: raw)",
    )
    c.add_argument(
        "--detector-seeds",
        type=positive_int,
        default=1,
        help="score K independent detector-noise draws of the split (detector seeds seed .. seed+K-1, "
        "same tracks) and average them; simulated detectors only (default: 1)",
    )
    c.set_defaults(func=_compare)

    w = sub.add_parser("windows", help="build a windows dataset and print its summary")
    w.add_argument("--source", default="synthetic", choices=SOURCES, help="where the tracks come from")
    w.add_argument(
        "--detector", default=None, choices=DETECTORS, help="detector model; default: the source's (mono)"
    )
    w.add_argument("--window", type=int_at_least(2), default=20, help="frames per window T")
    w.add_argument("--stride", type=positive_int, default=1, help="frames between window starts")
    w.add_argument("--split", default="all", choices=SPLITS, help="sequences to cut")
    w.add_argument("--seed", type=non_negative_int, default=0, help="data (scene and detector) seed")
    w.add_argument("--kitti-root", default=None, help="KITTI tracking root; default: $KALPOSE_KITTI_ROOT")
    w.set_defaults(func=_windows)

    k = sub.add_parser(
        "calibrate",
        help="simulated mono detector errors beside the real table; its score and error correlation beside "
        "the real PointRCNN and lifted2d_rrc detectors'",
    )
    k.add_argument("--source", default="kitti", choices=("kitti", "synthetic"), help="tracks to detect")
    k.add_argument("--seed", type=non_negative_int, default=0, help="detector (and scene) seed")
    k.add_argument("--kitti-root", default=None, help="KITTI tracking root; default: $KALPOSE_KITTI_ROOT")
    k.set_defaults(func=_calibrate)

    g = sub.add_parser(
        "debug",
        help="one window step by step: both branches and the COB of a bidirectional agent, else the "
        "agent's own direction (+ --plot)",
    )
    g.add_argument("--scenario", default="synthetic-mono", choices=scenarios, help="windows to pick from")
    g.add_argument("--window", type=non_negative_int, default=0, help="window index in the scenario's split")
    g.add_argument("--agent", type=one_name(agent_names, "agent"), default="kf-cv-tuned", help="agent name")
    g.add_argument(
        "--direction",
        choices=("forward", "backward"),
        default=None,
        help="stream direction of a filter that takes either (Kalman filters, raw, RL tuners); "
        "default: the agent's own (forward for those)",
    )
    g.add_argument(
        "--frame",
        choices=("camera", "world"),
        default=None,
        help="filter in the camera or the world frame (ego motion removed; the table's poses, gain "
        "and covariance are then world-frame, labelled so); default: the agent's own default frame",
    )
    g.add_argument("--split", default=None, help="split of the window; default: the scenario's")
    g.add_argument("--detections", default=None, help="directory of KITTI result files (file scenarios)")
    g.add_argument(
        "--sequences",
        type=sequence_items,
        nargs="*",
        default=None,
        help="sequence indices the window is picked from, e.g. 6 8; default: every sequence of the split",
    )
    g.add_argument(
        "--weights", default=None, help="training-run directory (as for compare); default: shipped"
    )
    g.add_argument("--seed", type=non_negative_int, default=0, help="data (scene and detector) seed")
    g.add_argument("--kitti-root", default=None, help="KITTI tracking root; default: $KALPOSE_KITTI_ROOT")
    g.add_argument("--plot", type=output_file, default=None, help="write a PNG of the window to this file")
    g.set_defaults(func=_debug)

    f = sub.add_parser(
        "fit-kf",
        help="fit the model-based KF/RTS noise on subtrain and store it (agents/params/kf_tuned.json)",
        description="Extra options go to agents.kalman.fit (see python -m agents.kalman --help): "
        "--detections DIR, --sequences, --out RUN (fits in RUN/kf_tuned.json), --method fast|scipy, "
        "--max-windows, --maxiter, --frame.",
    )
    f.add_argument("scenario", choices=scenarios, help="scenario whose subtrain windows are fitted")
    f.set_defaults(func=_fit_kf, passthrough=True)

    d = sub.add_parser(
        "demo", help="the recommended agents on synthetic scenes, then real PointRCNN files smoothed + AP"
    )
    d.add_argument("--out", type=output_dir, default="runs/demo", help="folder for tables and figures")
    d.add_argument("--seed", type=non_negative_int, default=0, help="data (scene and detector) seed")
    d.add_argument(
        "--windows", type=positive_int, default=None, help="score N evenly spread windows; default all"
    )
    d.add_argument("--retrain", action="store_true", help="retrain the EDLKF branches quickly first")
    d.add_argument(
        "--no-files", action="store_true", help="skip part 2 (smoothing the PointRCNN files, then AP)"
    )
    d.add_argument(
        "--retrain-iterations", type=positive_int, default=300, help="iterations per branch with --retrain"
    )
    d.set_defaults(func=_demo)
    wanted = LAZY_COMMANDS[command][0] if command in LAZY_COMMANDS else None
    built: set[str] = set()
    for name, (entry, text) in LAZY_COMMANDS.items():
        if command is ALL or entry == wanted:  # the module that builds it (and its siblings), once
            if entry not in built:
                module, _, attr = entry.partition(":")
                getattr(importlib.import_module(module), attr)(sub)
                built.add(entry)
        else:  # a stub with the help line only: its module (maybe torch) stays unimported
            sub.add_parser(name, help=text)
    return p


def command_of(argv: Sequence[str]) -> str | None:
    """The command named by ``argv`` (its first word that is not an option: the top level has only
    the flags ``-v``, ``-q``, ``-h``); None if there is none (``kalpose --help``)."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: Sequence[str] | None = None) -> int:
    """Run one ``kalpose`` command; returns its exit status (2: a refused option or input)."""
    args = list(sys.argv[1:] if argv is None else argv)
    return run_main(build_parser(command_of(args)), args)


if __name__ == "__main__":
    sys.exit(main())
