"""``kalpose train-hybrid`` (train.hybrid): fresh detector draws, held-out selection, a checkpoint that
``compare --weights`` scores, epoch 0 equal to the base smoother, and clear option errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents import make_agent
from kalpose_env.scenarios import scenario_sequences
from kalpose_env.windows import scenario_windows
from train.cli import main
from train.hybrid import HybridTrainConfig, split_sequences


def test_selection_sequences_are_held_out_of_training() -> None:
    train, val = split_sequences("kitti-mono")
    assert train and val and not set(train) & set(val)
    assert sorted(train + val) == sorted(scenario_sequences("kitti-mono", "subtrain") or [])
    a = scenario_windows("kitti-mono", "subtrain", sequences=train, detector_seed=10_000)
    b = scenario_windows("kitti-mono", "subtrain", sequences=train, detector_seed=10_001)
    np.testing.assert_array_equal(a.gt, b.gt)  # the same tracks …
    assert not np.allclose(
        a.meas[a.detected & b.detected], b.meas[a.detected & b.detected]
    )  # … measured afresh


@pytest.mark.parametrize(
    ("argv", "msg"),
    [
        (["--scenario", "linear-gaussian"], "unknown value 'linear-gaussian'"),
        (["--epochs", "0"], "epochs"),
        (["--seeds", "x"], "seeds"),
    ],
)
def test_bad_options_exit_2(argv: list[str], msg: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train-hybrid", *argv]) == 2
    assert msg in capsys.readouterr().err


def test_config_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match="linear-gaussian"):
        HybridTrainConfig(scenario="linear-gaussian")
    with pytest.raises(ValueError, match="draws"):
        HybridTrainConfig(draws=0)


@pytest.mark.slow
def test_train_then_score_with_weights(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    argv = ["train-hybrid", "--scenario", "kitti-mono", "--epochs", "2", "--draws", "2", "--out", str(out)]
    assert main(argv) == 0
    ck = out / "seed0" / "hybrid-rts.json"
    assert ck.is_file() and str(ck) in capsys.readouterr().out
    meta = json.loads(ck.read_text())
    hist = meta["training"]["history"]
    assert [h["epoch"] for h in hist] == [0, 1, 2]
    assert meta["training"]["best_epoch"] == min(range(3), key=lambda e: hist[e]["score"])
    assert meta["training"]["cost"]["draws"] == 2 and meta["training"]["cost"]["frames"] > 0
    # scored back through the CLI's --weights, and equal to the base where the network stayed at 0
    ds = scenario_windows("kitti-mono", "subval").spread(150)
    hyb = make_agent("hybrid-rts", scenario="kitti-mono", checkpoint=out / "seed0")
    base = make_agent("rts-robust-tuned", scenario="kitti-mono")
    h, b = hyb.estimate(ds), base.estimate(ds)
    if meta["training"]["best_epoch"] == 0:
        np.testing.assert_array_equal(h, b)
    else:
        assert np.abs(h - b).max() > 0
    assert (
        main(
            [
                "compare",
                "--scenario",
                "kitti-mono",
                "--agents",
                "hybrid-rts",
                "--weights",
                str(out / "seed0"),
                "--windows",
                "100",
                "--json",
                str(tmp_path / "r.json"),
            ]
        )
        == 0
    )
