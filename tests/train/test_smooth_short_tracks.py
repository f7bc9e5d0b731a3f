"""``kalpose smooth`` smooths every linked detection: tracks shorter than T take a padded window or
the model-based fallback, the share smoothed is reported, and an agent that reads the scene gets the
score and cover the windows dataset would give it (smooth equals ``estimate`` on those windows)."""

from __future__ import annotations

import logging
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from agents import make_agent
from agents.base import Agent
from agents.deepkalpose.shipped import role_path
from agents.frame import WorldFrameAgent, in_frame
from agents.hybrid.agent import HYBRID_ROLE, HybridAgent, load_hybrid_net
from agents.hybrid.noise import NoiseAgent, NoiseConfig, NoiseNet
from agents.kalman.robust_agent import RobustAgent, make_robust
from kalpose_env.kitti import parse_ego_poses, parse_kitti_file
from kalpose_env.linking import LinkedTrack, link_tracks
from kalpose_env.paths import data_path
from kalpose_env.simulated_detections import write_mono_detections
from kalpose_env.tracks import Track
from kalpose_env.windows import WindowsConfig, cut_windows, scenario_windows
from train.smooth import smooth_directory, smooth_file
from train.track_estimates import (
    FALLBACK_AGENT,
    PATH_FALLBACK,
    PATH_PADDED,
    PATH_WINDOWS,
    SmoothSettings,
    central_window_start,
    estimate_tracks,
    run_windows,
    track_paths,
)

POINTRCNN = data_path("detections", "pointrcnn")
T = 20


@cache
def _cheap_base() -> RobustAgent:
    """The robust smoother fitted on 150 kitti-mono subtrain windows (seconds, not minutes)."""
    train = scenario_windows("kitti-mono", "subtrain")
    return make_robust(smoother=True, scenario="kitti-mono", train=train, max_windows=150)


def _hybrid() -> Agent:
    """The shipped kitti-mono hybrid-rts network on the cheap base, camera frame."""
    net, _ = load_hybrid_net(role_path(HYBRID_ROLE, "kitti-mono", None, 0))
    agent = HybridAgent(net, _cheap_base(), {}, "test")
    agent.name = "hybrid-rts"
    return agent


def _deepkalpose() -> tuple[Agent, SmoothSettings]:
    agent = make_agent("deepkalpose", scenario="kitti-mono", frame="camera")
    fallback = make_agent(FALLBACK_AGENT, scenario="kitti-mono", frame="camera")
    return agent, SmoothSettings(fallback=fallback)


def _changed_share(src: Path, out: Path, sequences: list[int]) -> tuple[float, int]:
    """Share of the detections in linked tracks of >= 2 detections whose pose the output file
    changed, counted from the files themselves, and how many such detections there are."""
    changed = eligible = 0
    for q in sequences:
        name = f"{q:04d}.txt"
        obj = parse_kitti_file(src / name, with_score=True)
        new = parse_kitti_file(out / name, with_score=True)
        assert len(new) == len(obj)
        for t in link_tracks(obj, q):
            rows = t.rows[t.detected]
            if len(rows) < 2:
                continue
            eligible += len(rows)
            changed += int(np.any(np.abs(new.pose[rows] - obj.pose[rows]) > 0, axis=1).sum())
    return changed / eligible, eligible


@pytest.mark.parametrize("agent_name", ["deepkalpose", "hybrid-rts"])
@pytest.mark.parametrize("files", ["pointrcnn", "detect"])
def test_windowed_agents_change_every_linked_detection(
    tmp_path: Path, kitti_root: Path, agent_name: str, files: str
) -> None:
    """>= 95 % of the detections in linked tracks of >= 2 detections change (before: 49 % on the
    PointRCNN files), on PointRCNN's files and on `kalpose detect` files; the stats say so, and the
    short tracks took the padded window (hybrid-rts) or the fallback (deepkalpose)."""
    if files == "pointrcnn":
        src, seqs = POINTRCNN, [6, 19]
    else:
        src, seqs = tmp_path / "det", [4, 18]
        write_mono_detections(src, kitti_root, seqs, seed=0)
    if agent_name == "deepkalpose":
        agent, settings = _deepkalpose()
        short = PATH_FALLBACK
    else:
        agent, settings, short = _hybrid(), SmoothSettings(), PATH_PADDED
    stats = smooth_directory(agent, src, tmp_path / "sm", sequences=seqs, settings=settings)
    share, eligible = _changed_share(src, tmp_path / "sm", seqs)
    assert share >= 0.95 and stats.share_smoothed >= 0.95
    assert stats.eligible == eligible and stats.smoothed == pytest.approx(share * eligible, abs=0)
    assert stats.path_tracks[short] > 0 and stats.path_tracks[PATH_WINDOWS] > 0
    assert stats.path_detections[short] > 0.2 * eligible  # the short tracks are a large share
    summary = stats.summary()
    assert f"{100 * stats.share_smoothed:.1f} %" in summary
    assert ("padded" if short == PATH_PADDED else f"fallback {FALLBACK_AGENT}") in summary
    assert stats.to_dict()["share_smoothed"] == stats.share_smoothed


class Position(Agent):
    """Each frame's position in its window and the window's length (to see how it was run)."""

    def estimate_arrays(self, meas: np.ndarray, detected: np.ndarray) -> np.ndarray:
        n, t, _ = meas.shape
        out = np.zeros((n, t, 4))
        out[..., 0] = np.arange(t)
        out[..., 1] = t
        out[..., 2] = detected.sum(axis=1, keepdims=True)
        return out


def _track(length: int, first: int = 0, tid: int = 0) -> LinkedTrack:
    z = np.arange(length, dtype=float) + 5.0
    meas = np.stack([z, z, z, 0 * z], 1)
    frames = np.arange(first, first + length)
    return LinkedTrack(0, tid, frames, np.arange(length), meas, np.ones(length, dtype=bool))


def test_short_tracks_take_one_padded_window() -> None:
    """A track of L < T frames runs as one window of T frames, its L frames first and T − L missed
    frames after them; a single detection is left alone."""
    tracks = [_track(5), _track(1, tid=1), _track(25, tid=2)]
    est = estimate_tracks(Position(), tracks, SmoothSettings(window=T))
    assert track_paths(Position(), tracks) == [PATH_PADDED, "too few detections", PATH_WINDOWS]
    e = est[0]
    assert e is not None and est[1] is None
    np.testing.assert_array_equal(e[:, 0], np.arange(5))  # the first 5 positions of the window
    np.testing.assert_array_equal(e[:, 1], T)  # a window of T frames
    np.testing.assert_array_equal(e[:, 2], 5)  # of which 5 detected
    long = est[2]
    assert long is not None
    s = central_window_start(25, T)
    np.testing.assert_array_equal(long[:, 0], np.arange(25) - s)


def test_padding_is_exact_for_a_causal_filter() -> None:
    """The missed frames after a short track cannot change a causal filter's estimates (the RL
    tuners' case): the padded window gives the filter's output on the L frames alone."""
    kf = make_agent("kf-cv-tuned", scenario="kitti-mono", frame="camera")
    rng = np.random.default_rng(0)
    t = _track(7)
    noisy = LinkedTrack(0, 0, t.frames, t.rows, t.meas + rng.normal(0, 0.3, t.meas.shape), t.detected)
    padded = estimate_tracks(kf, [noisy], SmoothSettings(window=T, whole_track=False))[0]
    alone = kf.estimate_arrays(noisy.meas[None], noisy.detected[None])[0]
    assert padded is not None
    np.testing.assert_allclose(padded, alone, atol=1e-12)


def test_edlkf_short_tracks_take_the_fallback_and_backward_branches_run_reversed() -> None:
    agent, settings = _deepkalpose()
    rng = np.random.default_rng(1)
    t = _track(9)
    noisy = LinkedTrack(0, 0, t.frames, t.rows, t.meas + rng.normal(0, 0.3, t.meas.shape), t.detected)
    got = estimate_tracks(agent, [noisy], settings)[0]
    assert settings.fallback is not None and got is not None
    np.testing.assert_array_equal(
        got, settings.fallback.estimate_arrays(noisy.meas[None], noisy.detected[None])[0]
    )
    # without a fallback the network runs on the padded window
    assert track_paths(agent, [noisy]) == [PATH_PADDED]
    # a backward branch is fed reversed windows, as Agent.estimate feeds it (never forward time)
    bwd = make_agent("edlkf-backward", scenario="kitti-mono")
    ds = scenario_windows("kitti-mono", "subval").spread(50)
    m, d = np.asarray(ds.meas), np.asarray(ds.detected)
    np.testing.assert_array_equal(run_windows(bwd, m, d), bwd.estimate(ds))
    assert np.abs(run_windows(bwd, m, d) - bwd.estimate_arrays(m, d)).max() > 0.1


def _noise_agent() -> NoiseAgent:
    """hybrid-rts-noise with a random network that reads the score (so score and cover matter)."""
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)
    net = NoiseNet(NoiseConfig(hidden=8, layers=1, score=True, score_mean=0.5, score_std=0.2))
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.5)
    agent = NoiseAgent(net, _cheap_base(), {}, "test")
    agent.name = "hybrid-rts-noise"
    return agent


def _as_track(
    t: LinkedTrack, frames: int, poses: np.ndarray
) -> tuple[Track, np.ndarray, np.ndarray, np.ndarray]:
    """A windows-dataset Track of a linked track, padded with missed frames to ``frames``."""
    L = len(t)
    n = max(L, frames)
    det = np.zeros(n, dtype=bool)
    det[:L] = t.detected
    meas = np.zeros((n, 4))
    meas[:L] = t.meas
    score = np.zeros(n)
    score[:L] = t.scores
    tr = Track(
        sequence=t.sequence,
        track_id=t.track_id,
        frames=t.frames[0] + np.arange(n),
        gt=meas.copy(),
        occlusion=np.zeros(n, dtype=np.int64),
        truncation=np.zeros(n),
        dims=np.ones((n, 3)),
        T_world_cam=poses[np.minimum(t.frames[0] + np.arange(n), len(poses) - 1)],
    )
    return tr, meas, det, score


@pytest.mark.parametrize("frame", ["world", "camera"])
def test_smooth_equals_estimate_on_the_windows_of_the_same_tracks(
    tmp_path: Path, kitti_root: Path, frame: str, caplog: pytest.LogCaptureFixture
) -> None:
    """`kalpose detect` files → smooth with hybrid-rts-noise (score and scene cover read) equals
    `estimate` on a windows dataset cut from the same linked tracks (cut_windows: every track's
    windows, the short ones padded with missed frames), to float precision; no warning about
    missing signals."""
    seq = 4
    write_mono_detections(tmp_path, kitti_root, [seq], seed=3)
    path = tmp_path / f"{seq:04d}.txt"
    obj = parse_kitti_file(path, with_score=True)
    poses = parse_ego_poses(kitti_root / "ego_poses" / f"{seq:04d}.txt")
    agent = in_frame(_noise_agent(), frame)
    tracks = link_tracks(obj, seq)
    track_poses = [poses[np.minimum(t.frames[0] + np.arange(max(len(t), T)), len(poses) - 1)] for t in tracks]
    with caplog.at_level(logging.WARNING):
        got = estimate_tracks(
            agent, tracks, SmoothSettings(window=T), track_poses if frame == "world" else None
        )
        text, stats = smooth_file(
            agent, path, seq, SmoothSettings(window=T), poses if frame == "world" else None
        )
    assert "bare measurement" not in caplog.text and "without" not in caplog.text
    # the windows dataset of the same tracks: every track (single detections too, they hide others)
    parts = [_as_track(t, T, poses) for t in tracks]
    ds = cut_windows(
        [p[0] for p in parts],
        [(p[1], p[2]) for p in parts],
        T,
        1,
        WindowsConfig("kitti", "file", T),
        scores=[p[3] for p in parts],
    )
    assert float(np.asarray(ds.score)[ds.detected].std()) > 0.05  # a real score, not the default 1
    est = agent.estimate(ds)
    off = 0
    checked = 0
    for t, g in zip(tracks, got, strict=True):
        L = len(t)
        n_w = max(L, T) - T + 1
        if g is not None:
            if L >= T:
                s = central_window_start(L, T)
                want = est[off + s, np.arange(L) - s]
            else:
                want = est[off, :L]
            # the network runs in float32: batches of other sizes round differently (~1e-8 relative)
            np.testing.assert_allclose(g, want, rtol=1e-6, atol=1e-6)
            checked += L
        off += n_w
    assert off == ds.n_windows and checked > 0.9 * sum(len(t) for t in tracks)
    assert stats.smoothed > 0.95 * stats.eligible
    # and the score and cover change the estimate: without them it differs
    bare = agent.inner if isinstance(agent, WorldFrameAgent) else agent
    assert isinstance(bare, NoiseAgent)
    with caplog.at_level(logging.WARNING):
        no_scene = estimate_tracks(
            agent,
            [replace_score(t) for t in tracks],
            SmoothSettings(window=T),
            track_poses if frame == "world" else None,
        )
    diffs = [
        np.abs(a - b).max() for a, b in zip(got, no_scene, strict=True) if a is not None and b is not None
    ]
    assert max(diffs) > 1e-3
    assert text.count("\n") == len(path.read_text().splitlines())
    changed = parse_kitti_file(path, with_score=True).pose
    assert np.abs(parse_kitti_file_text(text, tmp_path) - changed).max() > 0.01


def replace_score(t: LinkedTrack) -> LinkedTrack:
    """The same track with a constant score (what the agent reads changes)."""
    return LinkedTrack(t.sequence, t.track_id, t.frames, t.rows, t.meas, t.detected, np.full(len(t), 0.5))


def parse_kitti_file_text(text: str, tmp: Path) -> np.ndarray:
    p = tmp / "out" / "0004.txt"
    p.parent.mkdir(exist_ok=True)
    p.write_text(text)
    return parse_kitti_file(p, with_score=True).pose
