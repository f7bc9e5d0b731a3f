"""Per-step traces: the KF's prior, innovation, gain and covariance equal filterpy's, step by step."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from agents import agent_names, make_agent
from kalpose_env.windows import build_windows


@pytest.fixture(scope="module")
def lg():
    return build_windows("linear-gaussian", split="subval", n_tracks=20)


def test_kf_trace_matches_filterpy(lg) -> None:
    m = lg.model
    agent = make_agent("kf-true", model=m)
    tr = agent.trace(lg)
    for i in range(3):
        kf = KalmanFilter(dim_x=7, dim_z=4)
        kf.F, kf.H, kf.Q, kf.R = m.F, m.H, m.Q, m.R
        kf.x, kf.P = m.m0.copy(), m.P0.copy()
        for k in range(lg.window):
            if k > 0:  # s_0 ~ N(m0, P0) is the state at frame 0: update first
                kf.predict()
            np.testing.assert_allclose(tr["prior"][i, k], m.H @ kf.x, rtol=1e-9, atol=1e-9)
            kf.update(lg.meas[i, k])
            np.testing.assert_allclose(tr["innovation"][i, k], kf.y, rtol=1e-8, atol=1e-9)
            np.testing.assert_allclose(tr["gain"][i, k], m.H @ kf.K, rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(tr["posterior"][i, k], m.H @ kf.x, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(tr["covariance"][i, k], m.H @ kf.P @ m.H.T, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(tr["error"], tr["posterior"] - lg.gt, atol=1e-12)


def test_trace_backward_is_stream_order(lg) -> None:
    agent = make_agent("kf-cv", scenario="linear-gaussian")
    tr = agent.trace(lg, "backward")
    assert tr["frame"][0] == lg.window - 1
    np.testing.assert_array_equal(tr["measurement"][:, 0], lg.meas[:, -1])
    fwd_time = agent.estimate(lg, "backward")
    np.testing.assert_allclose(tr["posterior"][:, ::-1], fwd_time, atol=1e-12)


@pytest.mark.parametrize("name", ["raw", "kf-cv", "rts-cv"])
def test_every_agent_has_base_trace_keys(lg, name: str) -> None:
    assert name in agent_names()
    tr = make_agent(name, scenario="linear-gaussian").trace(lg)
    for key in ("measurement", "detected", "posterior", "gt", "error", "frame"):
        assert key in tr
    assert tr["posterior"].shape == lg.gt.shape


def test_edlkf_trace_reconstructs_update() -> None:
    """x̂ = x̂⁻ + K (r − x̂⁻) in physical units, and the posterior equals the batched estimate."""
    ds = build_windows("kitti", "mono", split="subval").subset(np.arange(0, 3000, 300))
    agent = make_agent("edlkf-forward", scenario="kitti-mono")
    tr = agent.trace(ds)
    np.testing.assert_allclose(tr["posterior"], agent.estimate(ds, "forward"), atol=1e-4)
    upd = tr["prior"] + np.einsum("ntij,ntj->nti", tr["gain"], tr["innovation"])
    err = np.abs(upd[..., :3] - tr["posterior"][..., :3])
    assert err.max() < 1e-2  # float32 network, metres
    assert tr["gain"].shape == (10, 20, 4, 4)


def test_deepkalpose_debug_branches() -> None:
    from train.debug import branch_traces

    ds = build_windows("kitti", "mono", split="subval").subset([0, 1])
    fwd, bwd, _cob = branch_traces(make_agent("deepkalpose", scenario="kitti-mono"), ds)
    assert "gain" in fwd and "gain" in bwd
    assert bwd["frame"][0] == ds.window - 1
