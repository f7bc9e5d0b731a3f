"""The README is the door and docs/ holds the rest: README.md stays short and leads with the "which
agent should I use" table, defines the metrics before its headline table, recommends nothing the
audits undercut; every docs/*.md is linked from it and opens with a table of contents; every relative
link (file and anchor) in README.md and docs/*.md resolves; and the commands it names exist."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
MAX_README_LINES = 300
#: The four uses the README's table answers, each with one recommended agent.
USES = (
    "offline smoothing of detection files",
    "online (causal) filtering",
    "RL research",
    "reproducing the paper",
)


def _read(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def _prose(text: str) -> str:
    """``text`` without fenced code blocks and inline code (links there are not links)."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return re.sub(r"`[^`\n]*`", "", text)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped (``-`` and ``_`` kept), spaces
    to ``-``."""
    h = re.sub(r"<[^>]+>", "", heading).strip().lower()
    return re.sub(r"[^\w\- ]", "", h).replace(" ", "-")


def headings(text: str) -> list[tuple[int, str]]:
    """(level, title) of every Markdown heading outside fenced code blocks."""
    out, fence = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fence = not fence
        elif not fence and (m := re.match(r"^(#{1,6}) (.+)$", line)):
            out.append((len(m[1]), m[2].strip()))
    return out


def anchors(text: str) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, h in headings(text):
        s = slug(h)
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(f"{s}-{n}" if n else s)
    return out


def links(text: str) -> list[str]:
    """Targets of every Markdown link and image outside code."""
    return re.findall(r"\]\(([^)\s]+)\)", _prose(text))


def _section(text: str, title: str) -> str:
    start = text.index(title)
    nxt = text.find("\n## ", start + len(title))
    return text[start : nxt if nxt > 0 else len(text)]


def test_slug_follows_github() -> None:
    assert slug("Ego motion: filter in the world frame, score in the camera frame") == (
        "ego-motion-filter-in-the-world-frame-score-in-the-camera-frame"
    )
    assert slug("Where hybrid-rts-noise's gain comes from") == "where-hybrid-rts-noises-gain-comes-from"
    assert slug("`kitti-mono`: the pair") == "kitti-mono-the-pair"


def test_readme_is_short() -> None:
    n = len(_read(README).splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines; move detail to docs/ (limit {MAX_README_LINES})"


def test_readme_which_agent_table_names_one_shipped_agent_per_use() -> None:
    from agents import agent_names, load_lazy_agents

    load_lazy_agents()
    known = set(agent_names())
    section = _section(_read(README), "## Which agent should I use")
    table = section[section.index("| use | agent |") :].split("\n\n")[0]  # the first table only
    rows = [r for r in table.splitlines() if r.startswith("| ") and not r.startswith("| use ")]
    assert [r.split("|")[1].strip() for r in rows] == list(USES)
    for row in rows:
        agent_cell = row.split("|")[2]
        names = [n for n in re.findall(r"`([\w-]+)`", agent_cell) if n in known]
        assert names, f"no shipped agent named in {agent_cell!r}"
        assert "hybrid-rts-noise" not in names and "rts-oracle" not in names, row


def test_readme_defines_metrics_before_its_headline_table() -> None:
    text = _read(README)
    glossary = text.index("## Metrics")
    first_table = text.index("| use | agent |")
    headline = text.index("<!-- results ")
    assert glossary < first_table < headline
    for term in ("ARED", "Acc(", "Mederr", "AP_3D"):
        assert term in _section(text, "## Metrics"), term


def test_readme_headline_recommends_nothing_the_audits_undercut() -> None:
    """Issues #24/#25: hybrid-rts-noise's gain leaks the simulated error, rts-oracle knows hidden
    states, and the kitti-mono fit makes PointRCNN files worse; none of them may lead."""
    text = _read(README)
    m = re.search(r"<!-- results scenario=[\w-]+(?: split=[\w-]+)? agents=([\w,-]+) -->", text)
    assert m is not None
    assert not {"hybrid-rts-noise", "rts-oracle"} & set(m[1].split(","))
    assert "--scenario kitti-pointrcnn" in text and "issue #24" in text
    for doc in (README, *DOCS):
        flat = " ".join(_read(doc).split())  # one line: a phrase may wrap
        assert "practical optimum" not in flat.replace("not a practical optimum", ""), doc.name


def test_readme_links_every_docs_file_and_docs_link_back() -> None:
    linked = {t.split("#")[0] for t in links(_read(README)) if t.startswith("docs/")}
    assert {f"docs/{p.name}" for p in DOCS if p.suffix == ".md"} <= linked
    for doc in DOCS:
        assert "](../README.md)" in _read(doc), f"{doc.name} has no link back to the README"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_docs_file_opens_with_its_contents(doc: Path) -> None:
    text = _read(doc)
    heads = headings(text)
    assert heads[0][0] == 1, f"{doc.name}: no title"
    assert heads[1] == (2, "Contents"), f"{doc.name}: the first section must be the table of contents"
    toc = _section(text, "## Contents")
    listed = re.findall(r"\]\(#([^)]+)\)", toc)
    body = text[text.index("\n## ", text.index("## Contents") + 5) :]
    wanted = [slug(h) for level, h in headings(body) if level in (2, 3)]
    assert listed == wanted, f"{doc.name}: the contents list does not match its ## / ### headings"


@pytest.mark.parametrize("doc", [README, *DOCS], ids=lambda p: p.name)
def test_every_relative_link_resolves(doc: Path) -> None:
    for target in links(_read(doc)):
        if re.match(r"[a-z]+:", target):  # https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (doc.parent / path).resolve() if path else doc
        assert dest.exists(), f"{doc.name}: link to {target} — no such file"
        if anchor:
            assert dest.suffix == ".md", f"{doc.name}: anchor into a non-Markdown file {target}"
            assert anchor in anchors(_read(dest)), f"{doc.name}: link to {target} — no such heading"


def test_docs_name_no_path_outside_the_repository() -> None:
    old = "/".join(("..", "sha" + "red"))  # spelled apart: test_paths greps the tree for it
    for doc in (README, *DOCS):
        assert old not in _read(doc), f"{doc.name} points at {old}"


def test_readme_commands_exist() -> None:
    """The README's make targets are in the Makefile, check-docs runs the docs-marked tests, and CI
    runs it after make test."""
    text = _read(README)
    makefile = _read(ROOT / "Makefile")
    for target in ("install", "demo", "test", "check-docs", "bench"):
        assert f"make {target}" in text and re.search(rf"^{re.escape(target)}:", makefile, re.M), target
    recipe = makefile[makefile.index("\ncheck-docs:") :].split("\n\n")[0]
    assert "-m docs" in recipe and "tests/test_docs_results.py" in recipe
    ci = _read(ROOT / ".ci" / "run").splitlines()
    assert ci.index("make check-docs") > ci.index("make test")
