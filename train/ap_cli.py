"""``kalpose ap``: KITTI object-detection AP (class Car, official devkit rules) of a detection folder.

    kalpose ap --detections DET [--gt GT] [--sequences 6 8 | --split subval] [--json OUT]

``GT`` is a KITTI tracking root (default: the KITTI root of :func:`kalpose_env.paths.kitti_root`) or a
folder of object-format label files; ``DET`` the matching detections (tracking result files
``NNNN.txt``, or object-format files). The table shows AP_2D, AP_BEV and AP_3D at IoU 0.7 and 0.5,
easy / moderate / hard, R40 and R11; ``--json`` writes ``{"R40": {"3d@0.7": [e, m, h], ...}, "R11":
...}`` (percent). The evaluation itself is :mod:`kalpose_env.kitti_ap`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from kalpose_env.kitti_ap import DIFFICULTIES, PROTOCOLS, APResult, evaluate_kitti_ap
from kalpose_env.paths import kitti_root
from kalpose_env.scenarios import SPLITS, split_sequences
from train.cli_args import non_negative_int, output_file
from train.commands import command_help

_METRIC_NAMES = {"2d": "AP_2D", "bev": "AP_BEV", "3d": "AP_3D"}
#: Table row order: by IoU threshold, then 2D, BEV, 3D.
_TABLE_KEYS = ("2d@0.7", "bev@0.7", "3d@0.7", "2d@0.5", "bev@0.5", "3d@0.5")


def add_ap_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``ap`` command to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "ap",
        help=command_help("ap"),
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--gt",
        type=Path,
        default=None,
        help="KITTI tracking root (with label_02/) or folder of object-format label files "
        "(default: the KITTI root, $KALPOSE_KITTI_ROOT or data/kitti_tracking)",
    )
    p.add_argument(
        "--detections", type=Path, required=True, help="folder of tracking result or object-format files"
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument(
        "--sequences",
        type=non_negative_int,
        nargs="+",
        default=None,
        help="tracking sequences to evaluate (e.g. 6 8)",
    )
    which.add_argument(
        "--split",
        choices=SPLITS,
        default=None,
        help="tracking sequences of a split (default: every sequence with a detection file)",
    )
    p.add_argument(
        "--json", type=output_file, default=None, help="write the AP values (percent) to this JSON file"
    )
    p.set_defaults(func=run_ap)
    return p


def format_ap_table(result: APResult) -> str:
    """A plain-text table: one row per metric@IoU, columns E / M / H for R40 then R11."""
    ap = {proto: result.ap(proto) for proto in PROTOCOLS}
    head = "".join(f"{proto + ' ' + d[0].upper():>10}" for proto in PROTOCOLS for d in DIFFICULTIES)
    lines = [
        f"KITTI AP, class Car: {result.n_images} images, valid cars "
        f"easy {result.n_gt[0]} / moderate {result.n_gt[1]} / hard {result.n_gt[2]}",
        f"{'metric':<14}{head}",
    ]
    for key in _TABLE_KEYS:
        metric, thr = key.split("@")
        vals = "".join(f"{v:>10.2f}" for proto in PROTOCOLS for v in ap[proto][key])
        lines.append(f"{_METRIC_NAMES[metric] + ' @' + thr:<14}{vals}")
    return "\n".join(lines)


def empty_detection_files(detections: Path, sequences: Sequence[int] | None) -> list[str]:
    """The per-sequence result files (``NNNN.txt``) of ``detections`` — those of ``sequences`` when
    given — that hold no Car detection (no line at all, or only other types: AP is of Cars)."""
    if not Path(detections).is_dir():
        return []
    files = sorted(Path(detections).glob("[0-9][0-9][0-9][0-9].txt"))
    if sequences is not None:
        want = {f"{int(q):04d}.txt" for q in sequences}
        files = [f for f in files if f.name in want]
    out = []
    for f in files:
        lines = [ln.split() for ln in f.read_text(encoding="utf-8", errors="replace").splitlines()]
        if not any(len(p) > 2 and p[2] == "Car" for p in lines):  # no Car row: AP is of Cars only
            out.append(str(f))
    return out


def _tracking_folder(d: Path) -> bool:
    """Whether ``d`` holds (or tries to hold) tracking result files: a numbered ``.txt`` that is not
    an object-format frame file (``NNNNNN.txt``, six digits)."""
    from kalpose_env.result_names import LOOKS_LIKE_RESULT

    return any(
        LOOKS_LIKE_RESULT.fullmatch(f.name) and not (len(f.stem) == 6 and f.suffix == ".txt")
        for f in d.iterdir()
    )


def run_ap(ns: argparse.Namespace) -> int:
    """Handler of ``kalpose ap``: evaluate, print the table, optionally write the JSON."""
    from kalpose_env.atomic import atomic_write_json

    gt = kitti_root(ns.gt)
    sequences = ns.sequences
    if sequences is not None and len(set(sequences)) != len(sequences):
        twice = sorted({q for q in sequences if sequences.count(q) > 1})
        raise ValueError(
            f"ap: --sequences lists {', '.join(f'{q:04d}' for q in twice)} more than once (it would be "
            "counted twice)"
        )
    if ns.split is not None:
        sequences = split_sequences(ns.split)
    det = Path(ns.detections).resolve()
    if det in (gt.resolve(), (gt / "label_02").resolve()):
        raise ValueError(
            f"ap: --detections {ns.detections} is the ground truth of --gt ({gt}: its label_02 folder or "
            "the root): the labels would be scored against themselves; pass the folder of the detector's "
            "result files (NNNN.txt, 18 fields with a score)"
        )
    if Path(ns.detections).is_dir() and _tracking_folder(Path(ns.detections)):
        from kalpose_env.detection_files import sequence_files

        # tracking result files: a misnamed one (6.txt, 00006.txt) or a broken link is an error naming
        # it, as in smooth and fit (object-format folders, NNNNNN.txt, are read by the evaluator)
        sequence_files(ns.detections)
    for name in empty_detection_files(ns.detections, sequences):
        print(f"warning: {name} holds no Car detections (its frames count with none)", file=sys.stderr)
    result = evaluate_kitti_ap(gt, ns.detections, sequences)
    print(format_ap_table(result))
    if ns.json is not None:
        path = atomic_write_json(ns.json, result.to_dict())
        print(f"wrote {path}")
    return 0
