"""``kalpose demo`` (``make demo``): the recommended path of KalPose in about three minutes on 2 cores.

Two parts, each printed as one small table, both written to ``--out``:

1. **Filtering and smoothing on the embedded synthetic scenes** (``synthetic-mono``, the paper's
   Table 2 protocol: detected frames of the subval windows): ``raw``; the classic RTS smoother with
   default noise (``rts-cv``) and with noise fitted on subtrain (``rts-cv-tuned``); the recommended
   model-based smoother ``rts-robust-tuned``; the learned correction on top of it (``hybrid-rts``);
   the paper's ``deepkalpose``; and ``rts-oracle`` (it knows the simulated detector's hidden states:
   a bound no agent can reach on real files, not a competitor). ``--out/results.md`` holds tables
   2–5 of both protocols and ``--out`` the figures.
2. **The file path on real detections**: the repository's real PointRCNN (LiDAR) result files of the
   four held-out ``kitti-pointrcnn`` sequences are smoothed by ``rts-robust-tuned`` fitted on the
   other nine sequences (what ``kalpose smooth --scenario kitti-pointrcnn`` does), then both the
   input files and the smoothed ones are scored against the KITTI labels with the official AP rules
   (what ``kalpose ap`` does). The smoothed files are in ``--out/pointrcnn-smoothed``.

It ends by saying where everything is and which command to run next. Everything runs in this
process: no command shells out to another.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

logger = logging.getLogger("kalpose.demo")

#: Part 1's agents, in table order (the recommended smoother third from the end of the model-based ones).
DEMO_AGENTS: tuple[str, ...] = (
    "raw",
    "rts-cv",
    "rts-cv-tuned",
    "rts-robust-tuned",
    "hybrid-rts",
    "deepkalpose",
    "rts-oracle",
)
#: The scenario of part 1 (embedded synthetic scenes) and of part 2 (real PointRCNN files).
DEMO_SCENARIO = "synthetic-mono"
FILES_SCENARIO = "kitti-pointrcnn"
#: The agent part 2 smooths the files with: the recommended offline smoother.
FILES_AGENT = "rts-robust-tuned"


@dataclass(frozen=True)
class DemoArgs:
    """Options of ``kalpose demo``."""

    out: Path = Path("runs/demo")
    """Folder for tables, figures and the smoothed files."""
    seed: int = 0
    """Data (scene and detector) seed."""
    windows: int | None = None
    """Score N evenly spread windows of part 1 (default: all subval windows)."""
    files: bool = True
    """Run part 2 (smoothing the PointRCNN files, then AP)."""
    retrain: bool = False
    """Retrain the EDLKF branches of ``deepkalpose`` quickly first (in ``out/train``) and use them."""
    retrain_iterations: int = 300
    """Iterations per branch with ``retrain`` (the COB gets a quarter, at least 50)."""


def retrain_branches(args: DemoArgs) -> Path:
    """Train the forward and backward EDLKF branches and the COB of ``deepkalpose`` quickly on
    synthetic-mono subtrain (in this process); returns the run directory."""
    from train.supervised.config import TrainArgs
    from train.supervised.run import run_training

    run_dir = Path(args.out) / "train"
    logger.info("retraining the EDLKF branches quickly (%d iterations)", args.retrain_iterations)
    run_training(
        TrainArgs(
            scenario=DEMO_SCENARIO,
            roles=("forward", "backward", "cob"),
            iterations=args.retrain_iterations,
            cob_iterations=max(args.retrain_iterations // 4, 50),
            out=str(run_dir),
        )
    )
    return run_dir


def _ap_row(result: Any) -> dict[str, float]:
    """AP_3D and AP_BEV at IoU 0.7, R40, easy / moderate / hard, in percent."""
    ap = result.ap("R40")
    return {
        "3d_easy": ap["3d@0.7"][0],
        "3d_moderate": ap["3d@0.7"][1],
        "3d_hard": ap["3d@0.7"][2],
        "bev_moderate": ap["bev@0.7"][1],
    }


def smooth_and_score(out: Path, agent_name: str = FILES_AGENT) -> dict[str, Any]:
    """Part 2: smooth the held-out PointRCNN files with ``agent_name`` (fitted on the other nine
    sequences), then AP of the input and of the smoothed files against the KITTI labels."""
    from agents import make_agent
    from kalpose_env.kitti_ap import evaluate_kitti_ap
    from kalpose_env.linking import LINK_PRESETS
    from kalpose_env.paths import kitti_root
    from kalpose_env.scenarios import SCENARIOS, scenario_sequences
    from train.smooth import smooth_directory
    from train.track_estimates import SmoothSettings

    scenario = SCENARIOS[FILES_SCENARIO]
    detections = scenario.default_detections()
    assert detections is not None
    sequences = scenario_sequences(FILES_SCENARIO, scenario.split) or []
    smoothed = out / "pointrcnn-smoothed"
    logger.info("part 2: smoothing %d PointRCNN files with %s …", len(sequences), agent_name)
    t0 = time.perf_counter()
    agent = make_agent(agent_name, scenario=FILES_SCENARIO, frame="camera")
    stats = smooth_directory(
        agent,
        detections,
        smoothed,
        sequences,
        SmoothSettings(link=LINK_PRESETS["lidar"]),
        None,
        overwrite=True,
    )
    seconds = time.perf_counter() - t0
    logger.info("part 2: AP of the input and the smoothed files …")
    raw_ap = _ap_row(evaluate_kitti_ap(kitti_root(), detections, sequences))
    smooth_ap = _ap_row(evaluate_kitti_ap(kitti_root(), smoothed, sequences))
    return {
        "agent": agent_name,
        "sequences": sequences,
        "summary": stats.summary(),
        "seconds": seconds,
        "ap": {"raw": raw_ap, agent_name: smooth_ap},
        "smoothed_dir": str(smoothed),
    }


def format_files_table(files: dict[str, Any]) -> str:
    """Part 2's table: AP (R40, IoU 0.7, %) of the raw and the smoothed files."""
    seqs = " ".join(f"{s:04d}" for s in files["sequences"])
    lines = [
        f"## Real PointRCNN files, held-out sequences {seqs}: smooth → AP (R40, IoU 0.7, %)",
        "",
        "| files | AP_3D easy | AP_3D moderate | AP_3D hard | AP_BEV moderate |",
        "|---|---:|---:|---:|---:|",
    ]
    for name, row in files["ap"].items():
        label = "raw detections" if name == "raw" else f"smoothed by {name}"
        lines.append(
            f"| {label} | {row['3d_easy']:.2f} | {row['3d_moderate']:.2f} | {row['3d_hard']:.2f} "
            f"| {row['bev_moderate']:.2f} |"
        )
    lines += ["", files["summary"]]
    return "\n".join(lines)


def run_demo(args: DemoArgs, agents: Sequence[str] = DEMO_AGENTS) -> dict[str, Any]:
    """Both parts; returns what was printed, as data (also written to ``out/demo.json``)."""
    from kalpose_env.atomic import atomic_write_json, atomic_write_text
    from train.evaluate import CompareArgs, report_table, run_full_report

    out = Path(args.out)
    t0 = time.perf_counter()
    logger.info("part 1: %s on %s (subval) …", ", ".join(agents), DEMO_SCENARIO)
    cargs = CompareArgs(scenario=DEMO_SCENARIO, agents=tuple(agents), seed=args.seed, windows=args.windows)
    extra = {"checkpoint": str(retrain_branches(args))} if args.retrain else None
    seeds = (0,) if args.retrain else (0, 1, 2)
    full = run_full_report(cargs, out, train_seeds=seeds, figures=True, agent_kwargs=extra)
    table2 = report_table(full, "detected")
    result: dict[str, Any] = {"table2": table2, "part1_seconds": time.perf_counter() - t0}
    if args.files:
        files = smooth_and_score(out)
        result["files"] = files
        result["files_table"] = format_files_table(files)
        atomic_write_text(out / "files.md", result["files_table"] + "\n")
    result["seconds"] = time.perf_counter() - t0
    atomic_write_json(out / "demo.json", {k: v for k, v in result.items() if k != "table2"})
    return result


def closing_lines(out: Path, files: bool) -> list[str]:
    """Where the results are and what to run next."""
    lines = [
        f"results: {out / 'results.md'} (tables 2-5, both protocols), {out / 'results.json'}, "
        f"figures {out}/fig_*.png",
    ]
    if files:
        lines.append(f"smoothed PointRCNN files: {out / 'pointrcnn-smoothed'}/ (table in {out / 'files.md'})")
    lines += [
        "next: smooth your own KITTI tracking result files with `kalpose smooth --detections DIR --out OUT` "
        "(it fits the noise to your files first, no labels needed), then `kalpose ap --detections OUT`;",
        "      compare agents with `kalpose compare --scenario kitti-mono --agents raw,rts-robust-tuned,"
        "deepkalpose`; see README.md and docs/.",
    ]
    return lines
