"""Regenerate (or check) the results tables of README.md and docs/*.md from the commands they cite.

Each table sits between ``<!-- results scenario=S agents=a,b,c -->`` (or ``scenario=S split=P
agents=a,b,c``: ``--split P``, both protocols and intervals) and ``<!-- /results -->``, in
the README (its headline table) or in a ``docs/*.md`` file (``docs/results.md`` holds the rest). This
script runs exactly ``kalpose compare --scenario S --agents a,b,c --out runs/S`` (tables only) and
writes the Table 2 of that run (detected-frames protocol, plus the physical-limit table on
linear-gaussian) between the markers. ``--check`` recomputes and fails if a file differs: the numbers
in the documentation are what the command prints. ``make check-docs`` runs the same check as a test
(``tests/test_docs_results.py``, marker ``docs``).

    python benchmarks/readme_results.py            # rewrite the tables of README.md and docs/*.md
    python benchmarks/readme_results.py --check    # exit 1 if any table is stale
    python benchmarks/readme_results.py --only hybrid-rts   # only the tables whose agents match
    python benchmarks/readme_results.py --file docs/results.md   # only this file (repeatable)
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kalpose_env.atomic import atomic_write_text  # noqa: E402
from train import report  # noqa: E402
from train.evaluate import CompareArgs, run_full_report  # noqa: E402

MARKER = re.compile(
    r"<!-- results scenario=(?P<scenario>[\w-]+)(?: split=(?P<split>[\w-]+))?"
    r" agents=(?P<agents>[\w,-]+) -->\n"
    r"(?P<body>.*?)<!-- /results -->",
    re.S,
)


def render(scenario: str, agents: tuple[str, ...], out: Path | None = None, split: str | None = None) -> str:
    """The Markdown the README shows for one scenario (what ``--out`` writes in results.md).

    Without ``split``: Table 2 of the scenario's default split (detected frames). With ``split``
    (the README's headline, ``split=test``: the locked test split): both protocols side by side,
    then each agent's track-bootstrap 95 % interval and its paired difference to raw."""
    out_dir = out or ROOT / "runs" / (scenario if split is None else f"{scenario}-{split}")
    result = run_full_report(
        CompareArgs(scenario=scenario, agents=agents, split=split), out_dir, figures=False
    )
    rows = result["protocols"]["detected"]
    if split is None:
        text = f"{result['n_windows']} windows ({result['split']}), detected frames:\n\n" + report.table_main(
            rows
        )
    else:
        text = (
            f"{result['n_windows']} windows ({result['split']}); detected frames (the paper's protocol):\n\n"
        )
        text += report.table_main(rows)
        text += "\nall frames (missed frames scored too):\n\n" + report.table_main(result["protocols"]["all"])
        text += (
            "\nTrack-bootstrap 95 % intervals (detected frames), and the paired difference to raw:\n\n"
            + report.table_intervals(result["intervals"]["detected"])
        )
    opt = report.optimality_section(rows)
    if opt:
        text += "\n" + opt
    cost = report.table_training(rows)
    if cost:
        text += (
            "\nTraining cost (shipped files; wall time on this project's 2-core CPU, often shared):\n\n"
            + cost
        )
    return text


def blocks(text: str) -> list[re.Match[str]]:
    """The results blocks of one Markdown text, in order (``scenario``, ``agents``, ``body`` groups)."""
    return list(MARKER.finditer(text))


def documents(root: Path = ROOT) -> list[Path]:
    """The files that may hold results blocks: README.md, then every ``docs/*.md`` in name order."""
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def update(text: str, only: str | None = None) -> tuple[str, list[str]]:
    """``text`` with every block (those matching ``only``) re-rendered, and the stale blocks' names."""
    parts: list[str] = []
    pos = 0
    stale = []
    for m in blocks(text):
        agents = tuple(m["agents"].split(","))
        if only and not re.search(only, f"{m['scenario']} {m['agents']}"):
            continue
        body = render(m["scenario"], agents, split=m["split"])
        if body != m["body"]:
            stale.append(f"{m['scenario']} ({m['agents']})")
        parts += [text[pos : m.start("body")], body]
        pos = m.end("body")
    return "".join([*parts, text[pos:]]), stale


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true", help="exit 1 if a table differs; write nothing")
    p.add_argument(
        "--file",
        "--readme",
        dest="files",
        action="append",
        default=None,
        help="a Markdown file with results blocks (repeatable; default: README.md and docs/*.md)",
    )
    p.add_argument(
        "--only",
        default=None,
        help="regex: only tables whose 'scenario agents' match",
    )
    ns = p.parse_args()
    paths = [Path(f) for f in ns.files] if ns.files else documents()
    missing = [str(f) for f in paths if not f.is_file()]
    if missing:
        p.error(f"--file: no such file: {', '.join(missing)}")
    stale_all: list[str] = []
    for path in paths:
        text = path.read_text(encoding="utf-8")
        if not blocks(text):
            continue
        new, stale = update(text, ns.only)
        stale_all += [f"{path.name}: {s}" for s in stale]
        if not ns.check:
            atomic_write_text(path, new)
            print(f"updated {len(blocks(text))} table(s) in {path}")
    if ns.check:
        if stale_all:
            print("tables out of date:\n  " + "\n  ".join(stale_all))
            return 1
        print("every results table matches its command")
    return 0


if __name__ == "__main__":
    sys.exit(main())
