"""The numbers in README.md are what the cited commands print (slow: reruns the comparisons)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _module():  # benchmarks/ is not a package
    spec = importlib.util.spec_from_file_location("readme_results", ROOT / "benchmarks" / "readme_results.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_readme_has_result_tables_and_commands() -> None:
    mod = _module()
    readme = (ROOT / "README.md").read_text()
    found = {m["scenario"] for m in mod.blocks(readme)}
    assert {"synthetic-mono", "kitti-mono", "linear-gaussian"} <= found
    for m in mod.blocks(readme):
        assert f"kalpose compare --scenario {m['scenario']} --agents {m['agents']}" in readme


@pytest.mark.slow
def test_readme_tables_match_commands(tmp_path: Path) -> None:
    mod = _module()
    readme = (ROOT / "README.md").read_text()
    for m in mod.blocks(readme):
        body = mod.render(m["scenario"], tuple(m["agents"].split(",")), out=tmp_path / m["scenario"])
        assert body == m["body"], (
            f"README table of {m['scenario']} is stale: run benchmarks/readme_results.py"
        )
