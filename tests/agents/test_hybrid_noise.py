"""hybrid-rts-noise (agents.hybrid.noise) and its scene features (kalpose_env.scene_context): an untrained
network is rts-robust-tuned bit for bit; a scale multiplies the smoother's R exactly as a scaled model
would; the cover feature is a covered fraction (closed-form cases) that follows the true occlusion; the
loss is the robust model's mixture likelihood; checkpoints round-trip and refuse edits."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from agents.checkpoint import CheckpointError, save_tensors
from agents.frame import WorldFrameAgent
from agents.hybrid.noise import (
    NOISE_KIND,
    NoiseAgent,
    NoiseConfig,
    NoiseNet,
    load_noise_net,
    measured_truncation,
    noise_features,
)
from agents.kalman.robust_agent import RobustAgent
from agents.kalman.robust_fit import RobustSwitches, fit_robust
from agents.kalman.robust_model import estimate_robust
from kalpose_env.scene_context import frame_numbers, window_cover
from kalpose_env.windows import build_windows
from train.hybrid_noise import mixture_nll, normalised_errors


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
    ds = build_windows("kitti", "mono", split="subval", seed=0)
    return base, ds, model


def test_untrained_network_is_the_base_smoother_exactly(data) -> None:  # type: ignore[no-untyped-def]
    base, ds, _ = data
    small = ds.spread(150)
    agent = NoiseAgent(NoiseNet(), base, {}, "test")
    np.testing.assert_array_equal(
        WorldFrameAgent(agent).estimate(small), WorldFrameAgent(base).estimate(small)
    )
    np.testing.assert_array_equal(
        agent.estimate_arrays(small.meas, small.detected), base.estimate_arrays(small.meas, small.detected)
    )
    # backward: the time-reversed windows smoothed, returned in forward order (as rts-oracle)
    rev = small.reversed()
    np.testing.assert_array_equal(agent.estimate(small, "backward"), agent.estimate(rev)[:, ::-1])


def test_a_constant_scale_is_the_model_with_scaled_stds(data) -> None:  # type: ignore[no-untyped-def]
    _, ds, model = data
    small = ds.spread(60)
    c = 1.7
    scaled = replace(model, sigma=model.sigma * c)
    want = estimate_robust(scaled, small.meas, small.detected, T_world_cam=small.T_world_cam)
    got = estimate_robust(
        model,
        small.meas,
        small.detected,
        T_world_cam=small.T_world_cam,
        scale=np.full(small.detected.shape, c),
    )
    np.testing.assert_allclose(got, want, atol=1e-9)
    with pytest.raises(ValueError, match="scale must be positive"):
        estimate_robust(model, small.meas, small.detected, scale=np.zeros(small.detected.shape))
    with pytest.raises(ValueError, match="scale must be positive"):
        estimate_robust(model, small.meas, small.detected, scale=np.ones(3))


def test_cover_closed_form_one_car_behind_another() -> None:
    ds = build_windows("kitti", "mono", split="subval", seed=0).subset(np.arange(2))
    t = ds.window
    meas = np.zeros((2, t, 4))
    meas[0, :, :] = [0.0, 0.765, 10.0, 0.0]  # near car straight ahead, its box centred on the image centre
    meas[1, :, :] = [0.0, 0.765, 20.0, 0.0]  # the same ray, twice as far: its box inside the near one
    det = np.ones((2, t), dtype=bool)
    det[0, 3] = False  # the occluder missed at frame 3: nothing hides the far car there
    two = replace(
        ds,
        meas=meas,
        detected=det,
        sequence=np.array([0, 0]),
        track=np.array([1, 2]),
        first_frame=np.array([5, 5]),
    )
    cover = window_cover(two)
    np.testing.assert_array_equal(cover[0], 0.0)  # the nearer car is never covered
    far = np.delete(cover[1], 3)
    np.testing.assert_array_equal(far, 1.0)  # its shrunk box still covers the far car's 25 points
    assert cover[1, 3] == 0.0
    # another sequence, or other frames, hide nothing
    np.testing.assert_array_equal(window_cover(replace(two, sequence=np.array([0, 1])))[1], 0.0)
    np.testing.assert_array_equal(window_cover(replace(two, first_frame=np.array([5, 5 + t])))[1], 0.0)
    np.testing.assert_array_equal(frame_numbers(two.reversed())[0], np.arange(5, 5 + t)[::-1])


def test_cover_follows_the_true_occlusion(data) -> None:  # type: ignore[no-untyped-def]
    _, ds, _ = data
    cover = window_cover(ds)
    m = np.asarray(ds.detected)
    occ, c = ds.occlusion[m], cover[m]
    means = [float(c[occ == k].mean()) for k in (0, 1, 2)]
    assert means[0] < 0.02 < means[1] < means[2]
    assert np.corrcoef(c, occ)[0, 1] > 0.5
    np.testing.assert_array_equal(cover[~m], 0.0)
    np.testing.assert_array_equal(window_cover(ds.reversed())[:, ::-1], cover)


def test_truncation_is_the_box_share_outside_the_image() -> None:
    meas = np.array([[[0.0, 1.6, 15.0, 0.0], [30.0, 1.6, 10.0, 0.0], [0.0, 0.0, 0.0, 0.0]]])
    tr = measured_truncation(meas, np.array([[True, True, False]]))
    assert tr[0, 0] == 0.0 and 0.0 < tr[0, 1] <= 1.0 and tr[0, 2] == 0.0


def test_features_have_no_residual_and_are_zero_where_missed(data) -> None:  # type: ignore[no-untyped-def]
    base, ds, _ = data
    small = ds.spread(100)
    b = WorldFrameAgent(base).estimate(small)
    cover = window_cover(small)
    f = noise_features(np.asarray(small.detected), b, cover, np.zeros(cover.shape))
    assert f.dtype == np.float32 and np.all(np.isfinite(f))
    missed = ~np.asarray(small.detected)
    np.testing.assert_array_equal(f[missed][:, [3, 5, 6]], 0.0)
    # the scene features are the cover and truncation given, on detected frames only
    np.testing.assert_array_equal(f[..., 5], np.where(small.detected, cover, 0.0).astype(np.float32))


def test_score_feature_is_the_standardised_score_and_optional(data) -> None:  # type: ignore[no-untyped-def]
    base, ds, _ = data
    small = ds.spread(80)
    b = WorldFrameAgent(base).estimate(small)
    cover = window_cover(small)
    det = np.asarray(small.detected)
    plain = noise_features(det, b, cover, np.zeros(cover.shape), small.score)
    assert plain.shape[-1] == 7  # the default network does not read the score
    cfg = NoiseConfig(hidden=8, layers=1, score=True, score_mean=0.5, score_std=0.2)
    f = noise_features(det, b, cover, np.zeros(cover.shape), small.score, cfg)
    assert f.shape[-1] == cfg.n_features == 8
    np.testing.assert_array_equal(f[..., :7], plain)
    np.testing.assert_allclose(f[..., 7], np.where(det, (small.score - 0.5) / 0.2, 0.0), rtol=1e-5, atol=1e-6)
    # no score given (bare measurements): the training mean, a standardised 0
    assert np.all(noise_features(det, b, cover, np.zeros(cover.shape), None, cfg)[..., 7] == 0.0)
    # a network reading the score runs on datasets and on bare arrays
    net = NoiseNet(cfg)
    with torch.no_grad():
        net.out.weight.normal_(0.0, 0.5)
    agent = NoiseAgent(net, base, {}, "score")
    assert np.all(np.isfinite(agent.estimate(small)))
    assert np.all(np.isfinite(agent.estimate_arrays(np.asarray(small.meas), det)))
    # a checkpoint config from before the score (no score keys) is a network without it
    old = NoiseConfig.from_dict({"hidden": 8, "layers": 1})
    assert not old.score and old.n_features == 7
    with pytest.raises(ValueError, match="score_std"):
        NoiseConfig(score=True, score_std=0.0)


def test_mixture_nll_closed_form(data) -> None:  # type: ignore[no-untyped-def]
    _, ds, model = data
    p, c = model.tail.prob, model.tail.scale
    r = torch.tensor([[[0.5, -1.0, 2.0]]])
    s = torch.tensor([[0.3]])
    q = 0.25 + 1.0 + 4.0
    sig = math.exp(0.3)
    dens = (1 - p) * (2 * math.pi * sig**2) ** -1.5 * math.exp(-q / (2 * sig**2)) + p * (
        2 * math.pi * (c * sig) ** 2
    ) ** -1.5 * math.exp(-q / (2 * (c * sig) ** 2))
    want = -math.log(dens) - 1.5 * math.log(2 * math.pi)  # the loss drops the constant 1.5 log 2π
    got = float(mixture_nll(s, r, model)[0, 0])
    assert got == pytest.approx(want, rel=1e-5)
    # the errors it is trained on are the true errors over the fitted stds, zero where missed
    small = ds.spread(50)
    rr = normalised_errors(model, small)
    np.testing.assert_array_equal(rr[~np.asarray(small.detected)], 0.0)
    assert np.all(np.isfinite(rr))


def test_checkpoint_round_trip_and_refuses_edits(tmp_path, data) -> None:  # type: ignore[no-untyped-def]
    base, ds, _ = data
    torch.manual_seed(0)
    net = NoiseNet(NoiseConfig(hidden=8, layers=1))
    with torch.no_grad():
        net.out.weight.normal_(0.0, 0.5)
    path = save_tensors(
        tmp_path / "hybrid-rts-noise", dict(net.state_dict()), NOISE_KIND, {"config": net.config.to_dict()}
    )
    back, _ = load_noise_net(path)
    small = ds.spread(40)
    a = NoiseAgent(net, base, {}, "a").estimate(small)
    b = NoiseAgent(back, base, {}, "b").estimate(small)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, base.estimate(small))  # a non-zero network moves the estimate
    meta = json.loads(path.read_text())
    meta["config"]["hidden"] = 9
    path.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError):
        load_noise_net(path)


def test_bare_arrays_warn_once_that_the_scene_and_score_are_missing(data, caplog) -> None:  # type: ignore[no-untyped-def]
    """``kalpose smooth`` and the env's steps give the agent bare arrays: no scene cover, no score. It
    still smooths, and it says so once per agent (a windows dataset gives no warning)."""
    base, ds, _ = data
    small = ds.spread(20)
    agent = NoiseAgent(NoiseNet(NoiseConfig(score=True)), base, {}, "test")
    with caplog.at_level("WARNING", logger="agents.hybrid.noise"):
        agent.estimate(small)
        assert not caplog.records
        for _ in range(2):
            est = agent.estimate_arrays(small.meas, small.detected)
        agent.estimate_world_frame(small.meas, small.detected, small.T_world_cam)
    assert np.isfinite(est).all()
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and "no scene" in msgs[0] and "no detector score" in msgs[0]
