"""What the RL trainers share (train/rl_common.py): the step budget they actually run."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from train.rl_common import Args, planned_steps, whole_batches
from train.rl_finetune import FinetuneArgs, finetune


def test_steps_round_up_to_whole_batches_and_say_so(caplog: pytest.LogCaptureFixture) -> None:
    """``tune-rl --steps 512`` ran 1,024 steps and ``finetune-rl --steps 400`` 5,120 frames without a
    word: the count is now said before training (a warning) and both numbers are stored."""
    with caplog.at_level(logging.WARNING, logger="train.rl_common"):
        assert planned_steps(Args(steps=512)) == 1024  # 8 envs × 128 steps per rollout
    assert "--steps 512 is not a whole number of batches of 1024" in caplog.text
    assert "training runs 1024 environment steps" in caplog.text
    d = FinetuneArgs()
    assert whole_batches(400, d.n_envs * d.episodes_per_env * 20, "frames") == 5120
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="train.rl_common"):
        assert planned_steps(Args(steps=2048)) == 2048
    assert caplog.text == ""


@pytest.mark.parametrize("algo", ["ppo", "torchrl-ppo"])
def test_tuner_runs_and_stores_the_announced_count(algo: str, tmp_path: Path) -> None:
    from train.rl_tune import run

    args = Args(
        algo=algo,
        scenario="linear-gaussian",
        steps=300,
        n_envs=2,
        n_steps=64,
        batch_size=64,
        n_epochs=1,
        eval_windows=8,
        eval_every=10_000,
        out=str(tmp_path),
        progress=False,
    )
    summary = run(args)
    assert summary["env_steps"] == planned_steps(args) == 384
    assert summary["steps_requested"] == 300
    meta = json.loads(next(tmp_path.glob("*.json")).read_text())
    assert meta["train"]["env_steps"] == 384


def test_finetune_runs_and_stores_the_announced_count(tmp_path: Path) -> None:
    args = FinetuneArgs(
        scenario="kitti-mono",
        steps=200,
        n_envs=2,
        episodes_per_env=4,
        minibatch_episodes=4,
        n_epochs=1,
        eval_every=10_000,
        max_windows=300,
        out=str(tmp_path),
        progress=False,
    )
    s = finetune(args)
    assert s["env_steps"] == 320 and s["steps_requested"] == 200  # batches of 2 × 4 × 20 frames
    rows = (tmp_path / "forward-rl.log.csv").read_text().splitlines()
    assert rows[-1].startswith("320,")
