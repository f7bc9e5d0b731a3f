"""``kalpose train-fused`` (train.fused): held-out windows kept out of training, fresh detector noise per
epoch, a short training that lowers the held-out loss and writes a checkpoint the agent loads, the
command recorded, and clear option errors (exit 2)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import make_agent
from kalpose_env.metrics import summarize
from train.cli import main
from train.fused import FusedTrainConfig, load_windows, losses, make_config, split_windows, to_batch

torch.set_num_threads(1)


def test_held_out_windows_and_fresh_noise() -> None:
    cfg = FusedTrainConfig()
    train, val = split_windows(cfg)
    a = load_windows(cfg, train, 10_000)
    b = load_windows(cfg, train, 10_001)
    v = load_windows(cfg, val, 99_999)
    assert a.n_windows == 1600 and v.n_windows == 400
    np.testing.assert_array_equal(a.gt, b.gt)  # the same tracks …
    assert np.abs(a.meas - b.meas).min() > 0  # … measured afresh
    assert not (set(map(tuple, a.gt[:, 0].round(9))) & set(map(tuple, v.gt[:, 0].round(9))))  # held out
    net_cfg = make_config(cfg, a)
    assert net_cfg.cv_axes == (True, True, True, False) and net_cfg.dt == pytest.approx(0.1)
    assert not net_cfg.wrap_output
    # measurement differences: noise √2 σ_R plus motion; the scales are near that (σ_R = 0.3, 0.1, 1, 0.05)
    np.testing.assert_allclose(net_cfg.scales, np.sqrt(2) * np.array([0.3, 0.1, 1.0, 0.05]), rtol=0.35)


def test_loss_is_the_mse_it_claims() -> None:
    cfg = FusedTrainConfig(filter_weight=0.0)
    ds = load_windows(cfg, split_windows(cfg)[1], 99_999).spread(50)
    from agents.fused import FusedAgent, FusedNet

    net = FusedNet(make_config(cfg, ds))
    with torch.no_grad():
        total, es, _ = losses(net, to_batch(ds), cfg)
    est = FusedAgent(net).estimate(ds)
    mse = float(np.mean((est - ds.gt) ** 2))
    assert float(total) == pytest.approx(mse, rel=1e-4) and float(es) == pytest.approx(mse, rel=1e-4)
    assert 10 * np.log10(mse) == pytest.approx(summarize(est, ds.gt)["mse_db"], abs=1e-3)


def test_short_training_lowers_the_loss(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    argv = ["train-fused", "--epochs", "2", "--max-windows", "320", "--hidden", "16", "--out", str(out)]
    assert main(argv) == 0
    ck = out / "seed0" / "fused.json"
    assert ck.is_file() and str(ck) in capsys.readouterr().out
    meta = json.loads(ck.read_text())
    hist = meta["training"]["history"]
    assert [h["epoch"] for h in hist] == [0, 1, 2]
    assert hist[2]["score"] < hist[0]["score"] - 0.01  # it learned something in 10 steps
    assert meta["training"]["best_epoch"] == min(range(3), key=lambda e: hist[e]["score"])
    assert meta["training"]["command"].startswith("kalpose train-fused --scenario linear-gaussian --seeds 0")
    assert meta["training"]["cost"]["frames"] == 2 * 320 * 20
    ref = meta["training"]["held_out_reference_db"]
    assert ref["rts-true"] < ref["kf-true"] < hist[0]["filter_db"]
    agent = make_agent("deepkalpose-fused", scenario="linear-gaussian", checkpoint=out / "seed0")
    ds = load_windows(FusedTrainConfig(), split_windows(FusedTrainConfig())[1], 99_999)
    got = summarize(agent.estimate(ds), ds.gt)["mse_db"]
    assert got == pytest.approx(hist[meta["training"]["best_epoch"]]["smooth_db"], abs=0.01)


@pytest.mark.parametrize(
    ("argv", "msg"),
    [
        (["--scenario", "kitti-pointrcnn"], "unknown value"),
        (["--epochs", "0"], "epochs"),
        (["--seeds", "x"], "seeds"),
        (["--lr", "-1"], "lr"),
    ],
)
def test_bad_options_exit_2(argv: list[str], msg: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train-fused", *argv]) == 2
    assert msg in capsys.readouterr().err


def test_config_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match="simulated"):
        FusedTrainConfig(scenario="kitti-pointrcnn")
    with pytest.raises(ValueError, match="axis_weights"):
        FusedTrainConfig(axis_weights=(1.0, 1.0, -1.0, 1.0))


def test_mono_config_and_ared_loss_are_what_they_claim() -> None:
    cfg = FusedTrainConfig(scenario="kitti-mono", loss="ared", filter_weight=0.0, missed_weight=0.25)
    ds = load_windows(cfg, split_windows(cfg)[1], 99_999).spread(120)
    net_cfg = make_config(cfg, ds)
    assert net_cfg.depth_context and net_cfg.wrap_output and net_cfg.cv_axes == (True, True, True, True)
    first = np.array([w[np.argmax(m)] for w, m in zip(ds.meas, ds.detected, strict=True)])[:, 2]
    assert net_cfg.ref_depth == pytest.approx(np.median(first), rel=1e-6)
    from agents.fused import FusedAgent, FusedNet

    net = FusedNet(net_cfg)
    with torch.no_grad():
        total, ls, _ = losses(net, to_batch(ds), cfg)
    est = FusedAgent(net).estimate(ds)
    rel = np.linalg.norm(est[..., :3] - ds.gt[..., :3], axis=-1) / np.linalg.norm(ds.gt[..., :3], axis=-1)
    dyaw = np.abs(np.remainder(est[..., 3] - ds.gt[..., 3] + np.pi, 2 * np.pi) - np.pi)
    w = np.where(ds.detected, 1.0, 0.25)
    want = float(((rel + dyaw) * w).sum() / w.sum())
    assert float(total) == pytest.approx(want, rel=1e-4) and float(ls) == pytest.approx(want, rel=1e-4)
