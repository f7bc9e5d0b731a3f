"""The speed table of docs/benchmarks.md, generated from ``make bench``'s JSON (benchmarks/bench.py).

    python benchmarks/speed_table.py runs/bench/bench.json [MORE.json ...] [--file docs/benchmarks.md]

Each figure is printed with the issue #28 target beside it and the machine and command of the run
that measured it (several JSON files may be given, e.g. ``--only smooth`` and ``--only kf,env``
runs; a key of a later file replaces an earlier one's). With ``--file`` the block between
``<!-- speed table -->`` markers of that file is replaced; without, the table is printed.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

#: (key, sub-key or None, what, unit, target, higher is better).
ROWS: tuple[tuple[str, str | None, str, str, float, bool], ...] = (
    ("kf_rts_per_window_vs_filterpy", None, "KF + RTS, per-window R, vs filterpy", "×", 100, True),
    ("kf_rts_per_window_vs_pykalman", None, "KF + RTS, per-window R, vs pykalman", "×", 0, True),
    ("kf_shared_vs_filterpy", None, "KF, shared covariances, vs filterpy", "×", 150, True),
    ("smooth_detections_per_cpu_s", "raw", "kalpose smooth, raw", "detections / CPU-s", 0, True),
    (
        "smooth_detections_per_cpu_s",
        "rts-cv-tuned",
        "kalpose smooth, rts-cv-tuned",
        "detections / CPU-s",
        100_000,
        True,
    ),
    (
        "smooth_detections_per_cpu_s",
        "rts-robust-tuned",
        "kalpose smooth, rts-robust-tuned (cached fit)",
        "detections / CPU-s",
        50_000,
        True,
    ),
    (
        "smooth_detections_per_cpu_s",
        "hybrid-rts",
        "kalpose smooth, hybrid-rts",
        "detections / CPU-s",
        0,
        True,
    ),
    ("fit_10k_cpu_s", "ml", "noise fit, 10k windows, ML", "CPU-s", 60, False),
    ("fit_10k_cpu_s", "paper-kf", "noise fit, 10k windows, paper-kf", "CPU-s", 60, False),
    ("fit_10k_cpu_s", "paper-rts", "noise fit, 10k windows, paper-rts", "CPU-s", 60, False),
    ("fit_10k_cpu_s", "robust", "robust fit, 10k windows", "CPU-s", 60, False),
    ("env_steps_per_s", None, "KalPose-v0, raw action", "steps / s", 0, True),
    ("env_steps_per_s_kf_cv", None, "KalPose-v0, kf-cv agent", "steps / s", 8_000, True),
    ("env_steps_per_s_tuning", None, "KalPoseTuning-v0", "steps / s", 10_000, True),
)
BEGIN, END = "<!-- speed table -->", "<!-- /speed table -->"


def _fmt(v: float) -> str:
    return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"


def table(runs: list[dict[str, Any]]) -> str:
    """The markdown table of the figures in ``runs`` (later runs win), one row per measured key."""
    found: dict[tuple[str, str | None], tuple[float, int]] = {}
    for k, run in enumerate(runs):
        for key, sub, *_ in ROWS:
            v = run.get(key)
            if sub is not None:
                v = v.get(sub) if isinstance(v, dict) else None
            if isinstance(v, int | float):
                found[(key, sub)] = (float(v), k)
    lines = ["| figure | measured | target (issue #28) | run |", "|---|---:|---:|---:|"]
    for key, sub, what, unit, target, higher in ROWS:
        if (key, sub) not in found:
            continue
        v, k = found[(key, sub)]
        goal = "—"
        if target:
            met = v >= target if higher else v < target
            goal = f"{'≥' if higher else '<'} {_fmt(target)} {'✓' if met else '✗'}"
        lines.append(f"| {what} | {_fmt(v)} {unit} | {goal} | {k + 1} |")
    lines.append("")
    for k, run in enumerate(runs):
        lines.append(
            f"Run {k + 1}: `{run.get('command', '?')}` on {run.get('machine', 'an unnamed machine')}, "
            f"OMP_NUM_THREADS={run.get('threads')}."
        )
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("json", nargs="+", type=Path, help="bench.json files of benchmarks/bench.py")
    p.add_argument("--file", type=Path, default=None, help="markdown file whose speed-table block to replace")
    ns = p.parse_args(argv)
    runs = [json.loads(f.read_text()) for f in ns.json]
    text = table(runs)
    if ns.file is None:
        print(text, end="")
        return 0
    doc = ns.file.read_text()
    pattern = re.compile(re.escape(BEGIN) + r".*?" + re.escape(END), re.DOTALL)
    if not pattern.search(doc):
        p.error(f"{ns.file} has no {BEGIN} … {END} block")
    ns.file.write_text(pattern.sub(lambda _: f"{BEGIN}\n{text}{END}", doc, count=1))
    print(f"wrote the speed table into {ns.file}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
