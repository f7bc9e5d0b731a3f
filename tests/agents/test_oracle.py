"""rts-oracle: only its path reads the detector's hidden states, it refuses inputs without them,
and knowing them beats the best smoother that has to estimate them (rts-robust-tuned)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agents import make_agent
from agents.frame import WorldFrameAgent
from kalpose_env.detectors import MonoDetector
from kalpose_env.metrics import evaluate
from kalpose_env.windows import WindowsDataset, build_windows

MODEL_BASED = ("raw", "kf-cv", "rts-cv", "kf-cv-tuned", "rts-cv-tuned", "kf-robust-tuned", "rts-robust-tuned")


@pytest.fixture(scope="module")
def windows() -> tuple[WindowsDataset, WindowsDataset]:
    train = build_windows("kitti", "mono", split="subtrain", seed=0).spread(800)
    test = build_windows("kitti", "mono", split="subval", seed=0).spread(500)
    return train, test


def test_only_the_oracle_reads_the_hidden_states(
    windows: tuple[WindowsDataset, WindowsDataset], monkeypatch: pytest.MonkeyPatch
) -> None:
    """After the windows exist, every call into the detector's draws is a read of hidden states
    (the windows themselves come from the build cache): the other agents make none."""
    train, test = windows
    calls: list[int] = []
    draw = MonoDetector.detect_track_with_states

    def counting(self: MonoDetector, track: Any, seed: int) -> Any:
        calls.append(1)
        return draw(self, track, seed)

    monkeypatch.setattr(MonoDetector, "detect_track_with_states", counting)
    for name in MODEL_BASED:
        kw: dict[str, Any] = {"max_windows": 300} if "robust" in name else {}
        make_agent(name, scenario="kitti-mono", train=train, **kw).estimate(test)
    assert not calls
    make_agent("rts-oracle", scenario="kitti-mono", train=train, max_windows=300).estimate(test)
    assert calls


def test_oracle_refuses_inputs_without_hidden_states(windows: tuple[WindowsDataset, WindowsDataset]) -> None:
    train, test = windows
    z, det = np.asarray(test.meas), np.asarray(test.detected)
    for frame in ("world", "camera"):
        agent = make_agent("rts-oracle", scenario="kitti-mono", train=train, max_windows=300, frame=frame)
        assert agent.frame == frame
        with pytest.raises(ValueError, match="hidden states"):
            agent.estimate_arrays(z, det)
    world = make_agent("rts-oracle", scenario="kitti-mono", train=train, max_windows=300)
    assert isinstance(world, WorldFrameAgent)
    with pytest.raises(ValueError, match="hidden states"):
        world.estimate_world(z, det, test.T_world_cam)
    with pytest.raises(ValueError, match="simulated mono detector"):
        make_agent("rts-oracle", scenario="linear-gaussian")


def test_oracle_is_the_same_per_window_on_subsets_and_backward(
    windows: tuple[WindowsDataset, WindowsDataset],
) -> None:
    train, test = windows
    agent = make_agent("rts-oracle", scenario="kitti-mono", train=train, max_windows=300, frame="camera")
    idx = np.array([3, 400, 17])
    full = agent.estimate(test)
    np.testing.assert_allclose(agent.estimate(test.subset(idx)), full[idx], rtol=0, atol=1e-12)
    tr = agent.trace(test.subset(idx))
    np.testing.assert_allclose(tr["error"][..., :3], full[idx, :, :3] - test.gt[idx, :, :3], atol=1e-12)
    back = agent.estimate(test.subset(idx), "backward")
    assert np.all(np.isfinite(back))
    err_f = np.abs(full[idx] - test.gt[idx])[..., :3][test.detected[idx]].mean()
    err_b = np.abs(back - test.gt[idx])[..., :3][test.detected[idx]].mean()
    assert err_b < 1.5 * err_f  # the same smoother on time-reversed windows: about as good
    world = make_agent("rts-oracle", scenario="kitti-mono", train=train, max_windows=300)  # the default
    np.testing.assert_allclose(
        world.estimate(test.subset(idx)), world.estimate(test)[idx], rtol=0, atol=1e-12
    )


def test_oracle_beats_rts_robust_tuned(windows: tuple[WindowsDataset, WindowsDataset]) -> None:
    train, test = windows
    scores: dict[str, dict[str, float]] = {}
    for name in ("rts-cv-tuned", "rts-robust-tuned", "rts-oracle"):
        kw: dict[str, Any] = {"max_windows": 800} if name != "rts-cv-tuned" else {}
        est = make_agent(name, scenario="kitti-mono", train=train, **kw).estimate(test)
        m = evaluate(est, test.gt, test.detected, test.depth, test.occlusion, "detected")
        scores[name] = {k: float(m[k]) for k in ("ared_pct", "mederr_deg", "acc_pi6_pct")}  # type: ignore[arg-type]
    o, r, c = scores["rts-oracle"], scores["rts-robust-tuned"], scores["rts-cv-tuned"]
    assert o["ared_pct"] < 0.97 * r["ared_pct"] < c["ared_pct"]
    assert o["mederr_deg"] < r["mederr_deg"] < c["mederr_deg"]
    assert o["acc_pi6_pct"] >= r["acc_pi6_pct"] > c["acc_pi6_pct"]
