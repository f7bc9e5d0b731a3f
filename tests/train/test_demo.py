"""``kalpose demo`` (train.demo): the recommended agents on synthetic-mono, then the repository's real
PointRCNN files smoothed and scored with AP, and a closing that says where everything is."""

from __future__ import annotations

from pathlib import Path

import pytest

from train.demo import DEMO_AGENTS, FILES_AGENT, DemoArgs, closing_lines, format_files_table, run_demo


def test_demo_leads_with_the_recommended_agents_beside_the_paper() -> None:
    # the recommended offline smoother, its learned correction, the paper's DeepKalPose, raw and RTS
    for name in ("raw", "rts-cv", "rts-robust-tuned", "hybrid-rts", "deepkalpose"):
        assert name in DEMO_AGENTS
    assert FILES_AGENT == "rts-robust-tuned"


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("demo")
    return out, run_demo(DemoArgs(out=out, windows=40), agents=("raw", "rts-cv", "rts-robust-tuned"))


def test_demo_prints_table2_and_the_smooth_then_ap_table(demo: tuple[Path, dict]) -> None:
    out, result = demo
    table = result["table2"]
    for name in ("raw", "rts-cv", "rts-robust-tuned"):
        assert f"| {name} " in table or f"| {name}|" in table
    files = result["files"]
    assert files["sequences"] == [5, 7, 10, 19]  # kitti-pointrcnn's held-out sequences
    raw, smoothed = files["ap"]["raw"], files["ap"][FILES_AGENT]
    # the recommended smoother fitted on the other nine sequences improves the real LiDAR files
    assert smoothed["3d_moderate"] > raw["3d_moderate"]
    text = format_files_table(files)
    assert "raw detections" in text and f"smoothed by {FILES_AGENT}" in text
    assert (out / "files.md").read_text(encoding="utf-8").strip() == result["files_table"].strip()
    smoothed_files = sorted((out / "pointrcnn-smoothed").glob("*.txt"))
    assert [p.name for p in smoothed_files] == ["0005.txt", "0007.txt", "0010.txt", "0019.txt"]
    assert (out / "results.md").is_file() and (out / "demo.json").is_file()


def test_demo_closing_names_existing_outputs_and_the_next_command(demo: tuple[Path, dict]) -> None:
    out, _ = demo
    text = "\n".join(closing_lines(out, files=True))
    assert str(out / "results.md") in text and "kalpose smooth" in text and "kalpose ap" in text
    assert "next:" in text
