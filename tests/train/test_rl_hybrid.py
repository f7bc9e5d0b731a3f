"""RL fine-tuning of hybrid-rts (train.rl_hybrid): the fast same-size IoU against the devkit boxes, the
leave-one-out advantages and the PPO loss against their closed forms, the policy starting exactly at
the supervised network, a short run that writes a loadable checkpoint and its curve, option errors."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import agent_names, make_agent
from agents.checkpoint import CheckpointError
from agents.deepkalpose.shipped import role_path
from agents.frame import default_frame
from agents.hybrid import HYBRID_ROLE, HybridAgent, HybridConfig, HybridNet, load_hybrid_net, rl_role
from agents.hybrid.network import apply_correction, hybrid_features
from kalpose_env.boxes import iou3d_pairs, make_boxes, same_size_iou3d
from kalpose_env.metrics import acc_hit, iou3d_hit
from kalpose_env.windows import scenario_windows
from train.cli import main
from train.rl_hybrid import (
    CURVE_FIELDS,
    GaussianHybrid,
    RLHybridConfig,
    estimates,
    finetune_hybrid,
    hit_reward,
    loo_advantages,
    make_data,
    mean_actions,
    ppo_loss,
)


def _pairs(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gt = np.c_[rng.normal(0, 5, n), rng.normal(1.5, 0.1, n), rng.uniform(5, 50, n), rng.uniform(-3, 3, n)]
    est = gt + rng.normal(0, [0.3, 0.1, 0.6, 0.3], (n, 4))
    est[:50] = gt[:50]  # identical boxes
    est[50:100, 3] += math.pi / 2  # crossed
    est[100:150] = gt[100:150] + np.array([0.0, 0.0, 0.0, math.pi])  # flipped: the same box
    est[150:200, 0] += 10.0  # apart
    dims = np.c_[rng.uniform(1.2, 2.0, n), rng.uniform(1.4, 2.0, n), rng.uniform(3.0, 5.0, n)]
    return est, gt, dims


def test_same_size_iou_is_the_devkit_iou() -> None:
    est, gt, dims = _pairs(4000)
    ref = iou3d_pairs(make_boxes(est, dims), make_boxes(gt, dims))
    got = same_size_iou3d(est, gt, dims)
    np.testing.assert_allclose(got, ref, atol=1e-9)
    np.testing.assert_allclose(got[:50], 1.0, atol=1e-12)
    np.testing.assert_allclose(got[100:150], 1.0, atol=1e-9)
    assert (got[150:200] == 0).all()
    assert 0.05 < (ref > 0.7).mean() < 0.95  # the threshold is exercised
    np.testing.assert_array_equal(hit_reward("iou3d", est, gt, dims), iou3d_hit(est, gt, dims).astype(float))
    np.testing.assert_array_equal(hit_reward("acc", est, gt, dims), acc_hit(est, gt).astype(float))
    # a pure shift along the length axis of an axis-aligned box: IoU = (l − s) / (l + s)
    g = np.array([[0.0, 1.5, 20.0, 0.0]])
    e = g + np.array([[0.5, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(same_size_iou3d(e, g, np.array([[1.5, 1.6, 4.0]])), [3.5 / 4.5], rtol=1e-12)
    with pytest.raises(ValueError, match="dims"):
        same_size_iou3d(est, gt, dims[:, :2])


def test_loo_advantages_closed_form() -> None:
    r = np.array([[[1.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 0.0, 1.0]]])  # (1, K=4, T=3)
    a = loo_advantages(r)
    np.testing.assert_allclose(a[0, :, 0], [1 - 1 / 3, -2 / 3, 1 - 1 / 3, -2 / 3])
    np.testing.assert_array_equal(a[0, :, 1:], 0.0)  # every sample agrees: no signal
    np.testing.assert_allclose(a.sum(axis=1), 0.0, atol=1e-12)
    two = loo_advantages(np.array([[[1.0], [0.0]]]))
    np.testing.assert_array_equal(two[0, :, 0], [1.0, -1.0])


def test_ppo_loss_at_ratio_one_is_the_reinforce_gradient() -> None:
    g = torch.Generator().manual_seed(0)
    logp = torch.randn(3, 2, 5, generator=g, dtype=torch.float64)
    adv = torch.randn(3, 2, 5, generator=g, dtype=torch.float64)
    mask = (torch.rand(3, 2, 5, generator=g) > 0.3).double()
    new = logp.clone().requires_grad_(True)
    loss = ppo_loss(new, logp, adv, mask, 0.2)
    assert float(loss.detach()) == pytest.approx(float(-(adv * mask).sum() / mask.sum()), abs=1e-12)
    loss.backward()
    assert new.grad is not None
    torch.testing.assert_close(new.grad, -adv * mask / mask.sum())
    # a ratio beyond 1 + ε with A > 0 (or below 1 − ε with A < 0) is clipped: no gradient
    far = (logp + 0.5 * torch.sign(adv)).requires_grad_(True)
    ppo_loss(far, logp, adv, mask, 0.2).backward()
    assert far.grad is not None
    assert float(far.grad.abs().max()) == 0.0


def test_gaussian_log_prob_is_the_normal_density() -> None:
    pol = GaussianHybrid(HybridNet(HybridConfig(hidden=8, layers=1)), (0.1, 0.05, 0.15, 0.2))
    g = torch.Generator().manual_seed(1)
    mean, act = torch.randn(2, 3, 4, generator=g), torch.randn(2, 3, 4, generator=g)
    want = torch.distributions.Normal(mean, pol.log_std.exp()).log_prob(act).sum(-1)
    torch.testing.assert_close(pol.log_prob(act, mean), want)


def test_policy_mean_starts_at_the_supervised_hybrid() -> None:
    net, _ = load_hybrid_net(role_path(HYBRID_ROLE, "kitti-mono", None, 0))
    ds = scenario_windows("kitti-mono", "subval").spread(40)
    rng = np.random.default_rng(0)
    base = np.asarray(ds.gt, dtype=np.float64) + rng.normal(0, [0.3, 0.05, 0.6, 0.05], ds.gt.shape)
    d = make_data(ds, base)
    pol = GaussianHybrid(net, (0.1, 0.05, 0.15, 0.15))
    mu = mean_actions(pol, d.feats)
    with torch.no_grad():
        delta = net(torch.from_numpy(hybrid_features(ds.meas, ds.detected, base, ds.T_world_cam))).numpy()
    np.testing.assert_allclose(mu, delta, atol=0)
    assert np.abs(mu).max() > 0  # a trained network, not the zero start
    est, ref = estimates(net, d, mu), apply_correction(base, delta, net.config)
    np.testing.assert_allclose(est[..., :3], ref[..., :3], atol=1e-9)
    np.testing.assert_allclose(np.cos(est[..., 3] - ref[..., 3]), 1.0, atol=1e-9)
    agent = HybridAgent(net, None, {}, "test")  # type: ignore[arg-type]
    np.testing.assert_allclose(
        agent.correct(ds.meas, ds.detected, base, ds.T_world_cam)[..., :3], est[..., :3]
    )


def test_short_run_writes_a_loadable_checkpoint_and_curve(tmp_path: Path) -> None:
    cfg = RLHybridConfig(max_windows=40, iterations=2, windows_per_iter=16, draws=2, minibatch=8, samples=2)
    path = finetune_hybrid(cfg, tmp_path)
    assert path == tmp_path / "hybrid-rts-rl-iou3d.json"
    meta = json.loads(path.read_text())
    cost = meta["training"]["cost"]
    assert cost["env_steps"] > 0 and cost["frames"] == 2 * 16 * 20 * cfg.ppo_epochs
    assert cost["supervised"]["wall_s"] > 0 and cost["total_wall_s"] >= cost["wall_s"]
    with (tmp_path / "hybrid-rts-rl-iou3d.log.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == list(CURVE_FIELDS) and [int(r["iteration"]) for r in rows] == [0, 1, 2]
    best = meta["training"]["best_iteration"]
    assert float(rows[best]["val_hit_pct"]) == max(float(r["val_hit_pct"]) for r in rows)
    assert meta["training"]["improved"] == (best > 0)
    net, _ = load_hybrid_net(path)
    start, _ = load_hybrid_net(role_path(HYBRID_ROLE, "kitti-mono", None, 0))
    pairs = zip(net.state_dict().values(), start.state_dict().values(), strict=True)
    same = all(torch.equal(a, b) for a, b in pairs)
    assert same == (best == 0)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no checkpoint for 'hybrid-rts-rl-iou3d'"):
        make_agent("hybrid-rts-rl-iou3d", scenario="kitti-mono", checkpoint=tmp_path / "empty")


def test_agent_names_and_config_errors() -> None:
    assert {rl_role("iou3d"), rl_role("acc")} <= set(agent_names())
    # the RL weights correct the world-frame base, as hybrid-rts does (the camera frame costs 3 points)
    assert (
        default_frame(rl_role("iou3d"))
        == default_frame(rl_role("acc"))
        == default_frame(HYBRID_ROLE)
        == "world"
    )
    with pytest.raises(ValueError, match="reward"):
        rl_role("paper")
    with pytest.raises(ValueError, match="linear-gaussian"):
        RLHybridConfig(scenario="linear-gaussian")
    with pytest.raises(ValueError, match="samples"):
        RLHybridConfig(samples=1)
    with pytest.raises(ValueError, match="init_std"):
        RLHybridConfig(init_std=(0.1, 0.0, 0.1, 0.1))
    with pytest.raises(ValueError, match="reward"):
        RLHybridConfig(reward="paper")


@pytest.mark.parametrize(
    ("argv", "msg"),
    [
        (["--scenario", "linear-gaussian"], "unknown value"),
        (["--reward", "paper"], "unknown value"),
        (["--samples", "1"], "samples"),
        (["--clip", "1.5"], "clip"),
        (["--seeds", "x"], "seeds"),
        (["--init-std", "0.1", "0.1", "0.1"], "init-std"),
    ],
)
def test_bad_options_exit_2(argv: list[str], msg: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["finetune-rl-hybrid", *argv]) == 2
    assert msg in capsys.readouterr().err
