"""Table 1 of ``compare --out``: the AP of raw and smoothed detections equals the AP of the files
``kalpose detect`` / ``kalpose smooth`` write, and the other tables stay exactly as they were."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agents import make_agent
from kalpose_env.kitti_ap import evaluate_kitti_ap
from kalpose_env.linking import LINK_PRESETS
from kalpose_env.paths import data_root
from kalpose_env.simulated_detections import write_mono_detections
from kalpose_env.windows import build_windows
from train.ap_table import format_ap_section, link_preset
from train.evaluate import CompareArgs, run_full_report
from train.smooth import smooth_directory
from train.track_estimates import SmoothSettings

DATA = data_root()
POINTRCNN = DATA / "detections" / "pointrcnn"


def _strip_seconds(d):  # type: ignore[no-untyped-def]
    if isinstance(d, dict):
        return {k: _strip_seconds(v) for k, v in d.items() if k != "seconds"}
    if isinstance(d, list):
        return [_strip_seconds(x) for x in d]
    return d


def test_table1_is_the_ap_of_the_written_files(kitti_root: Path, tmp_path: Path) -> None:
    seqs = (4, 12)
    args = CompareArgs(scenario="kitti-mono", agents=("raw", "rts-cv-tuned"), sequences=seqs, seed=1)
    res = run_full_report(args, tmp_path / "a", figures=False)
    ap = res["ap"]
    assert ap["sequences"] == list(seqs) and ap["link"] == "mono"
    # raw: the AP of `kalpose detect`'s files of the same seed
    write_mono_detections(tmp_path / "det", kitti_root, seqs, seed=1)
    raw = evaluate_kitti_ap(kitti_root, tmp_path / "det", seqs).to_dict()
    assert ap["agents"]["raw"]["R40"] == raw["R40"] and ap["agents"]["raw"]["R11"] == raw["R11"]
    for p in (tmp_path / "det").iterdir():
        assert (tmp_path / "a" / "detections" / "raw" / p.name).read_bytes() == p.read_bytes()
    # smoothed: the AP of `kalpose smooth`'s files with the same agent
    agent = make_agent("rts-cv-tuned", scenario="kitti-mono")  # its default frame, as compare runs it
    ego = kitti_root / "ego_poses" if agent.frame == "world" else None
    smooth_directory(
        agent,
        tmp_path / "det",
        tmp_path / "sm",
        seqs,
        SmoothSettings(link=LINK_PRESETS["mono"]),
        ego_poses=ego,
    )
    sm = evaluate_kitti_ap(kitti_root, tmp_path / "sm", seqs).to_dict()
    assert ap["agents"]["rts-cv-tuned"]["R40"] == sm["R40"]
    md = (tmp_path / "a" / "results.md").read_text()
    assert "## Table 1 — KITTI 3D detection AP" in md and f"{sm['R40']['3d@0.7'][1]:.2f}" in md
    # the other tables are exactly what compare writes without Table 1
    res_b = run_full_report(args, tmp_path / "b", figures=False, ap=False)
    assert "ap" not in res_b
    a = json.loads((tmp_path / "a" / "results.json").read_text())
    b = json.loads((tmp_path / "b" / "results.json").read_text())
    a.pop("ap")
    assert _strip_seconds(a) == _strip_seconds(b)
    assert md.split("\n## Table 1")[0] == (tmp_path / "b" / "results.md").read_text()


def test_link_preset_follows_the_detector_precision(kitti_root: Path) -> None:
    lidar = build_windows("kitti", "file", 20, 1, "subtrain", 0, sequences=[6, 8], detections=str(POINTRCNN))
    mono = build_windows("kitti", "mono", 20, 1, "subtrain", 0, sequences=[6, 8])
    assert link_preset("file", lidar) == "lidar"
    assert link_preset("file", mono) == "mono"  # monocular-grade errors in result files
    assert link_preset("mono", lidar) == "mono" and link_preset("file", None) == "mono"


def test_format_marks_the_best_and_seed_spread() -> None:
    def entry(v: float, n: int = 1) -> dict:
        r40 = {k: [v, v - 1, v - 2] for k in ("3d@0.7", "bev@0.7", "3d@0.5", "bev@0.5")}
        out = {"R40": r40, "n_seeds": n}
        if n > 1:
            out["R40_std"] = {k: [0.5, 0.25, 0.125] for k in r40}
            out["smoothed_fraction"] = 0.6
        return out

    ap = {
        "detections": "x",
        "link": "mono",
        "sequences": [1],
        "n_images": 3,
        "n_gt": [1, 2, 3],
        "agents": {"raw": entry(10.0), "deep": entry(12.0, 3)},
    }
    text = format_ap_section(ap)
    assert "| raw | 9.00 | 9.00 | 9.00 | 9.00 | +0.00 | – |" in text
    assert (
        "| deep | **11.00 ± 0.25** | **11.00 ± 0.25** | **11.00 ± 0.25** | **11.00 ± 0.25** | +2.00 | 60 % |"
        in text
    )
    assert text.count("**12.00 ± 0.50**") == 4 and "mono association gates" in text


def test_table1_refuses_files_for_no_evaluated_sequence(tmp_path: Path) -> None:
    args = CompareArgs(scenario="kitti-file", agents=("raw",), detections=str(POINTRCNN), split="subval")
    with pytest.raises(FileNotFoundError, match="no result file in"):
        run_full_report(args, tmp_path, figures=False)


def test_table1_on_the_locked_test_scores_the_test_draw(kitti_root: Path, tmp_path: Path) -> None:
    """``--split test``: the raw files are the locked test's fresh noise draw (not the subval draw
    that fits were tuned on), and the label counts are there without a raw row."""
    from kalpose_env.scenarios import locked_test_build
    from train.ap_table import ap_results

    seqs = (4,)
    args = CompareArgs(scenario="kitti-mono", agents=("rts-cv-tuned",), sequences=seqs, split="test")
    ap = ap_results(args, {"scenario": "kitti-mono"}, tmp_path / "a")
    test_seed = locked_test_build("kitti-mono", 0)[2]
    assert f"detector seed {test_seed}" in ap["detections"]
    write_mono_detections(tmp_path / "det", kitti_root, seqs, seed=test_seed)
    for p in (tmp_path / "det").iterdir():
        assert (tmp_path / "a" / "detections" / "raw" / p.name).read_bytes() == p.read_bytes()
    gt = evaluate_kitti_ap(kitti_root, tmp_path / "det", seqs)
    assert ap["n_images"] == gt.n_images > 0 and ap["n_gt"] == list(gt.n_gt)
