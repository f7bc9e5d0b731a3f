"""``kalpose fit``: fit a smoother's noise to a detector from its result files alone (no labels).

    kalpose fit --detections DIR --out RUN [--link auto|mono|lidar] [--sequences 1 4] [--overwrite]

The files are linked into tracks as ``kalpose smooth`` links them (``--link auto``, the default:
the association gates chosen from the data, :func:`agents.selffit.choose_link`), then the noise
is fitted by maximum likelihood on the measurements alone (:mod:`agents.selffit.fit`: process and
measurement noise per axis with its depth dependence, the AR(1) ρ of the errors, the heavy-tail
chain; flips, outliers and the miss pattern counted). ``RUN/selffit.json`` holds the fit and the
fingerprint of the files it saw; ``kalpose smooth --fit RUN`` reuses it (and warns, naming the
mismatch, on files that look like another detector's), and ``RUN/kf_tuned.json`` lets
``rts-cv-tuned`` load the plain white-noise part (``--scenario self-fit --weights RUN``).

What detections alone cannot identify is stated in :mod:`agents.selffit.fit`: a constant depth
bias (set to 0) and slow AR(1) errors against slow manoeuvres (ρ capped at 0.9).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any, Final

from train.cli_args import non_negative_int, output_dir
from train.commands import command_help

logger = logging.getLogger(__name__)

#: ``--link`` choices: ``auto`` picks the gates from the files (:func:`agents.selffit.choose_link`).
LINK_CHOICES: Final[tuple[str, ...]] = ("auto", "lidar", "mono")


def add_fit_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``fit`` command to ``subparsers``."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "fit",
        help=command_help("fit"),
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--detections", type=Path, required=True, help="folder of NNNN.txt result files")
    p.add_argument("--out", type=output_dir, required=True, help="run folder for selffit.json, kf_tuned.json")
    p.add_argument(
        "--link",
        choices=LINK_CHOICES,
        default="auto",
        help="association gates: auto (chosen from the files, default), mono or lidar",
    )
    p.add_argument("--sequences", type=non_negative_int, nargs="+", default=None, help="only these sequences")
    p.add_argument(
        "--overwrite", action="store_true", help="replace an existing fit in --out (else it is refused)"
    )
    p.set_defaults(func=run_fit)
    return p


def run_fit(ns: argparse.Namespace) -> int:
    """Handler of ``kalpose fit``."""
    from agents.selffit import self_fit_files, write_fit
    from agents.selffit.store import FIT_FILE

    out = Path(ns.out)
    if (out / FIT_FILE).exists() and not ns.overwrite:
        raise FileExistsError(
            f"--out {out} already holds a fit ({FIT_FILE}): pass --overwrite, or give a new folder"
        )
    if not Path(ns.detections).is_dir():
        raise FileNotFoundError(f"--detections {ns.detections} is not a folder")
    t0 = time.perf_counter()
    logger.info("fitting the noise of %s from its detections alone (no labels) …", ns.detections)
    fit, summary = self_fit_files(ns.detections, link=ns.link, sequences=ns.sequences)
    provenance = {
        "detections": str(ns.detections),
        "link": fit.info.get("link", ns.link),
        "sequences": ns.sequences,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    write_fit(out, fit, provenance)
    print(summary)
    raw = [n for n, r in zip("xyzθ", fit.raw_axes, strict=True) if r]
    print(f"raw axes (kept as measured): {', '.join(raw) or 'none'}")
    print(f"wrote {out / FIT_FILE} ({provenance['seconds']} s); smooth with: kalpose smooth --fit {out} ...")
    logger.debug("%s", json.dumps(provenance))
    return 0
