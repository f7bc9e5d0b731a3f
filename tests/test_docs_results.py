"""The numbers of the results tables in README.md and docs/*.md are what the cited commands print.

The cheap check (normal suite): every results block sits in a file that also shows its exact
``kalpose compare`` command, the README carries its headline block, and docs/results.md the three
scenarios' Table 2. The slow check (``make check-docs``: marker ``docs``, excluded from ``make
test``) reruns every block's command through ``benchmarks/readme_results.py`` and compares.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _module() -> ModuleType:  # benchmarks/ is not a package
    spec = importlib.util.spec_from_file_location("readme_results", ROOT / "benchmarks" / "readme_results.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _blocks_by_file(mod: ModuleType) -> dict[Path, list]:
    return {p: mod.blocks(p.read_text(encoding="utf-8")) for p in mod.documents(ROOT)}


def test_documents_are_the_readme_and_every_docs_file() -> None:
    docs = _module().documents(ROOT)
    assert docs[0] == ROOT / "README.md"
    assert set(docs[1:]) == set((ROOT / "docs").glob("*.md")) and len(docs) > 5


def test_result_tables_sit_beside_their_commands() -> None:
    mod = _module()
    by_file = _blocks_by_file(mod)
    assert by_file[ROOT / "README.md"], "the README's headline table is a results block"
    found = {m["scenario"] for m in by_file[ROOT / "docs" / "results.md"]}
    assert {"synthetic-mono", "kitti-mono", "linear-gaussian"} <= found
    for path, blocks in by_file.items():
        text = path.read_text(encoding="utf-8")
        for m in blocks:
            split = f" --split {m['split']}" if m["split"] else ""
            assert f"kalpose compare --scenario {m['scenario']}{split} --agents {m['agents']}" in text, (
                f"{path.name}: the block of {m['scenario']} {m['agents']} lacks its command"
            )
            assert m["body"].strip() and "| agent |" in m["body"], f"{path.name}: empty block"


def test_update_rewrites_only_the_matching_blocks(monkeypatch: pytest.MonkeyPatch) -> None:
    """``update`` replaces each matching block's body with what ``render`` gives, keeps the rest of
    the text byte for byte and names the stale blocks (``render`` stubbed: no comparison is run)."""
    mod = _module()
    text = (
        "intro\n<!-- results scenario=a agents=x,y -->\nold a\n<!-- /results -->\nmiddle\n"
        "<!-- results scenario=b agents=z -->\nfresh b\n<!-- /results -->\nend\n"
    )
    monkeypatch.setattr(mod, "render", lambda scenario, agents, split=None: f"fresh {scenario}\n")
    new, stale = mod.update(text)
    assert new == text.replace("old a", "fresh a") and stale == ["a (x,y)"]
    new_b, stale_b = mod.update(text, only="^b ")
    assert new_b == text and stale_b == []


@pytest.mark.slow
@pytest.mark.docs
def test_docs_tables_match_commands(tmp_path: Path) -> None:
    mod = _module()
    for path, blocks in _blocks_by_file(mod).items():
        for m in blocks:
            out = tmp_path / f"{path.stem}-{m['scenario']}-{m.start()}"
            body = mod.render(m["scenario"], tuple(m["agents"].split(",")), out=out, split=m["split"])
            assert body == m["body"], (
                f"{path.relative_to(ROOT)}: the table of {m['scenario']} ({m['agents']}) is stale: "
                "run python benchmarks/readme_results.py"
            )
