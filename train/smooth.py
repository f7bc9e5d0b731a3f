"""``kalpose smooth``: refine a detector's KITTI tracking result files with any agent, no ground truth.

    kalpose smooth --detections DIR --agent rts-cv-tuned [--scenario kitti-mono] [--weights RUN]
                   [--sequences 1 4] [--window 20] [--link mono|lidar] [--max-gap 5]
                   [--frame world --ego-poses DIR] --out OUT

What happens to each ``DIR/NNNN.txt``:

1. **link** — its Car rows become tracks (:mod:`kalpose_env.linking`): by the file's track ids where
   they are ≥ 0, else by gated constant-velocity association with Hungarian matching (``--link``:
   the gates of a monocular detector, the default, or the tighter ones of a LiDAR detector); a
   track spans its first to its last detection, missed frames inside masked, split at gaps of more
   than ``max_gap`` frames.
2. **estimate** — the agent runs over each track's measurements ``[x, y, z, rotation_y]``:

   * agents that take any length (the Kalman filters and RTS smoothers, ``raw``) run once over the
     **whole track**;
   * a world-frame agent (``--frame world``, :mod:`agents.frame`) filters with the ego motion
     removed, reading ``T_world_cam`` of each frame from ``--ego-poses DIR`` (``DIR/NNNN.txt``, one
     row-major 3×4 pose per frame, as ``kitti_tracking/ego_poses``); estimates come back in the
     camera frame;
   * every other agent (the learned EDLKF / DeepKalPose family, the RL-tuned filters) runs on the
     track's **windows of T frames, stride 1** — exactly the windows the windows dataset would cut —
     and frame ``k`` of a track of ``L ≥ T`` frames takes the estimate of the window in which it is
     most central, the one starting at ``s(k) = clip(k − ⌊T/2⌋, 0, L − T)`` (frame ``k`` is then at
     position ``⌊T/2⌋`` of its window, or as near to it as the track's ends allow).
3. **write** — ``OUT/NNNN.txt`` is the input file with, on each smoothed detection's line, x, y, z and
   rotation_y replaced by the estimate and alpha recomputed (``alpha = wrap(ry − atan2(x, z))``, the
   KITTI definition); every other character of the file is kept byte for byte
   (:class:`kalpose_env.detection_files.ResultFile`).

**Left unchanged** (line written as it was): rows of other types; detections of tracks with fewer
than ``min_detections`` (2) detections — a single detection has nothing to be smoothed with — and,
for windowed agents, of tracks shorter than T frames (no full window); detections whose estimate
equals the measurement exactly (so ``raw`` reproduces the input file byte for byte); detections
whose estimate lies at or behind the camera plane (z ≤ 0, which result files refuse).

Agents are made by name as ``kalpose compare`` makes them: ``--scenario`` picks the shipped weights
and stored noise fits (default ``kitti-mono``), ``--weights RUN`` loads them from a training-run
directory instead (EDLKF/COB checkpoints as ``kalpose train --out RUN`` writes them, noise fits from
``RUN/kf_tuned.json`` when present). No ground truth is read.

Directory mistakes are errors naming the path (exit 2 from the CLI): a missing or empty detections
directory, no file for a requested sequence, ``--out`` equal to ``--detections``; a sequence file
without detections is logged as a warning naming it and copied.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from agents import make_agent
from agents.base import Agent
from agents.frame import WorldFrameAgent
from agents.kalman.agent import KalmanAgent
from agents.raw import RawAgent
from kalpose_env.detection_files import read_result_file, sequence_files, write_text
from kalpose_env.geometry import Z
from kalpose_env.kitti import KittiFormatError, parse_ego_poses
from kalpose_env.linking import LINK_PRESETS, LinkedTrack, LinkSettings, link_tracks
from train.cli_args import int_at_least, non_negative_int, output_dir

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: Windows per batched agent call (bounds memory on long files).
BATCH_WINDOWS = 8192


@dataclass(frozen=True)
class SmoothSettings:
    """How tracks are smoothed (module docstring).

    Args:
        window: frames per window T for windowed agents (the paper: 20).
        whole_track: run the agent on whole tracks (True), on windows (False), or decide from the
            agent (None: whole tracks for Kalman/RTS and raw agents).
        min_detections: tracks with fewer detections are left unchanged.
        link: how detections are linked into tracks.
    """

    window: int = 20
    whole_track: bool | None = None
    min_detections: int = 2
    link: LinkSettings = field(default_factory=LinkSettings)

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if self.min_detections < 1:
            raise ValueError(f"min_detections must be >= 1, got {self.min_detections}")


def takes_whole_tracks(agent: Agent) -> bool:
    """Whether an agent runs over a track of any length as one sequence (Kalman/RTS, raw; in either
    frame)."""
    inner = agent.inner if isinstance(agent, WorldFrameAgent) else agent
    return isinstance(inner, KalmanAgent | RawAgent)


def central_window_start(length: int, window: int) -> IntArray:
    """Start of the window in which each frame of a track of ``length ≥ window`` frames is most
    central: ``s(k) = clip(k − ⌊T/2⌋, 0, L − T)``."""
    if length < window:
        raise ValueError(f"a track of {length} frames has no window of {window}")
    return np.clip(np.arange(length) - window // 2, 0, length - window).astype(np.int64)


def _batched(
    agent: Agent, meas: FloatArray, detected: npt.NDArray[np.bool_], poses: FloatArray | None
) -> FloatArray:
    """The agent over windows (N, T, 4) in chunks; a world-frame agent with the ego poses (N, T, 4, 4)."""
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


def estimate_tracks(
    agent: Agent,
    tracks: Sequence[LinkedTrack],
    settings: SmoothSettings | None = None,
    poses: Sequence[FloatArray] | None = None,
) -> list[FloatArray | None]:
    """The agent's estimate (L, 4) for every track, None for tracks left unchanged (module docstring).

    Whole-track agents run on the tracks grouped by length (one batched call per length, no
    padding); windowed agents run on every window of every track in batched calls. ``poses``: the
    ego poses ``T_world_cam`` (L, 4, 4) of every track (world-frame agents need them).
    """
    s = settings or SmoothSettings()
    whole = takes_whole_tracks(agent) if s.whole_track is None else s.whole_track
    out: list[FloatArray | None] = [None] * len(tracks)
    eligible = [
        i
        for i, t in enumerate(tracks)
        if int(t.detected.sum()) >= s.min_detections and (whole or len(t) >= s.window)
    ]
    if whole:
        by_len: dict[int, list[int]] = defaultdict(list)
        for i in eligible:
            by_len[len(tracks[i])].append(i)
        for members in by_len.values():
            meas = np.stack([tracks[i].meas for i in members])
            det = np.stack([tracks[i].detected for i in members])
            T_wc = np.stack([poses[i] for i in members]) if poses is not None else None
            est = _batched(agent, meas, det, T_wc)
            for k, i in enumerate(members):
                out[i] = est[k]
        return out
    T = s.window
    metas, meas_w, det_w, poses_w = [], [], [], []
    offset = 0
    for i in eligible:
        t = tracks[i]
        starts = np.arange(len(t) - T + 1)
        idx = starts[:, None] + np.arange(T)[None, :]
        meas_w.append(t.meas[idx])
        det_w.append(t.detected[idx])
        if poses is not None:
            poses_w.append(poses[i][idx])
        metas.append((i, offset))
        offset += len(starts)
    if not metas:
        return out
    est = _batched(
        agent, np.concatenate(meas_w), np.concatenate(det_w), np.concatenate(poses_w) if poses_w else None
    )
    for i, off in metas:
        L = len(tracks[i])
        start = central_window_start(L, T)
        out[i] = est[off + start, np.arange(L) - start]
    return out


@dataclass
class SmoothStats:
    """What one smoothing run did."""

    files: int = 0
    detections: int = 0
    smoothed: int = 0
    tracks: int = 0
    tracks_smoothed: int = 0
    empty_files: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def add(self, other: SmoothStats) -> None:
        self.files += other.files
        self.detections += other.detections
        self.smoothed += other.smoothed
        self.tracks += other.tracks
        self.tracks_smoothed += other.tracks_smoothed
        self.empty_files += other.empty_files

    def summary(self) -> str:
        empty = f"; no detections in {', '.join(self.empty_files)}" if self.empty_files else ""
        return (
            f"smoothed {self.smoothed} of {self.detections} detections in {self.files} files "
            f"({self.tracks_smoothed} of {self.tracks} linked tracks; the rest written unchanged) "
            f"in {self.seconds:.1f} s{empty}"
        )


def smooth_file(
    agent: Agent,
    path: Path,
    sequence: int,
    settings: SmoothSettings | None = None,
    T_world_cam: FloatArray | None = None,
) -> tuple[str, SmoothStats]:
    """The smoothed text of one result file and what was done (module docstring); ``T_world_cam``
    (F, 4, 4): the sequence's ego pose of every frame, for world-frame agents.

    Raises:
        KittiFormatError: a detection in a frame the ego poses do not cover.
    """
    s = settings or SmoothSettings()
    rf = read_result_file(path)
    stats = SmoothStats(files=1, detections=len(rf.objects))
    if len(rf.objects) == 0:
        logger.warning("%s: no Car detections; written unchanged", path)
        stats.empty_files.append(str(path))
        return rf.text, stats
    tracks = link_tracks(rf.objects, sequence, s.link, source=str(path))
    track_poses = None
    if T_world_cam is not None:
        last = int(rf.objects.frame.max())
        if last >= len(T_world_cam):
            raise KittiFormatError(f"{path}: frame {last} has no ego pose ({len(T_world_cam)} frames given)")
        track_poses = [T_world_cam[t.frames] for t in tracks]
    estimates = estimate_tracks(agent, tracks, s, track_poses)
    rows: list[IntArray] = []
    poses: list[FloatArray] = []
    stats.tracks = len(tracks)
    for t, est in zip(tracks, estimates, strict=True):
        if est is None:
            continue
        stats.tracks_smoothed += 1
        at = np.flatnonzero(t.detected)
        e = est[at]
        # an estimate at or behind the camera plane would not be a valid result line: keep the pose
        changed = np.any(e != t.meas[at], axis=1) & (e[:, Z] > 0)
        rows.append(t.rows[at][changed])
        poses.append(e[changed])
    r = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    p = np.concatenate(poses) if poses else np.zeros((0, 4))
    stats.smoothed = len(r)
    return rf.with_poses(r, p), stats


def smooth_directory(
    agent: Agent,
    detections: str | Path,
    out: str | Path,
    sequences: Sequence[int] | None = None,
    settings: SmoothSettings | None = None,
    ego_poses: str | Path | None = None,
) -> SmoothStats:
    """Smooth every ``NNNN.txt`` of ``detections`` (or those of ``sequences``) into ``out``;
    ``ego_poses``: the folder of per-sequence ego-pose files a world-frame agent reads.

    Raises:
        FileNotFoundError: the directory is missing, holds no ``NNNN.txt`` file, or lacks the file
            of a requested sequence; an ego-pose file is missing.
        ValueError: ``out`` is the detections directory itself; a world-frame agent without
            ``ego_poses``.
    """
    t0 = time.perf_counter()
    det_dir, out_dir = Path(detections), Path(out)
    files = sequence_files(det_dir)
    if not files:
        raise FileNotFoundError(
            f"no KITTI tracking result files (NNNN.txt) in the detections directory {det_dir}"
        )
    if out_dir.resolve() == det_dir.resolve():
        raise ValueError(
            f"--out must differ from --detections ({det_dir}): the input files would be overwritten"
        )
    if sequences is not None:
        missing = [int(q) for q in sequences if int(q) not in files]
        if missing:
            raise FileNotFoundError(
                f"no result file for sequence(s) {', '.join(f'{q:04d}' for q in missing)} in {det_dir} "
                f"(it has {', '.join(f'{q:04d}' for q in files)})"
            )
        files = {int(q): files[int(q)] for q in sequences}
    world = isinstance(agent, WorldFrameAgent)
    if world and ego_poses is None:
        raise ValueError(
            "a world-frame agent needs the ego poses: pass --ego-poses DIR "
            "(e.g. data/kitti_tracking/ego_poses) or filter in the camera frame"
        )
    total = SmoothStats()
    for seq, path in files.items():
        T_wc = None
        if world and ego_poses is not None:
            pose_path = Path(ego_poses) / f"{seq:04d}.txt"
            if not pose_path.is_file():
                raise FileNotFoundError(f"ego-pose file not found for sequence {seq:04d}: {pose_path}")
            T_wc = parse_ego_poses(pose_path)
        text, st = smooth_file(agent, path, seq, settings, T_wc)
        write_text(out_dir / path.name, text)
        total.add(st)
    total.seconds = time.perf_counter() - t0
    return total


def weights_kwargs(run: str | Path | None) -> dict[str, Any]:
    """Agent keyword arguments that load learned weights and noise fits from a run directory."""
    if run is None:
        return {}
    d = Path(run)
    if not d.is_dir():
        raise FileNotFoundError(f"--weights run directory not found: {d}")
    kw: dict[str, Any] = {"checkpoint": str(d)}
    if (d / "kf_tuned.json").is_file():
        kw["params_path"] = str(d / "kf_tuned.json")
    return kw


def add_smooth_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``smooth`` command to ``subparsers`` (from ``ArgumentParser.add_subparsers``)."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "smooth",
        help="smooth KITTI tracking result files with an agent (no ground truth); same files out",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--detections", type=Path, required=True, help="folder of NNNN.txt result files")
    p.add_argument("--agent", required=True, help="agent name (see kalpose compare), e.g. rts-cv-tuned")
    p.add_argument("--out", type=output_dir, required=True, help="folder for the smoothed NNNN.txt files")
    p.add_argument(
        "--scenario",
        default="kitti-mono",
        help="whose shipped weights / noise fits to use (default kitti-mono)",
    )
    p.add_argument("--weights", type=Path, default=None, help="training-run directory with weights and fits")
    p.add_argument("--sequences", type=non_negative_int, nargs="+", default=None, help="only these sequences")
    p.add_argument(
        "--window", type=int_at_least(2), default=20, help="frames per window T of windowed agents"
    )
    p.add_argument(
        "--link",
        choices=sorted(LINK_PRESETS),
        default="mono",
        help="association gates: mono (image-based detectors, default) or lidar (tighter)",
    )
    p.add_argument(
        "--max-gap",
        type=non_negative_int,
        default=LinkSettings.max_gap,
        help="missed frames bridged in a track",
    )
    p.add_argument(
        "--train-seed", type=non_negative_int, default=0, help="training seed of shipped learned weights"
    )
    p.add_argument(
        "--frame",
        choices=("camera", "world"),
        default=None,
        help="filter in the camera or the world frame (world needs --ego-poses); default: the agent's "
        "(the camera frame without --ego-poses)",
    )
    p.add_argument("--ego-poses", type=Path, default=None, help="folder of NNNN.txt ego poses (T_world_cam)")
    p.set_defaults(func=run_smooth)
    return p


def run_smooth(ns: argparse.Namespace) -> int:
    """Handler of ``kalpose smooth``."""
    kwargs: dict[str, Any] = {"scenario": ns.scenario, **weights_kwargs(ns.weights)}
    if ns.train_seed:
        kwargs["train_seed"] = ns.train_seed
    frame = ns.frame
    if frame is None and ns.ego_poses is None:  # no ego poses: a world-default agent smooths in the camera
        frame = "camera"
    agent = make_agent(ns.agent, frame=frame, **kwargs)
    link = replace(LINK_PRESETS[ns.link], max_gap=ns.max_gap)
    settings = SmoothSettings(window=ns.window, link=link)
    stats = smooth_directory(agent, ns.detections, ns.out, ns.sequences, settings, ns.ego_poses)
    print(stats.summary())
    print(f"wrote {stats.files} files to {ns.out}")
    return 0
