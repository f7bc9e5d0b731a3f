"""``kalpose detect``: write the simulated monocular detector's KITTI tracking result files.

    kalpose detect --out DIR [--split subval | --sequences 1 4] [--seed 0] [--track-ids] [--overwrite]
                   [--fp-per-frame 0.3] [--kitti-root ROOT]

One ``DIR/NNNN.txt`` per sequence, one line per detection (``frame track_id Car -1 -1 alpha x1 y1
x2 y2 h w l x y z rotation_y score``). The 3D poses are exactly the ``kitti-mono`` windows'
measurements of the same seed (the same detector draw); 2D boxes, box sizes, scores and false
positives follow :mod:`kalpose_env.simulated_detections`, which states every assumption. Feed the
folder to ``kalpose smooth`` and score it with ``kalpose ap``.
"""

from __future__ import annotations

import argparse
from typing import Any

from kalpose_env.atomic import staged_folder
from kalpose_env.paths import kitti_root
from kalpose_env.scenarios import SPLITS, split_sequences
from kalpose_env.simulated_detections import MonoFileModel, write_mono_detections
from train.cli_args import non_negative_float, non_negative_int, output_dir
from train.commands import command_help

#: The most false positives per frame ``--fp-per-frame`` takes (a real detector: 0.1-2; a million
#: per frame filled the memory with no message).
MAX_FP_PER_FRAME = 100.0


def fp_rate(text: str) -> float:
    """``--fp-per-frame``: a number in [0, MAX_FP_PER_FRAME]."""
    value = non_negative_float(text)
    if value > MAX_FP_PER_FRAME:
        raise argparse.ArgumentTypeError(f"must be at most {MAX_FP_PER_FRAME:g} per frame, got {text}")
    return value


def add_detect_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``detect`` command to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "detect",
        help=command_help("detect"),
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=output_dir, required=True, help="folder for the NNNN.txt files")
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--sequences", type=non_negative_int, nargs="+", default=None, help="tracking sequences"
    )
    which.add_argument(
        "--split", choices=SPLITS, default="subval", help="sequences of a split (default subval)"
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="detector seed (the windows' --seed)")
    p.add_argument(
        "--track-ids", action="store_true", help="write ground-truth track ids (a perfect tracker)"
    )
    p.add_argument(
        "--fp-per-frame",
        type=fp_rate,
        default=MonoFileModel.fp_per_frame,
        help=f"false positives per frame (0 to {MAX_FP_PER_FRAME:g})",
    )
    p.add_argument("--kitti-root", default=None, help="KITTI tracking root (or KALPOSE_KITTI_ROOT)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace a non-empty --out whole (without it a non-empty --out is refused); written into a "
        "temporary folder beside --out, renamed into place when every file is written",
    )
    p.set_defaults(func=run_detect)
    return p


def run_detect(ns: argparse.Namespace) -> int:
    """Handler of ``kalpose detect``."""
    sequences = ns.sequences or split_sequences(ns.split)
    model = MonoFileModel(fp_per_frame=ns.fp_per_frame, write_track_ids=ns.track_ids)
    with staged_folder(ns.out, ns.overwrite) as stage:  # all or nothing; a non-empty --out refused
        staged = write_mono_detections(stage, kitti_root(ns.kitti_root), sequences, seed=ns.seed, model=model)
        lines = sum(len(p.read_text().splitlines()) for p in staged)
    print(f"wrote {len(staged)} result files ({lines} detections) to {ns.out}")
    return 0
