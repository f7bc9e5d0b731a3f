"""deepkalpose-fused (agents.fused): the recursion given the true Kalman / RTS gains is kf-true / rts-true
(all frames detected and with missed frames); missed frames get no update and their measurements are
ignored; the motion model is read from the source's F and H; checkpoints round-trip and refuse edits."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from agents import make_agent
from agents.checkpoint import CheckpointError, save_tensors
from agents.fused import (
    FUSED_KIND,
    FusedAgent,
    FusedConfig,
    FusedNet,
    fused_recursion,
    make_fused,
    motion_from_model,
)
from agents.fused.network import N_BWD_IN, N_FWD_IN
from kalpose_env.linear_gaussian import LinearGaussianModel
from kalpose_env.metrics import summarize
from kalpose_env.windows import scenario_windows

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def lg():  # type: ignore[no-untyped-def]
    return scenario_windows("linear-gaussian", "subval").spread(300)


class TrueGains:
    """The Kalman and RTS gains of the linear-gaussian model for one detection pattern ``mask`` (T,),
    in the network's units (u = v Δt): κ_p, κ_u and B = I − F G per axis."""

    def __init__(self, model: LinearGaussianModel, mask: np.ndarray) -> None:
        F, H, Q, R, P = model.F, model.H, model.Q, model.R, model.P0
        dt = model.dt
        t = len(mask)
        self.kp, self.ku, self.b = np.zeros((t, 4)), np.zeros((t, 4)), np.zeros((t, 4, 2, 2))
        pf, pp = [], []
        for k in range(t):
            if k > 0:
                P = F @ P @ F.T + Q
            pp.append(P)
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            off = K.copy()
            for a in range(4):
                self.kp[k, a] = K[a, a]
                off[a, a] = 0.0
                if a < 3:
                    self.ku[k, a] = K[4 + a, a] * dt
                    off[4 + a, a] = 0.0
            assert np.abs(off).max() < 1e-12  # the true gain is per axis: the network's shape
            if mask[k]:
                P = (np.eye(7) - K @ H) @ P
            pf.append(P)
        fs = np.array([[1.0, 1.0], [0.0, 1.0]])
        for k in range(t - 1):
            G = pf[k] @ F.T @ np.linalg.inv(pp[k + 1])
            for a in range(3):
                idx = [a, 4 + a]
                g = G[np.ix_(idx, idx)] * np.array([[1.0, 1.0 / dt], [dt, 1.0]])  # S G S⁻¹, S = diag(1, dt)
                self.b[k, a] = np.eye(2) - fs @ g
            self.b[k, 3, 0, 0] = 1.0 - G[3, 3]

    def start(self, n: int, t: int, like: torch.Tensor) -> None:
        self.n = n

    def forward_gain(self, k: int, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        assert feats.shape == (self.n, N_FWD_IN) and torch.isfinite(feats).all()
        kp = torch.from_numpy(self.kp[k]).expand(self.n, 4)
        return kp, torch.from_numpy(self.ku[k]).expand(self.n, 4)

    def backward_gain(self, k: int, feats: torch.Tensor) -> torch.Tensor:
        assert feats.shape == (self.n, N_BWD_IN) and torch.isfinite(feats).all()
        return torch.from_numpy(self.b[k]).expand(self.n, 4, 2, 2)


@pytest.mark.parametrize("missed", [(), (0, 5, 6, 19)])
def test_true_gains_give_kf_true_and_rts_true(lg, missed: tuple[int, ...]) -> None:  # type: ignore[no-untyped-def]
    model = lg.model
    mask = np.ones(lg.window, dtype=bool)
    mask[list(missed)] = False
    det = np.broadcast_to(mask, lg.detected.shape).copy()
    meas = np.where(det[..., None], lg.meas, np.nan)
    kf = make_agent("kf-true", scenario="linear-gaussian", model=model).estimate_arrays(meas, det)
    rts = make_agent("rts-true", scenario="linear-gaussian", model=model).estimate_arrays(meas, det)
    n = lg.n_windows
    z = torch.from_numpy(np.nan_to_num(meas))
    p0 = torch.from_numpy(model.m0[:4].copy()).expand(n, 4)
    u0 = torch.from_numpy(np.r_[model.m0[4:7] * model.dt, 0.0]).expand(n, 4)
    cv = torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    out = fused_recursion(z, torch.from_numpy(det), p0, u0, cv, torch.ones(4, dtype=torch.float64),
                          TrueGains(model, mask))  # fmt: skip
    np.testing.assert_allclose(out.p_filt.numpy(), kf, atol=1e-9, rtol=0)
    np.testing.assert_allclose(out.p_smooth.numpy(), rts, atol=1e-9, rtol=0)
    # and the smoother is what it should be: better than the filter, which is better than raw
    assert summarize(rts, lg.gt)["mse_db"] < summarize(kf, lg.gt)["mse_db"] - 3.0


def test_motion_model_is_read_from_f_and_h() -> None:
    model = LinearGaussianModel(dt=0.25)
    assert motion_from_model(model) == (0.25, (True, True, True, False))

    class Bad:
        F = np.eye(7)
        H = model.H

    with pytest.raises(ValueError, match="constant velocity"):
        motion_from_model(Bad())


def _random_net(seed: int = 0, **cfg: object) -> FusedNet:
    torch.manual_seed(seed)
    net = FusedNet(FusedConfig(hidden=16, **cfg))  # type: ignore[arg-type]
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return net


def test_missed_frames_get_no_update_and_their_measurements_are_ignored(lg) -> None:  # type: ignore[no-untyped-def]
    agent = FusedAgent(_random_net(cv_axes=(True, True, True, False), wrap_output=False))
    det = np.array(lg.detected)
    det[:, [0, 3, 4, 19]] = False
    meas = np.array(lg.meas)
    a = agent.estimate_arrays(meas, det)
    meas[~det] = np.nan
    b = agent.estimate_arrays(meas, det)
    meas[~det] = 1e6
    c = agent.estimate_arrays(meas, det)
    assert np.all(np.isfinite(a))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    filt, _ = agent.passes(meas, det)
    with torch.no_grad():
        z = torch.from_numpy(np.where(det[..., None], meas, 0.0).astype(np.float32))
        out = agent.net(z, torch.from_numpy(det))
    np.testing.assert_array_equal(out.p_filt[:, 3].numpy(), out.p_prior[:, 3].numpy())  # no update at k = 3
    # the state starts at the first detected measurement (frame 1 here), not at zero
    first = np.where(det[..., None], meas, 0.0)[:, 1]
    np.testing.assert_allclose(out.p_prior[:, 0].numpy(), first, rtol=1e-6)
    assert filt.shape == a.shape


def test_gains_are_bounded_and_per_axis() -> None:
    net = _random_net(3, gain_bound=0.5)
    net.start(5, 20, torch.zeros(1))
    kp, ku = net.forward_gain(0, 100 * torch.randn(5, N_FWD_IN))
    b = net.backward_gain(0, 100 * torch.randn(5, N_BWD_IN))
    assert ((kp > 0) & (kp < 1)).all() and (ku.abs() <= 0.5).all() and (b.abs() <= 0.5).all()
    assert b.shape == (5, 4, 2, 2)
    rw = _random_net(3, cv_axes=(True, True, True, False))
    rw.start(5, 20, torch.zeros(1))
    rw.forward_gain(0, torch.randn(5, N_FWD_IN))
    brw = rw.backward_gain(0, torch.randn(5, N_BWD_IN))
    assert (brw[:, 3].flatten(1)[:, 1:] == 0).all() and (brw[:, 3, 0, 0] != 0).all()  # yaw: a scalar gain


def test_checkpoint_round_trip_and_refusals(tmp_path, lg) -> None:  # type: ignore[no-untyped-def]
    net = _random_net(1, cv_axes=(True, True, True, False), wrap_output=False)
    path = save_tensors(tmp_path / "fused", dict(net.state_dict()), FUSED_KIND,
                        {"config": net.config.to_dict(), "train_seed": 4})  # fmt: skip
    agent = make_fused(checkpoint=tmp_path, model=lg.model)
    assert agent.train_seed == 4 and agent.train_seeds == []
    np.testing.assert_array_equal(
        agent.estimate_arrays(lg.meas, lg.detected), FusedAgent(net).estimate_arrays(lg.meas, lg.detected)
    )
    with pytest.raises(ValueError, match=r"dt 0\.1 s"):
        make_fused(checkpoint=tmp_path, model=LinearGaussianModel(dt=0.05))
    doc = json.loads(path.read_text())
    doc["config"]["scales"] = [1.0, 1.0, 2.0, 1.0]
    path.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError):
        make_fused(checkpoint=tmp_path)
    with pytest.raises(CheckpointError, match="not found"):
        make_fused(checkpoint=tmp_path / "nothing-here")


def test_config_refuses_bad_values() -> None:
    with pytest.raises(ValueError, match="scales"):
        FusedConfig(scales=(1.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="dt"):
        FusedConfig(dt=0.0)
    with pytest.raises(ValueError, match="unknown"):
        FusedConfig.from_dict({"hiden": 3})


def test_shipped_linear_gaussian_weights_are_within_0_3_db_of_rts_true(lg) -> None:  # type: ignore[no-untyped-def]
    rts = summarize(make_agent("rts-true", model=lg.model).estimate(lg), lg.gt)["mse_db"]
    kf = summarize(make_agent("kf-true", model=lg.model).estimate(lg), lg.gt)["mse_db"]
    for seed in (0, 1, 2):
        agent = make_agent("deepkalpose-fused", scenario="linear-gaussian", model=lg.model, train_seed=seed)
        assert agent.train_seed == seed and list(agent.train_seeds) == [0, 1, 2]
        filt, smooth = agent.passes(lg.meas, lg.detected)  # type: ignore[attr-defined]
        got = summarize(smooth, lg.gt)["mse_db"]
        assert rts - 0.15 < got < rts + 0.3, (seed, got, rts)
        assert abs(summarize(filt, lg.gt)["mse_db"] - kf) < 0.3  # the forward pass is a Kalman filter too
        cost = agent.training_cost()
        assert cost is not None and 0 < cost["wall_s"] < 600


def test_depth_context_scales_with_depth(lg) -> None:  # type: ignore[no-untyped-def]
    net = _random_net(2, depth_context=True, ref_depth=20.0)
    assert net.fwd_gru.input_size == N_FWD_IN + 1
    agent = FusedAgent(net)
    est = agent.estimate_arrays(lg.meas, lg.detected)
    assert est.shape == lg.meas.shape and np.all(np.isfinite(est))
    assert np.all((est[..., 3] >= -np.pi) & (est[..., 3] < np.pi))  # wrap_output defaults to True


@pytest.mark.parametrize("scenario", ["kitti-mono", "synthetic-mono"])
def test_shipped_mono_weights_beat_raw(scenario: str) -> None:
    ds = scenario_windows(scenario, "subval").spread(400)
    raw = summarize(make_agent("raw").estimate(ds), ds.gt, mask=ds.detected)
    for seed in (0, 1, 2):
        agent = make_agent("deepkalpose-fused", scenario=scenario, train_seed=seed)
        assert agent.config.depth_context and list(agent.train_seeds) == [0, 1, 2]  # type: ignore[attr-defined]
        got = summarize(agent.estimate(ds), ds.gt, mask=ds.detected)
        assert got["ared_pct"] < 0.8 * raw["ared_pct"] and got["acc_pi6_pct"] > raw["acc_pi6_pct"], (
            seed,
            got,
        )
