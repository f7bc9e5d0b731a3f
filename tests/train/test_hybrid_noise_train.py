"""``kalpose train-hybrid-noise`` (train.hybrid_noise): clear option errors, the level chosen on the held-out
score, and (slow) a training whose checkpoint ``compare --weights`` scores, equal to the base when it
selects epoch 0."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import make_agent
from agents.hybrid.noise import NoiseNet
from agents.kalman.robust_fit import RobustSwitches, fit_robust
from kalpose_env.windows import build_windows, scenario_windows
from train.cli import main
from train.hybrid_noise import LEVEL_GRID, NoiseTrainConfig, held_out_score, prepare, select_level


@pytest.mark.parametrize(
    ("argv", "msg"),
    [
        (["--scenario", "linear-gaussian"], "unknown value 'linear-gaussian'"),
        (["--epochs", "0"], "epochs"),
        (["--seeds", "x"], "seeds"),
    ],
)
def test_bad_options_exit_2(argv: list[str], msg: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train-hybrid-noise", *argv]) == 2
    assert msg in capsys.readouterr().err


def test_config_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match="linear-gaussian"):
        NoiseTrainConfig(scenario="linear-gaussian")
    with pytest.raises(ValueError, match="draws"):
        NoiseTrainConfig(draws=0)
    with pytest.raises(ValueError, match="lr"):
        NoiseTrainConfig(lr=0.0)


def test_select_level_takes_the_best_held_out_score() -> None:
    train = build_windows("kitti", "mono", split="subtrain", seed=0).spread(200)
    model = fit_robust(
        train.meas,
        train.detected,
        train.gt,
        RobustSwitches(),
        grid=np.array([1.0]),
        T_world_cam=train.T_world_cam,
    )
    from agents.kalman.robust_agent import RobustAgent

    base = RobustAgent(lambda world: model, smoother=True)
    val = prepare(model, base, build_windows("kitti", "mono", split="subval", seed=0).spread(120))
    net = NoiseNet()
    level, rows = select_level(net, model, val)
    assert [r["level"] for r in rows] == sorted(LEVEL_GRID)
    best = min(rows, key=lambda r: r["score"])
    assert level == best["level"] and float(net.level) == pytest.approx(level)
    # the stored level is what the agent then runs with: the same held-out score again
    assert held_out_score(net, model, val)["score"] == pytest.approx(best["score"], rel=1e-12)
    with torch.no_grad():
        net.level.zero_()
    assert held_out_score(net, model, val)["score"] == pytest.approx(
        next(r["score"] for r in rows if r["level"] == 0.0), rel=1e-12
    )


@pytest.mark.slow
def test_train_then_score_with_weights(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    argv = [
        "train-hybrid-noise",
        "--scenario",
        "kitti-mono",
        "--epochs",
        "2",
        "--draws",
        "2",
        "--hidden",  # a small network and large batches: the test checks the plumbing, not the gain
        "8",
        "--batch-size",
        "1024",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    ck = out / "seed0" / "hybrid-rts-noise.json"
    assert ck.is_file() and str(ck) in capsys.readouterr().out
    meta = json.loads(ck.read_text())
    hist = meta["training"]["history"]
    assert [h["epoch"] for h in hist] == [0, 1, 2]
    assert meta["training"]["best_epoch"] == min(range(3), key=lambda e: hist[e]["score"])
    assert meta["training"]["cost"]["draws"] == 2 and meta["training"]["cost"]["frames"] > 0
    ds = scenario_windows("kitti-mono", "subval").spread(150)
    agent = make_agent("hybrid-rts-noise", scenario="kitti-mono", checkpoint=out / "seed0")
    base = make_agent("rts-robust-tuned", scenario="kitti-mono")
    a, b = agent.estimate(ds), base.estimate(ds)
    if meta["training"]["best_epoch"] == 0:
        np.testing.assert_array_equal(a, b)
        assert meta["training"]["level"] == 0.0
    else:
        assert np.abs(a - b).max() > 0 and meta["training"]["level"] in LEVEL_GRID
    argv = [
        "compare",
        "--scenario",
        "kitti-mono",
        "--agents",
        "hybrid-rts-noise",
        "--weights",
        str(out / "seed0"),
    ]
    assert main([*argv, "--windows", "100", "--json", str(tmp_path / "r.json")]) == 0
    res = json.loads((tmp_path / "r.json").read_text())
    assert "hybrid-rts-noise" in json.dumps(res)
