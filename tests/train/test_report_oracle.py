"""The gap to rts-oracle in the report: present only with rts-oracle among the agents, the other
tables' content unchanged by it, and the gaps the numbers they claim."""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import pytest

from kalpose_env.windows import build_windows
from train import agent_runs, report
from train.evaluate import format_table


@pytest.fixture(scope="module")
def result() -> dict[str, Any]:
    ds = build_windows("kitti", "mono", split="subval", seed=0).spread(200)
    gt = np.asarray(ds.gt)
    runs = [
        agent_runs.AgentRun("raw", [np.asarray(ds.meas)], [], 0.0),
        agent_runs.AgentRun("rts-cv-tuned", [gt + 0.3], [], 0.0),
        agent_runs.AgentRun("rts-oracle", [gt + 0.1], [], 0.0),
        agent_runs.AgentRun("learned", [gt + 0.05, gt + 0.2], [0, 1], 0.0),
    ]
    protocols = agent_runs.score_runs(runs, ds)
    return {
        "scenario": "kitti-mono",
        "split": "subval",
        "n_windows": 200,
        "window": 20,
        "protocols": protocols,
    }


def _renamed(result: dict[str, Any], old: str, new: str) -> dict[str, Any]:
    protocols = {
        p: {(new if n == old else n): r for n, r in rows.items()} for p, rows in result["protocols"].items()
    }
    return {**result, "protocols": protocols}


def _strip_oracle(md: str) -> str:
    """results.md with the oracle's additions taken out: its sections and its columns."""
    md = re.sub(r"\n## Gap to the oracle.*?(?=\n## |\Z)", "", md, flags=re.S)
    out = []
    cols: list[int] = []
    for line in md.split("\n"):
        if line.startswith("| agent") or line.startswith("| branch"):
            cells = line.split(" | ")
            cols = [i for i, c in enumerate(cells) if "×rts-oracle" in c]
        if line.startswith("|") and cols:
            cells = line.strip("|").split("|")
            line = "|" + "|".join(c for i, c in enumerate(cells) if i not in cols) + "|"
        elif not line.startswith("|"):
            cols = []
        out.append(line)
    return "\n".join(out)


def test_without_the_oracle_the_tables_are_unchanged(result: dict[str, Any]) -> None:
    with_oracle = report.format_report(result)
    assert "## Gap to the oracle" in with_oracle and "ARED ×rts-oracle" in with_oracle
    # the same rows under another name: the report as it was before the oracle existed
    before = report.format_report(_renamed(result, "rts-oracle", "rts-0racle")).replace(
        "rts-0racle", "rts-oracle"
    )
    assert "Gap to the oracle" not in before and "×rts-oracle" not in before
    assert _strip_oracle(with_oracle) == before
    raw_only = {"raw": result["protocols"]["detected"]["raw"]}
    plain = format_table(
        {"scenario": "s", "split": "v", "protocol": "detected", "n_windows": 1, "agents": raw_only}
    )
    assert "×rts-oracle" not in plain and plain.splitlines()[2].count("|") == 8


def test_gap_numbers(result: dict[str, Any]) -> None:
    rows = result["protocols"]["detected"]
    o, raw, cv = rows["rts-oracle"], rows["raw"], rows["rts-cv-tuned"]
    sec = report.oracle_section(rows)
    assert sec is not None
    line = next(x for x in sec.splitlines() if x.startswith("| rts-cv-tuned "))
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[2] == f"{cv['ared_pct'] - o['ared_pct']:+.3f}"
    assert cells[3] == f"{cv['ared_pct'] / o['ared_pct']:.3f}"
    left = 100 * (cv["ared_pct"] - o["ared_pct"]) / (raw["ared_pct"] - o["ared_pct"])
    assert cells[4] == f"{left:.1f} %"
    assert cells[6] == f"{cv['mederr_deg'] - o['mederr_deg']:+.3f}"
    assert cells[8] == f"{cv['acc_pi6_pct'] - o['acc_pi6_pct']:+.3f}"
    raw_line = next(x for x in sec.splitlines() if x.startswith("| raw "))
    oracle_line = next(x for x in sec.splitlines() if x.startswith("| rts-oracle "))
    assert "| 100.0 % |" in raw_line and "| 0.0 % |" in oracle_line and "| 1.000 |" in oracle_line
    # Table 2 and the per-bin tables: ARED × the oracle's
    main = report.table_main(rows)
    assert main.splitlines()[0].endswith("| ARED ×rts-oracle |")
    assert next(x for x in main.splitlines() if x.startswith("| rts-cv-tuned ")).endswith(
        f"| {cv['ared_pct'] / o['ared_pct']:.3f} |"
    )
    depth = report.table_breakdown(rows, "by_depth", {"0-40m": "0-40m", "40m+": "40m+"})
    far = cv["by_depth"]["40m+"]["ared_pct"] / o["by_depth"]["40m+"]["ared_pct"]
    assert next(x for x in depth.splitlines() if x.startswith("| rts-cv-tuned ")).endswith(f"| {far:.3f} |")
    table = format_table(
        {"scenario": "s", "split": "v", "protocol": "detected", "n_windows": 1, "agents": rows}
    )
    assert next(x for x in table.splitlines() if x.startswith("| rts-cv-tuned ")).endswith(
        f"| {cv['ared_pct'] / o['ared_pct']:.3f} |"
    )
