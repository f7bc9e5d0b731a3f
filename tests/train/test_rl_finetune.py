"""RL fine-tuning of the EDLKF with torchrl PPO: the PPO replay equals the rollout, runs end to end."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("torchrl")

from tensordict import TensorDict

from agents.edlkf import EDLKF, EDLKFConfig, load_edlkf
from kalpose_env.windows import build_windows
from train.rl_finetune import FinetuneArgs, _episodes, check_args, finetune, make_env, val_loss
from train.rl_finetune_policy import GaussianEDLKF, build_actor
from train.rl_torchrl import _collector_class

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def windows():
    ds = build_windows("synthetic", "mono", split="subval")
    return ds.subset(np.arange(0, ds.n_windows, ds.n_windows // 16)[:16])


@pytest.mark.parametrize("role", ["forward", "backward"])
def test_episode_replay_gives_the_collected_log_probs(windows, role):
    """The PPO update replays each episode as a whole window: before any update its loc, and so
    the log-probability of the collected actions, must equal what the collector recorded
    (importance ratio exactly 1), and loc must be the batched EDLKF of the streamed window."""
    torch.manual_seed(0)
    model = EDLKF(EDLKFConfig())
    args = FinetuneArgs(role=role, n_envs=2, seed=3)
    net = GaussianEDLKF(model, args.init_std)
    env = make_env(args, windows, model)
    actor = build_actor(net, env.action_spec)
    t = windows.window
    collector = _collector_class()(env, actor, frames_per_batch=2 * 3 * t, total_frames=2 * 3 * t)
    data = next(iter(collector))
    collector.shutdown()
    eps = _episodes(data, t)
    assert eps.shape == (6, t)
    logp_key = next(k for k in eps.keys() if isinstance(k, str) and k.endswith("log_prob"))
    collected_loc = eps["loc"].clone()
    collected_lp = eps[logp_key].clone()
    net.episode_mode = True
    with torch.no_grad():
        dist = actor.get_dist(eps.clone())
    np.testing.assert_allclose(dist.mean.numpy(), collected_loc.numpy(), rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(
        dist.log_prob(eps["action"]).numpy(), collected_lp.reshape(6, t).numpy(), atol=1e-3
    )
    # loc is the EDLKF on the window in stream order (the env streams backward windows reversed)
    win = eps["window"][:, -1]
    mask = eps["window_mask"][:, -1] > 0.5
    with torch.no_grad():
        ref = model(win, mask)
    np.testing.assert_allclose(collected_loc.numpy(), ref.numpy(), rtol=1e-5, atol=1e-4)
    # the actions are samples around loc with the initial σ
    z = ((eps["action"] - collected_loc) / torch.tensor(args.init_std)).reshape(-1, 4)
    assert z.abs().max() < 6 and 0.6 < float(z.std()) < 1.4


def test_misaligned_batches_are_refused():
    td = TensorDict({"is_init": torch.zeros(2, 40, 1, dtype=torch.bool)}, batch_size=[2, 40])
    td["is_init"][:, 5] = True
    with pytest.raises(RuntimeError, match="aligned"):
        _episodes(td, 20)
    with pytest.raises(ValueError, match="multiple"):
        _episodes(td[:, :30], 20)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="role"):
        check_args(FinetuneArgs(role="sideways"))
    with pytest.raises(ValueError, match="--steps"):
        check_args(FinetuneArgs(steps=0))
    with pytest.raises(ValueError, match="--init-std"):
        check_args(FinetuneArgs(init_std=(0.1, 0.1, -1.0, 0.1)))


def test_short_finetune_from_shipped_weights(tmp_path: Path):
    """End to end on the shipped kitti-mono forward branch: curve, summary and a loadable EDLKF
    checkpoint whose held-out loss is the reported best (and never worse than supervised)."""
    args = FinetuneArgs(
        scenario="kitti-mono",
        steps=640,
        n_envs=2,
        episodes_per_env=4,
        minibatch_episodes=4,
        n_epochs=1,
        eval_every=320,
        max_windows=300,
        out=str(tmp_path),
        progress=False,
    )
    s = finetune(args)
    assert s["env_steps"] == 640
    summary = json.loads((tmp_path / "forward-rl.summary.json").read_text())
    assert summary == json.loads(json.dumps(s))
    rows = (tmp_path / "forward-rl.log.csv").read_text().splitlines()
    assert rows[0].startswith("env_steps,wall_s,val_loss") and len(rows) == 1 + 1 + 640 // 160
    assert s["val_loss_best"] <= s["val_loss_supervised"]
    model, meta = load_edlkf(tmp_path / "forward-rl")
    assert meta["role"] == "forward-rl" and meta["training"]["kind"] == "rl-finetune"
    from train.rl_finetune import split_windows

    _, val = split_windows(args)
    assert val_loss(model, val, "forward") == pytest.approx(s["val_loss_best"], rel=1e-6)
    if not s["improved"]:
        shipped, _ = load_edlkf(Path("agents/weights/kitti-mono_forward"))
        for a, b in zip(model.state_dict().values(), shipped.state_dict().values(), strict=True):
            assert torch.equal(a, b)


def test_short_finetune_on_the_iou3d_reward(tmp_path: Path):
    """``reward="iou3d"``: outputs ``forward-rl-iou3d``, the env pays 0/1 hits (episode returns are
    hit counts in [0, T]) and model selection reads the held-out miss rate, 1 − the 3D-IoU>0.7 rate of
    the deterministic EDLKF over all frames; bad rewards are refused by name."""
    from kalpose_env.metrics import iou3d_hit
    from train.rl_finetune import split_windows

    args = FinetuneArgs(
        scenario="kitti-mono",
        reward="iou3d",
        steps=640,
        n_envs=2,
        episodes_per_env=4,
        minibatch_episodes=4,
        n_epochs=1,
        eval_every=320,
        max_windows=300,
        out=str(tmp_path),
        progress=False,
    )
    s = finetune(args)
    assert s["role"] == "forward-rl-iou3d" and s["reward"] == "iou3d"
    model, meta = load_edlkf(tmp_path / "forward-rl-iou3d")
    assert meta["role"] == "forward-rl-iou3d" and meta["training"]["reward"] == "iou3d"
    _, val = split_windows(args)
    supervised, _ = load_edlkf(Path("agents/weights/kitti-mono_forward"))
    with torch.no_grad():
        est = (
            supervised(torch.tensor(val.meas, dtype=torch.float32), torch.tensor(val.detected))
            .double()
            .numpy()
        )
    miss = 1.0 - iou3d_hit(est, val.gt, val.dims).mean()
    assert s["val_loss_supervised"] == pytest.approx(miss, abs=1e-9)
    assert val_loss(model, val, "forward", "iou3d") == pytest.approx(s["val_loss_best"], rel=1e-6)
    assert s["val_loss_best"] <= s["val_loss_supervised"]
    rows = list(csv.DictReader((tmp_path / "forward-rl-iou3d.log.csv").open()))
    returns = [float(r["train_episode_return"]) for r in rows if r["train_episode_return"]]
    assert returns and all(0.0 <= v <= 20.0 for v in returns)
    with pytest.raises(ValueError, match="unknown reward 'ap'"):
        check_args(FinetuneArgs(reward="ap"))
