"""docs/guarantees.md ("Failure modes and guarantees") stays true: every test file it cites exists, and
the counts that can be read off the tests' own parameters are the ones it prints."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DOC = (ROOT / "docs" / "guarantees.md").read_text(encoding="utf-8")
SECTION = DOC[DOC.index("## Failure modes and guarantees") :]


def test_every_cited_test_file_exists() -> None:
    cited = set(re.findall(r"`((?:tests/)?[\w/]*test_\w+\.py)", SECTION))
    assert len(cited) > 15
    names = {p.name for p in (ROOT / "tests").rglob("test_*.py")}
    for c in cited:
        assert (ROOT / c).is_file() if c.startswith("tests/") else Path(c).name in names, c


def _row(start: str) -> str:
    return next(line for line in SECTION.splitlines() if line.startswith(f"| {start}"))


def test_stored_artifact_counts() -> None:
    import tests.agents.test_stored_artifacts as t

    kinds = len(t.KINDS)
    payloadless = sum(1 for v in t.KINDS.values() if not v[1])
    damages = next(
        m.args[1] for m in t.test_damage_is_refused_naming_the_file.pytestmark if m.args[0] == "damage"
    )
    refused = kinds * len(damages) - 2 * payloadless  # flip / truncate need a payload
    row = _row("**Stored artefacts**")
    assert (
        f"{refused} damaged copies → {refused} refused" in row
        and f"{kinds} renamed pairs → {kinds} load" in row
    )


def _cases_in(func: str) -> int:
    tree = ast.parse((ROOT / "tests/train/test_cli_errors.py").read_text(encoding="utf-8"))
    fn = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == func)
    assign = next(
        n for n in ast.walk(fn) if isinstance(n, ast.Assign) and ast.unparse(n.targets[0]) == "cases"
    )
    assert isinstance(assign.value, ast.List)
    return len(assign.value.elts)


def test_command_line_counts() -> None:
    import argparse

    import tests.train.test_cli_errors as t
    from train.cli import build_parser

    values = len(t.test_bad_option_values_refused_before_work.pytestmark[0].args[1])
    paths = _cases_in("test_output_paths_checked_before_work")
    row = _row("**Command line**")
    assert f"{values} values + {paths} output paths → {values + paths} refused before work" in row
    errors = len(t.test_every_library_error_is_one_clean_line.pytestmark[0].args[1]) + 4  # + 4 real cases
    assert _row("Every library error type").endswith(
        f"| {errors} → {errors} | `tests/train/test_cli_errors.py` |"
    )
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert f"| {len(sub.choices) - 1} commands (all but `fit-kf`" in _row("`--help` of every command")


def test_python_api_keyword_counts() -> None:
    import tests.kalpose_env.test_checks as t

    row = _row("**Python API keywords**")
    keywords = f"{len(t.ENV_VALUES)} + {len(t.BUILD_VALUES)} + {len(t.AGENT_VALUES)} keywords"
    assert f"{keywords} × {t.EXAMPLES} hypothesis examples, {len(t.UNCHECKED)} single cases" in row
