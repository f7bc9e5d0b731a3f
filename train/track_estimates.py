"""The agent on linked tracks: how ``kalpose smooth`` runs an agent over the tracks of a file
(:mod:`train.smooth` links them, writes the result and counts). Each track takes one path
(:data:`PATHS`): whole tracks for Kalman/RTS and raw agents; for windowed agents every window of T
frames, each frame taking the estimate of the window where it is most central
(:func:`central_window_start`), a shorter track padded to T with missed frames or smoothed by the
model-based fallback (:func:`needs_fallback`); backward branches see reversed windows, world-frame
agents the ego poses, and scene readers the score and cover (:func:`run_windows`), exactly as
:meth:`~agents.base.Agent.estimate` runs them on a windows dataset.
"""

from __future__ import annotations

import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from agents.base import Agent
from agents.frame import WorldFrameAgent
from agents.kalman.agent import KalmanAgent
from agents.kalman.robust_agent import RobustAgent
from agents.raw import RawAgent
from kalpose_env.linking import LinkedTrack, LinkSettings

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: Windows per batched agent call (bounds memory on long files).
BATCH_WINDOWS = 8192
#: The fixed cost of one batched whole-track call per frame, in track-frames
#: (:func:`length_buckets`): the world-frame RTS smoother takes about 0.5 ms per frame of a call
#: and 3 µs per track-frame (``benchmarks/bench.py``, 2-core machine), so a call of fewer than
#: ~150 tracks is mostly overhead and shorter tracks are better padded into a longer call.
BUCKET_OVERHEAD = 150
#: The default :attr:`SmoothSettings.group_bytes`: 16 MiB of result files (about 150,000 detections).
GROUP_BYTES = 16 * 2**20


#: How a track is smoothed (module docstring, "What happens to each file"), as the stats name it.
PATH_WHOLE: Final[str] = "whole track"
PATH_WINDOWS: Final[str] = "windows of T"
PATH_PADDED: Final[str] = "padded to T"
PATH_FALLBACK: Final[str] = "model-based fallback"
PATH_SINGLE: Final[str] = "too few detections"
PATHS: Final[tuple[str, ...]] = (PATH_WHOLE, PATH_WINDOWS, PATH_PADDED, PATH_FALLBACK, PATH_SINGLE)
#: The stored model-based smoother that stands in for the EDLKF networks on tracks shorter than T.
FALLBACK_AGENT: Final[str] = "rts-cv-tuned"


@dataclass(frozen=True)
class SmoothSettings:
    """How tracks are smoothed (module docstring).

    Args:
        window: frames per window T for windowed agents (the paper: 20; the agent's trained T).
        whole_track: run the agent on whole tracks (True), on windows (False), or decide from the
            agent (None: whole tracks for Kalman/RTS and raw agents).
        min_detections: tracks with fewer detections are left unchanged.
        link: how detections are linked into tracks.
        fallback: the model-based smoother that smooths the tracks shorter than T of an agent whose
            network is worse than raw there (the EDLKF / DeepKalPose family,
            :func:`needs_fallback`); None: those tracks run through the agent itself, padded.
        group_bytes: result-file bytes smoothed as one batch (:func:`train.smooth.file_groups`):
            the tracks of a batch's files share the agent's batched calls (a few long calls instead
            of one per track length per file), and a batch is one task of ``--jobs`` /
            ``--engine ray``. Memory grows with it: about 1.5 kB per detection (measured: 185 MB for
            one batch of 13.5 MiB, 127,572 PointRCNN detections, world-frame rts-cv-tuned).
    """

    window: int = 20
    whole_track: bool | None = None
    min_detections: int = 2
    link: LinkSettings = field(default_factory=LinkSettings)
    fallback: Agent | None = field(default=None, compare=False)
    group_bytes: int = GROUP_BYTES

    def __post_init__(self) -> None:
        if self.group_bytes < 1:
            raise ValueError(f"group_bytes must be >= 1, got {self.group_bytes}")
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if self.min_detections < 1:
            raise ValueError(f"min_detections must be >= 1, got {self.min_detections}")
        if self.fallback is not None and not takes_whole_tracks(self.fallback):
            raise ValueError(
                f"the fallback must smooth whole tracks (a Kalman/RTS agent), got {self.fallback.name!r}"
            )


def _inner(agent: Agent) -> Agent:
    return agent.inner if isinstance(agent, WorldFrameAgent) else agent


def takes_whole_tracks(agent: Agent) -> bool:
    """Whether an agent runs over a track of any length as one sequence (Kalman/RTS, the robust
    smoother and filter, raw; in either frame). The robust smoother was fitted on windows of 20
    frames but runs on whole tracks as well: on the simulated mono detector's subval files
    (``kalpose detect --split subval``) AP_3D@0.7 (moderate) 31.58 whole against 29.40 on windows
    of T, on the held-out PointRCNN files 87.13 against 87.12, at a quarter of the CPU time."""
    return isinstance(_inner(agent), KalmanAgent | RawAgent | RobustAgent)


def _is_instance(agent: Agent, module: str, names: tuple[str, ...]) -> bool:
    """``isinstance`` against classes of ``module`` without importing it (an agent of a module
    that was never imported cannot be one of its classes; keeps torch out of model-based runs)."""
    mod = sys.modules.get(module)
    return mod is not None and isinstance(_inner(agent), tuple(getattr(mod, n) for n in names))


def needs_fallback(agent: Agent) -> bool:
    """Whether the agent is an EDLKF network (``edlkf-*``, ``deepkalpose*``): on windows shorter
    than T, or padded with missed frames, it is worse than raw (module docstring), so its tracks
    shorter than T go to :attr:`SmoothSettings.fallback`."""
    return _is_instance(agent, "agents.deepkalpose.agent", ("EDLKFAgent", "DeepKalPoseAgent"))


def reads_scene(agent: Agent) -> bool:
    """Whether the agent reads the detections' score and scene cover (``hybrid-rts-noise``)."""
    return _is_instance(agent, "agents.hybrid.noise", ("NoiseAgent",))


def stream_direction(agent: Agent) -> str:
    """The time direction an agent's windows are fed in, as :meth:`Agent.estimate` feeds them
    (a backward EDLKF branch: reversed windows)."""
    branch = getattr(_inner(agent), "branch", "forward")
    return str(branch) if branch in ("forward", "backward") else "forward"


def central_window_start(length: int, window: int) -> IntArray:
    """Start of the window in which each frame of a track of ``length ≥ window`` frames is most
    central: ``s(k) = clip(k − ⌊T/2⌋, 0, L − T)``."""
    if length < window:
        raise ValueError(f"a track of {length} frames has no window of {window}")
    return np.clip(np.arange(length) - window // 2, 0, length - window).astype(np.int64)


def track_paths(
    agent: Agent, tracks: Sequence[LinkedTrack], settings: SmoothSettings | None = None
) -> list[str]:
    """How each track is smoothed (one of :data:`PATHS`; module docstring)."""
    s = settings or SmoothSettings()
    whole = takes_whole_tracks(agent) if s.whole_track is None else s.whole_track
    short = PATH_FALLBACK if s.fallback is not None and needs_fallback(agent) else PATH_PADDED
    out = []
    for t in tracks:
        if int(t.detected.sum()) < s.min_detections:
            out.append(PATH_SINGLE)
        elif whole:
            out.append(PATH_WHOLE)
        else:
            out.append(PATH_WINDOWS if len(t) >= s.window else short)
    return out


def length_buckets(lengths: Sequence[int], overhead: int = BUCKET_OVERHEAD) -> list[int]:
    """The padded length of each of the tracks of ``lengths`` (the longest of its bucket): the
    partition of the sorted distinct lengths into consecutive buckets that minimises the modelled
    cost ``Σ L_b · (overhead + n_b)`` of one batched call per bucket (``L_b`` its longest track,
    ``n_b`` its tracks; :data:`BUCKET_OVERHEAD`), by dynamic programming over the distinct lengths.
    Few tracks of many lengths share one call; many tracks keep buckets of nearly equal length."""
    if not len(lengths):
        return []
    distinct, counts = np.unique(np.asarray(lengths, dtype=np.int64), return_counts=True)
    cum = np.concatenate([[0], np.cumsum(counts)])
    best = np.zeros(len(distinct) + 1)
    cut = np.zeros(len(distinct) + 1, dtype=np.int64)
    for i in range(1, len(distinct) + 1):  # best[i]: the first i lengths; the last bucket j..i-1
        cost = best[:i] + distinct[i - 1] * (overhead + cum[i] - cum[:i])
        cut[i] = int(np.argmin(cost))
        best[i] = cost[cut[i]]
    top = np.empty(len(distinct), dtype=np.int64)
    i = len(distinct)
    while i > 0:
        top[cut[i] : i] = distinct[i - 1]
        i = int(cut[i])
    padded = dict(zip(distinct.tolist(), top.tolist(), strict=True))
    return [padded[int(n)] for n in lengths]


def scene_cover(tracks: Sequence[LinkedTrack]) -> list[FloatArray]:
    """(L,) per track: the share of each detection's image box covered by nearer detections of the
    same frame, every track's detections counted (0 where missed). Computed by the windows
    dataset's own :func:`~kalpose_env.scene_context.window_cover`, on one-frame windows of every
    detection."""
    from kalpose_env.scene_context import window_cover
    from kalpose_env.windows import WindowsDataset

    at = [np.flatnonzero(t.detected) for t in tracks]
    n = int(sum(len(a) for a in at))
    out = [np.zeros(len(t)) for t in tracks]
    if n == 0:
        return out
    meas = np.concatenate([t.meas[a] for t, a in zip(tracks, at, strict=True)])[:, None, :]
    frames = np.concatenate([t.frames[a] for t, a in zip(tracks, at, strict=True)])
    seq = np.concatenate([np.full(len(a), t.sequence) for t, a in zip(tracks, at, strict=True)])
    ds = WindowsDataset(
        gt=np.zeros_like(meas),
        meas=meas,
        detected=np.ones((n, 1), dtype=bool),
        depth=meas[..., 2].copy(),
        occlusion=np.zeros((n, 1), dtype=np.int8),
        truncation=np.zeros((n, 1), dtype=np.float32),
        dims=np.zeros((n, 1, 3), dtype=np.float32),
        sequence=seq.astype(np.int64),
        track=np.arange(n, dtype=np.int64),  # one key per detection
        first_frame=frames.astype(np.int64),
    )
    cover = window_cover(ds)[:, 0]
    lo = 0
    for o, a in zip(out, at, strict=True):
        o[a] = cover[lo : lo + len(a)]
        lo += len(a)
    return out


def _batched(agent: Agent, meas: FloatArray, detected: BoolArray, poses: FloatArray | None) -> FloatArray:
    """The agent over whole tracks of one length (N, L, 4) in chunks; a world-frame agent with the
    ego poses (N, L, 4, 4)."""
    parts = []
    for i in range(0, len(meas), BATCH_WINDOWS):
        sl = slice(i, i + BATCH_WINDOWS)
        if isinstance(agent, WorldFrameAgent):
            if poses is None:
                raise ValueError("a world-frame agent needs the ego poses (--ego-poses DIR)")
            parts.append(agent.estimate_world(meas[sl], detected[sl], poses[sl]))
        else:
            parts.append(agent.estimate_arrays(meas[sl], detected[sl]))
    return np.concatenate(parts, axis=0)


def run_windows(
    agent: Agent,
    meas: FloatArray,
    detected: BoolArray,
    poses: FloatArray | None = None,
    score: FloatArray | None = None,
    cover: FloatArray | None = None,
) -> FloatArray:
    """The agent's estimates (N, T, 4) of windows in forward time, as :meth:`Agent.estimate` runs it
    on a windows dataset of these arrays: a backward branch on the reversed windows, a world-frame
    agent with the ego poses ``poses`` (N, T, 4, 4), and an agent that reads the scene
    (:func:`reads_scene`) with ``score`` and ``cover`` (N, T) and the truncation of the measured
    boxes, as ``hybrid-rts-noise`` reads a windows dataset's."""
    world = isinstance(agent, WorldFrameAgent)
    if world and poses is None:
        raise ValueError("a world-frame agent needs the ego poses (--ego-poses DIR)")
    if reads_scene(agent):
        from agents.hybrid.noise import measured_truncation

        inner: Any = _inner(agent)
        z, valid = np.asarray(meas, dtype=np.float64), np.asarray(detected, dtype=bool)
        c = np.zeros(valid.shape) if cover is None else cover
        sc = valid.astype(np.float64) if score is None else score
        return np.asarray(
            inner.smooth(z, valid, c, measured_truncation(z, valid), poses if world else None, sc),
            dtype=np.float64,
        )
    if stream_direction(agent) == "backward":  # the branch runs in reversed time: flip in and out
        rev = _run_as_fed(
            agent,
            np.ascontiguousarray(meas[:, ::-1]),
            np.ascontiguousarray(detected[:, ::-1]),
            None if poses is None else np.ascontiguousarray(poses[:, ::-1]),
        )
        return np.ascontiguousarray(rev[:, ::-1])
    return _run_as_fed(agent, meas, detected, poses)


def _run_as_fed(agent: Agent, meas: FloatArray, detected: BoolArray, poses: FloatArray | None) -> FloatArray:
    """The agent on the windows in the time order given (no reversal)."""
    if isinstance(agent, WorldFrameAgent):
        assert poses is not None
        return np.asarray(_inner_world(agent).estimate_world(meas, detected, poses), dtype=np.float64)
    return np.asarray(agent.estimate_arrays(meas, detected), dtype=np.float64)


def _inner_world(agent: Agent) -> WorldFrameAgent:
    assert isinstance(agent, WorldFrameAgent)
    return agent


def _track_poses(poses: Sequence[FloatArray] | None, i: int, frames: int) -> FloatArray | None:
    """The ego poses of ``frames`` frames from track ``i``'s first: those given (``poses[i]`` may
    reach past the track's end, for padded windows), the last one repeated beyond them."""
    if poses is None:
        return None
    p = np.asarray(poses[i], dtype=np.float64)
    if len(p) >= frames:
        return p[:frames]
    return np.concatenate([p, np.repeat(p[-1:], frames - len(p), axis=0)])


def estimate_tracks(
    agent: Agent,
    tracks: Sequence[LinkedTrack],
    settings: SmoothSettings | None = None,
    poses: Sequence[FloatArray] | None = None,
    *,
    covers: Sequence[FloatArray] | None = None,
    bucket_overhead: int = BUCKET_OVERHEAD,
) -> list[FloatArray | None]:
    """The agent's estimate (L, 4) for every track, None for tracks left unchanged (module docstring).

    Whole-track agents (and the fallback) run on the tracks grouped into length buckets
    (:func:`length_buckets`; one batched call per bucket, each track right-padded with missed
    frames to its bucket's length, which leaves a Kalman filter's or RTS smoother's estimate of
    the track's own frames unchanged: after the last detection the filter only predicts, and the
    smoother's correction from predicted frames is zero); windowed agents run on every window of
    T frames of the tracks of at least T frames, and on one window per shorter track,
    right-padded with missed frames to T
    (:func:`track_paths`), in batched calls of whole tracks. ``poses``: the ego poses
    ``T_world_cam`` (≥ L, 4, 4) of every track from its first frame (world-frame agents need them;
    frames past the track's end serve padded windows, the last pose is repeated where they end).
    ``covers``: each track's scene cover (:func:`scene_cover`, for agents that read the scene;
    computed from ``tracks`` when None); ``bucket_overhead``: :func:`length_buckets`' (0: one
    call per distinct length, no padding).
    """
    s = settings or SmoothSettings()
    paths = track_paths(agent, tracks, s)
    out: list[FloatArray | None] = [None] * len(tracks)
    for path, runner in ((PATH_WHOLE, agent), (PATH_FALLBACK, s.fallback)):
        chosen = [i for i, p in enumerate(paths) if p == path]
        if not chosen:
            continue
        assert runner is not None
        by_len: dict[int, list[int]] = defaultdict(list)
        buckets = length_buckets([len(tracks[i]) for i in chosen], bucket_overhead)
        for i, b in zip(chosen, buckets, strict=True):
            by_len[b].append(i)
        for length, members in by_len.items():
            meas = np.zeros((len(members), length, 4))
            det = np.zeros((len(members), length), dtype=bool)
            for k, i in enumerate(members):  # right-padded with missed frames
                meas[k, : len(tracks[i])] = tracks[i].meas
                det[k, : len(tracks[i])] = tracks[i].detected
            T_wc = None
            if poses is not None and isinstance(runner, WorldFrameAgent):
                T_wc = np.stack([_track_poses(poses, i, length) for i in members])  # type: ignore[misc]
            est = _batched(runner, meas, det, T_wc)
            for k, i in enumerate(members):
                out[i] = est[k, : len(tracks[i])]
    windowed = [i for i, p in enumerate(paths) if p in (PATH_WINDOWS, PATH_PADDED)]
    if not windowed:
        return out
    T = s.window
    if covers is None and reads_scene(agent):
        covers = scene_cover(tracks)
    chunk: list[int] = []
    size = 0
    for n_i, i in enumerate(windowed):
        chunk.append(i)
        size += max(len(tracks[i]) - T + 1, 1)
        if size >= BATCH_WINDOWS or n_i == len(windowed) - 1:
            _estimate_windows(agent, tracks, chunk, T, poses, covers, out)
            chunk, size = [], 0
    return out


def _estimate_windows(
    agent: Agent,
    tracks: Sequence[LinkedTrack],
    members: Sequence[int],
    T: int,
    poses: Sequence[FloatArray] | None,
    covers: Sequence[FloatArray] | None,
    out: list[FloatArray | None],
) -> None:
    """Windows of the tracks ``members`` in one call: every window of T of a long track (each frame
    takes its most central window), one right-padded window of a short one."""
    meas_w, det_w, score_w, cover_w, poses_w, offsets = [], [], [], [], [], []
    offset = 0
    for i in members:
        t = tracks[i]
        L = len(t)
        if L >= T:
            idx = np.arange(L - T + 1)[:, None] + np.arange(T)[None, :]
            valid = np.ones_like(idx, dtype=bool)
        else:  # missed frames after the track's end
            idx = np.minimum(np.arange(T), L - 1)[None, :]
            valid = (np.arange(T) < L)[None, :]
        det = t.detected[idx] & valid
        meas_w.append(np.where(det[..., None], t.meas[idx], 0.0))
        det_w.append(det)
        score_w.append(np.where(det, t.scores[idx], 0.0))
        if covers is not None:
            cover_w.append(np.where(det, covers[i][idx], 0.0))
        if poses is not None:
            p = _track_poses(poses, i, max(L, T))
            assert p is not None
            poses_w.append(
                p[np.arange(L - T + 1)[:, None] + np.arange(T)[None, :]] if L >= T else p[None, :T]
            )
        offsets.append(offset)
        offset += len(idx)
    est = run_windows(
        agent,
        np.concatenate(meas_w),
        np.concatenate(det_w),
        np.concatenate(poses_w) if poses_w else None,
        np.concatenate(score_w),
        np.concatenate(cover_w) if cover_w else None,
    )
    for i, off in zip(members, offsets, strict=True):
        L = len(tracks[i])
        if L >= T:
            start = central_window_start(L, T)
            out[i] = est[off + start, np.arange(L) - start]
        else:
            out[i] = est[off, :L]
