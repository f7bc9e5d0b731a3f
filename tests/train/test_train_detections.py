"""``kalpose train`` on a detections directory (issue #14): training and held-out validation
sequences, every learned role scored back through ``compare --weights RUN``, the loss over
detected frames, and clear errors (exit 2) for a training split without detections."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import make_agent
from agents.edlkf import paper_loss
from kalpose_env.metrics import evaluate
from kalpose_env.windows import scenario_windows
from tests.train.test_detections_scenario import POINTRCNN, labels_as_results
from train.cli import main
from train.supervised import TrainArgs
from train.supervised.data import training_loss, training_windows

QUICK = [
    "--iterations",
    "4",
    "--cob-iterations",
    "4",
    "--val-every",
    "2",
    "--batch-size",
    "16",
    "--no-progress",
]


def test_train_on_a_directory_validates_on_held_out_sequences(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    det = ["--scenario", "kitti-file", "--detections", str(POINTRCNN)]
    argv = ["train", *det, "--sequences", "0", "2", "--val-sequences", "5", "--out", str(run), *QUICK]
    assert main(argv) == 0
    assert "cob: best val loss" in capsys.readouterr().out
    for role in ("forward", "backward", "cob"):
        assert (run / f"{role}.json").is_file() and (run / f"{role}.log.csv").is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["validation"] == "held-out sequences 5"
    held = scenario_windows("kitti-file", "subtrain", detections=POINTRCNN, sequences=[5])
    train = scenario_windows("kitti-file", "subtrain", detections=POINTRCNN, sequences=[0, 2])
    assert summary["n_val"] == held.n_windows and summary["n_train"] == train.n_windows
    # every learned role of the run, scored from the command line
    js = tmp_path / "r.json"
    cmp = ["compare", *det, "--sequences", "5", "--weights", str(run), "--json", str(js)]
    agents = "edlkf-forward,edlkf-backward,deepkalpose,deepkalpose-learned-cob"
    assert main([*cmp, "--agents", agents]) == 0
    res = json.loads(js.read_text())["agents"]
    for name in agents.split(","):
        agent = make_agent(name, scenario="kitti-file", checkpoint=run)
        want = evaluate(agent.estimate(held), held.gt, held.detected, held.depth, held.occlusion, "detected")
        assert res[name]["ared_pct"] == pytest.approx(want["ared_pct"], rel=1e-9)
    dbg = ["debug", *det, "--split", "subtrain", "--agent", "deepkalpose", "--weights", str(run)]
    assert main(dbg) == 0
    assert "deepkalpose on window 0: kitti sequence" in capsys.readouterr().out


def test_training_split_without_detections_is_an_error(
    kitti_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = ["--out", str(tmp_path / "run"), *QUICK]
    assert main(["train", "--scenario", "kitti-file", *out]) == 2
    assert "needs --detections" in capsys.readouterr().err.replace("\n", "")
    far = labels_as_results(kitti_root, tmp_path / "far", [4], shift=100.0)
    argv = ["train", "--scenario", "kitti-file", "--detections", str(far), "--sequences", "4", *out]
    assert main(argv) == 2
    assert "matched a ground-truth car" in capsys.readouterr().err.replace("\n", "")
    argv = ["train", "--scenario", "kitti-file", "--detections", str(POINTRCNN), "--sequences", "1", "4"]
    assert main([*argv, *out]) == 2
    assert "for sequence(s) 0001, 0004" in capsys.readouterr().err.replace("\n", "")
    argv = ["train", "--scenario", "kitti-pointrcnn", "--sequences", "0", "5", "--val-sequences", "5"]
    assert main([*argv, *out]) == 2
    assert "both training and validation" in capsys.readouterr().err
    args = TrainArgs(scenario="kitti-pointrcnn", val_sequences=(2, 3), sequences=None)
    assert sorted(set(training_windows(args).sequence.tolist())) == [0, 6, 8, 9, 16, 20]  # 17: no car
    assert not (tmp_path / "run" / "forward.json").exists()


def test_loss_over_detected_frames() -> None:
    gen = torch.Generator().manual_seed(0)
    est, gt = torch.randn(3, 5, 4, generator=gen), torch.randn(3, 5, 4, generator=gen)
    det = torch.rand(3, 5, generator=gen) > 0.4
    assert training_loss(est, gt, det, "all") == paper_loss(est, gt)
    per = np.abs((est - gt)[..., :3].numpy()).sum(-1) + 1 - np.cos((est - gt)[..., 3].numpy())
    want = per[det.numpy()].mean()
    assert float(training_loss(est, gt, det, "detected")) == pytest.approx(want, rel=1e-6)
    assert float(training_loss(est, gt, torch.zeros_like(det), "detected")) == 0.0
    with pytest.raises(ValueError, match="unknown loss_frames"):
        TrainArgs(loss_frames="missed")
