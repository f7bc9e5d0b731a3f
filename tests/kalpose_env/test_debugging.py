"""Debugging aids: per-step traces in info, RecordVideo frames, crash-safe writes."""

from __future__ import annotations

import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from agents import make_agent
from kalpose_env.atomic import atomic_write_bytes
from kalpose_env.env import KalPoseEnv, StepTrace

LG = {"source": "linear-gaussian", "n_tracks": 20}


def test_step_trace_in_info_equals_batched_trace() -> None:
    env = KalPoseEnv(**LG)
    agent = make_agent("kf-cv", scenario="linear-gaussian")
    traced = StepTrace(env, agent)
    obs, _ = traced.reset(options={"index": 2})
    rows = []
    done = False
    while not done:
        obs, _, done, _, info = traced.step(
            agent.estimate_arrays(obs["window"][None].astype(float), obs["window_mask"][None] > 0)[
                0, int(obs["step"][0])
            ]
        )
        rows.append(info["trace"])
    batched = agent.trace(env.dataset.subset([2]))
    for k, row in enumerate(rows):
        np.testing.assert_allclose(row["gain"], batched["gain"][0, k], atol=1e-5)
        np.testing.assert_allclose(row["prior"], batched["prior"][0, k], atol=1e-4)
        np.testing.assert_allclose(row["error"], batched["error"][0, k], atol=1e-4)
        assert set(row) >= {
            "measurement",
            "detected",
            "prior",
            "innovation",
            "gain",
            "posterior",
            "gt",
            "error",
        }


def test_record_video_produces_frames(tmp_path: Path) -> None:
    """gymnasium's RecordVideo writes an mp4 of an episode from the rgb_array frames."""
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(
        gym.make("KalPose-v0", render_mode="rgb_array", **LG),
        video_folder=str(tmp_path),
        episode_trigger=lambda ep: ep == 0,
        disable_logger=True,
    )
    obs, _ = env.reset(seed=0)
    done = False
    while not done:
        obs, _, done, _, _ = env.step(obs["measurement"])
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_rgb_frames_for_video_collected_each_step() -> None:
    """gymnasium's RenderCollection (what RecordVideo records from) gets one frame per step."""
    from gymnasium.wrappers import RenderCollection

    env = RenderCollection(gym.make("KalPose-v0", render_mode="rgb_array", **LG))
    obs, _ = env.reset(seed=0)
    done = False
    while not done:
        obs, _, done, _, _ = env.step(obs["measurement"])
    frames = env.render()
    assert len(frames) >= 20
    assert all(f.shape == frames[0].shape and f.dtype == np.uint8 for f in frames)
    assert not np.array_equal(frames[1], frames[-1])  # estimates accumulate


def test_crash_mid_write_leaves_previous_file_intact(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "ckpt.safetensors"
    atomic_write_bytes(target, b"old checkpoint")

    def crash(*_: object) -> None:
        raise OSError("simulated power loss during fsync")

    monkeypatch.setattr(os, "fsync", crash)
    with pytest.raises(OSError, match="simulated"):
        atomic_write_bytes(target, b"new checkpoint that never lands")
    assert target.read_bytes() == b"old checkpoint"
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.safetensors"]  # no temp file left
    monkeypatch.undo()
    atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"new"
    assert oct(target.stat().st_mode & 0o777) != oct(0o600)
