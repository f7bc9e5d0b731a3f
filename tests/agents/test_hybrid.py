"""hybrid-rts (agents.hybrid): an untrained network is the base smoother bit for bit, in both frames;
features are finite and zero where nothing was measured; checkpoints round-trip and refuse edits;
a base that fits to other numbers warns; the training loss is the metric it claims to be."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from agents.checkpoint import CheckpointError, save_tensors
from agents.frame import WorldFrameAgent
from agents.hybrid import HYBRID_KIND, HybridAgent, HybridConfig, HybridNet, apply_correction, hybrid_features
from agents.hybrid.agent import load_hybrid_net, model_fingerprint
from agents.hybrid.network import N_FEATURES, base_depth
from agents.kalman.robust_agent import RobustAgent
from agents.kalman.robust_fit import RobustSwitches, fit_robust
from kalpose_env.metrics import summarize
from kalpose_env.windows import build_windows
from train.hybrid import Batch, evaluate, frame_losses, make_batch


@pytest.fixture(scope="module")
def data():  # type: ignore[no-untyped-def]
    train = build_windows("kitti", "mono", split="subtrain", seed=0).spread(300)
    model = fit_robust(
        train.meas,
        train.detected,
        train.gt,
        RobustSwitches(),
        grid=np.array([1.0]),
        T_world_cam=train.T_world_cam,
    )
    base = RobustAgent(lambda world: model, smoother=True)
    ds = build_windows("kitti", "mono", split="subval", seed=0).spread(200)
    return base, ds, model


def _random_net(seed: int = 0) -> HybridNet:
    torch.manual_seed(seed)
    net = HybridNet(HybridConfig(hidden=8, layers=1))
    with torch.no_grad():
        net.out.weight.normal_(0.0, 0.5)
        net.out.bias.normal_(0.0, 0.5)
    return net


def test_untrained_network_is_the_base_smoother_exactly(data) -> None:  # type: ignore[no-untyped-def]
    base, ds, _ = data
    agent = HybridAgent(HybridNet(), base, {}, "test")
    world = WorldFrameAgent(agent).estimate(ds)
    ref = WorldFrameAgent(base).estimate(ds)
    np.testing.assert_array_equal(world, ref)
    np.testing.assert_array_equal(
        agent.estimate_arrays(ds.meas, ds.detected), base.estimate_arrays(ds.meas, ds.detected)
    )


def test_features_are_finite_and_zero_where_missed(data) -> None:  # type: ignore[no-untyped-def]
    base, ds, _ = data
    b = WorldFrameAgent(base).estimate(ds)
    meas = np.array(ds.meas)
    meas[~ds.detected] = np.nan
    f = hybrid_features(np.nan_to_num(meas), np.asarray(ds.detected), b, ds.T_world_cam)
    assert f.shape == (ds.n_windows, ds.window, N_FEATURES) and f.dtype == np.float32
    assert np.all(np.isfinite(f))
    missed = ~np.asarray(ds.detected)
    assert missed.any()
    np.testing.assert_array_equal(f[missed][:, 5:11], 0.0)
    np.testing.assert_array_equal(f[..., 12:15][:, 0], 0.0)  # frame 0 is the reference camera
    np.testing.assert_array_equal(hybrid_features(meas, ds.detected, b, None)[..., 12:15], 0.0)


def test_correction_is_relative_to_depth_and_wraps_yaw() -> None:
    cfg = HybridConfig(pos_scale=0.05, yaw_scale=0.2)
    base = np.array([[[1.0, 2.0, 40.0, 3.1], [0.0, 1.0, 0.5, -1.0]]])
    delta = np.array([[[1.0, -1.0, 2.0, 1.0], [0.0, 0.0, 0.0, 0.0]]], dtype=np.float32)
    out = apply_correction(base, delta, cfg)
    np.testing.assert_allclose(out[0, 0, :3], [1.0 + 2.0, 2.0 - 2.0, 40.0 + 4.0])
    assert math.isclose(out[0, 0, 3], 3.1 + 0.2 - 2 * math.pi, abs_tol=1e-12)
    np.testing.assert_array_equal(out[0, 1], base[0, 1])  # δ = 0: untouched, z below 1 m too
    np.testing.assert_array_equal(base_depth(base)[0], [40.0, 1.0])


def test_loss_is_ared_plus_truncated_wrapped_yaw(data) -> None:  # type: ignore[no-untyped-def]
    base, ds, _ = data
    b = WorldFrameAgent(base).estimate(ds)
    batch = make_batch(ds, b, missed_weight=0.25)
    net = HybridNet()
    ev = evaluate(net, batch, yaw_weight=1.0)
    ref = summarize(b, np.asarray(ds.gt), np.asarray(ds.detected))
    assert math.isclose(ev["ared_pct"], ref["ared_pct"], rel_tol=1e-4)
    assert math.isclose(ev["mederr_deg"], ref["mederr_deg"], rel_tol=1e-3, abs_tol=1e-4)
    loss, rel, yaw = frame_losses(net, batch, yaw_weight=2.0)
    torch.testing.assert_close(loss, rel + 2.0 * yaw.clamp_max(math.pi / 6))  # truncated yaw term
    assert float(yaw.detach().max()) <= math.pi + 1e-6
    np.testing.assert_array_equal(batch.weight.numpy(), np.where(ds.detected, 1.0, 0.25))


def test_a_gradient_step_lowers_the_training_loss(data) -> None:  # type: ignore[no-untyped-def]
    base, ds, _ = data
    batch: Batch = make_batch(ds, WorldFrameAgent(base).estimate(ds), missed_weight=0.25)
    torch.manual_seed(0)
    net = HybridNet(HybridConfig(hidden=16, layers=1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)

    def total() -> torch.Tensor:
        loss, _, _ = frame_losses(net, batch, 1.0)
        return (loss * batch.weight).sum() / batch.weight.sum()

    first = float(total())
    for _ in range(30):
        opt.zero_grad()
        total().backward()
        opt.step()
    assert float(total()) < first


def test_checkpoint_round_trip_and_refusals(data, tmp_path) -> None:  # type: ignore[no-untyped-def]
    base, ds, model = data
    net = _random_net()
    meta = {"scenario": "kitti-mono", "config": net.config.to_dict(), "base": {"fingerprint_world": "0" * 16}}
    path = save_tensors(tmp_path / "hybrid-rts", dict(net.state_dict()), HYBRID_KIND, meta)
    loaded, got_meta = load_hybrid_net(path)
    feats = torch.from_numpy(
        hybrid_features(ds.meas, ds.detected, base.estimate_arrays(ds.meas, ds.detected))
    )
    with torch.no_grad():
        torch.testing.assert_close(loaded(feats), net(feats), rtol=0, atol=0)
    agent = HybridAgent(loaded, base, got_meta, str(path))
    with pytest.warns(RuntimeWarning, match="fits to other numbers"):
        out = WorldFrameAgent(agent).estimate(ds)
    assert not np.allclose(out, WorldFrameAgent(base).estimate(ds))  # the network moves the poses
    good = dict(meta, base={"fingerprint_world": model_fingerprint(model)})
    p2 = save_tensors(tmp_path / "ok", dict(net.state_dict()), HYBRID_KIND, good)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        WorldFrameAgent(HybridAgent(load_hybrid_net(p2)[0], base, good, str(p2))).estimate(ds)
    doc = json.loads(path.read_text())
    doc["config"]["hidden"] = 9
    path.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"hybrid-rts\.json"):
        load_hybrid_net(path)
    other = save_tensors(tmp_path / "cob", {"w": torch.zeros(1)}, "cob", {})
    with pytest.raises(CheckpointError):
        load_hybrid_net(other)
