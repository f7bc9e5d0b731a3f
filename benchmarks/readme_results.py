"""Regenerate (or check) the results tables of README.md from the commands they cite.

Each table in the README sits between ``<!-- results scenario=S agents=a,b,c -->`` and
``<!-- /results -->``. This script runs exactly ``kalpose compare --scenario S --agents a,b,c
--out runs/S`` (tables only) and writes the Table 2 of that run (detected-frames protocol, plus the
physical-limit table on linear-gaussian) between the markers. ``--check`` recomputes and fails if
the README differs: the numbers in the README are what the command prints.

    python benchmarks/readme_results.py            # rewrite the tables
    python benchmarks/readme_results.py --check    # exit 1 if any table is stale
    python benchmarks/readme_results.py --only hybrid-rts   # only the tables whose agents match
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
    r"<!-- results scenario=(?P<scenario>[\w-]+) agents=(?P<agents>[\w,-]+) -->\n"
    r"(?P<body>.*?)<!-- /results -->",
    re.S,
)


def render(scenario: str, agents: tuple[str, ...], out: Path | None = None) -> str:
    """The Markdown the README shows for one scenario (what ``--out`` writes in results.md)."""
    out_dir = out or ROOT / "runs" / scenario
    result = run_full_report(CompareArgs(scenario=scenario, agents=agents), out_dir, figures=False)
    rows = result["protocols"]["detected"]
    text = f"{result['n_windows']} windows ({result['split']}), detected frames:\n\n" + report.table_main(
        rows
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


def blocks(readme: str) -> list[re.Match[str]]:
    return list(MARKER.finditer(readme))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--check", action="store_true")
    p.add_argument("--readme", default=str(ROOT / "README.md"))
    p.add_argument(
        "--only",
        default=None,
        help="regex: only tables whose 'scenario agents' match",
    )
    ns = p.parse_args()
    path = Path(ns.readme)
    readme = path.read_text()
    parts: list[str] = []
    pos = 0
    stale = []
    for m in blocks(readme):
        agents = tuple(m["agents"].split(","))
        if ns.only and not re.search(ns.only, f"{m['scenario']} {m['agents']}"):
            continue
        body = render(m["scenario"], agents)
        if body != m["body"]:
            stale.append(m["scenario"])
        parts += [readme[pos : m.start("body")], body]
        pos = m.end("body")
    new = "".join([*parts, readme[pos:]])
    if ns.check:
        if stale:
            print(f"README tables out of date: {', '.join(stale)}")
            return 1
        print("README tables match the commands")
        return 0
    atomic_write_text(path, new)
    print(f"updated {len(blocks(readme))} table(s) in {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
