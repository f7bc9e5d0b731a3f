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

   * agents that take any length (the Kalman filters and RTS smoothers, the robust smoother and
     filter ``rts-robust-tuned`` / ``kf-robust-tuned``, ``raw``) run once over the **whole track**
     (tracks of a batch of files padded into a few length buckets, one batched call each);
   * a world-frame agent (``--frame world``, :mod:`agents.frame`) filters with the ego motion
     removed, reading ``T_world_cam`` of each frame from ``--ego-poses DIR`` (``DIR/NNNN.txt``, one
     row-major 3×4 pose per frame, as ``kitti_tracking/ego_poses``); estimates come back in the
     camera frame;
   * every other agent (the learned EDLKF / DeepKalPose family, the hybrid smoothers, the RL-tuned
     filters) runs on windows of the agent's trained T frames (20):

     - a track of ``L ≥ T`` frames: its windows of T frames, stride 1 — exactly the windows the
       windows dataset would cut — and frame ``k`` takes the estimate of the window in which it is
       most central, the one starting at ``s(k) = clip(k − ⌊T/2⌋, 0, L − T)`` (frame ``k`` is then
       at position ``⌊T/2⌋`` of its window, or as near to it as the track's ends allow);
     - a track of ``2 ≤ L < T`` frames (about half of the PointRCNN detections): **padded** — one
       window of T frames, its L frames first and ``T − L`` missed frames after them (measurement 0,
       ``detected`` False, the camera's ego poses of those frames). That is a window the agents
       were trained on (a car the detector lost), it keeps every position feature (``k / (T − 1)``
       of ``hybrid-rts``, ``hybrid-rts-noise``, ``deepkalpose-fused``, the RL tuners) as trained,
       and for a causal filter (the RL tuners) the missed frames after the track cannot change its
       estimates;
     - except for the EDLKF networks (``edlkf-*``, ``deepkalpose*``): they start from a zero state
       and need frames to converge, and on kitti-mono subval windows cut to L frames they are worse
       than raw whether shorter or padded (relative position error, raw 4.19 / 4.20 %: ``deepkalpose``
       6.69 / 5.72 % at L = 2 and 4.37 / 4.53 % at L = 5, shorter / padded) — so their short
       tracks are smoothed by the **model-based fallback** :data:`FALLBACK_AGENT`
       (``rts-cv-tuned``, 3.98 % and 3.71 %: the stored fit of the same ``--scenario`` or
       ``--weights RUN``, in the agent's frame), and the log and the summary say so.

     The agent sees each window as :meth:`Agent.estimate` would see it in a windows dataset: a
     backward EDLKF branch the reversed window, a world-frame agent the ego poses, and an agent
     that reads the detections' scene (``hybrid-rts-noise``) each detection's **score** (the file's
     score column, 0 where missed) and its **cover** — the share of its image box hidden by nearer
     detections of the same frame, computed by the windows dataset's own
     :func:`~kalpose_env.scene_context.window_cover` over *every* Car detection of the file — and
     the truncation of the measured box, so no warning about missing signals is logged.
3. **write** — ``OUT/NNNN.txt`` is the input file with, on each smoothed detection's line, x, y, z and
   rotation_y replaced by the estimate and alpha recomputed (``alpha = wrap(ry − atan2(x, z))``, the
   KITTI definition); every other character of the file is kept byte for byte
   (:class:`kalpose_env.detection_files.ResultFile`).

The summary line (and :class:`SmoothStats`) gives the share of the detections in linked tracks of
at least ``min_detections`` (2) detections that were smoothed, and the tracks and detections that
took each path (whole track, windows of T, padded, fallback, too few detections).

**Left unchanged** (line written as it was): rows of other types; detections of tracks with fewer
than ``min_detections`` (2) detections — a single detection has nothing to be smoothed with;
detections whose estimate equals the measurement exactly (so ``raw`` reproduces the input file
byte for byte); detections whose estimate lies at or behind the camera plane (z ≤ 0, which result
files refuse).

Agents are made by name as ``kalpose compare`` makes them: ``--scenario`` picks the shipped weights
and stored noise fits (default ``kitti-mono``), ``--weights RUN`` loads them from a training-run
directory instead (EDLKF/COB checkpoints as ``kalpose train --out RUN`` writes them, noise fits from
``RUN/kf_tuned.json`` when present). No ground truth is read.

Directory mistakes are errors naming the path (exit 2 from the CLI): a missing or empty detections
directory, no file for a requested sequence, ``--out`` equal to ``--detections``; a sequence file
without detections is logged as a warning naming it and copied.

Running the agent on the linked tracks (the paths, the windows, the fallback) is
:mod:`train.track_estimates`; the command line is :mod:`train.smooth_cli`, the parallel engines
:mod:`train.smooth_engine`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from agents.base import Agent
from agents.frame import WorldFrameAgent
from kalpose_env.atomic import staged_folder
from kalpose_env.detection_files import ResultFile, read_result_file, sequence_files, write_text
from kalpose_env.ego import poses_to_world
from kalpose_env.geometry import Z
from kalpose_env.kitti import KittiFormatError, parse_ego_poses
from kalpose_env.linking import LinkedTrack, link_tracks_stats
from train.track_estimates import (
    FALLBACK_AGENT,
    PATH_FALLBACK,
    PATH_PADDED,
    PATH_SINGLE,
    PATH_WHOLE,
    PATH_WINDOWS,
    PATHS,
    SmoothSettings,
    estimate_tracks,
    reads_scene,
    scene_cover,
    track_paths,
)

logger = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


@dataclass
class SmoothStats:
    """What one smoothing run did: detections and tracks per path (:data:`PATHS`), the detections
    in linked tracks of at least ``min_detections`` (``eligible``) and the splits of the link gate."""

    files: int = 0
    detections: int = 0
    smoothed: int = 0
    eligible: int = 0
    tracks: int = 0
    tracks_smoothed: int = 0
    path_tracks: dict[str, int] = field(default_factory=dict)
    path_detections: dict[str, int] = field(default_factory=dict)
    gate_splits: int = 0
    empty_files: list[str] = field(default_factory=list)
    seconds: float = 0.0
    window: int = 0

    def add(self, other: SmoothStats) -> None:
        self.files += other.files
        self.detections += other.detections
        self.smoothed += other.smoothed
        self.eligible += other.eligible
        self.tracks += other.tracks
        self.tracks_smoothed += other.tracks_smoothed
        for k, v in other.path_tracks.items():
            self.path_tracks[k] = self.path_tracks.get(k, 0) + v
        for k, v in other.path_detections.items():
            self.path_detections[k] = self.path_detections.get(k, 0) + v
        self.gate_splits += other.gate_splits
        self.empty_files += other.empty_files
        self.window = self.window or other.window

    @property
    def share_smoothed(self) -> float:
        """Smoothed detections / detections in linked tracks of ≥ ``min_detections`` (1 if none)."""
        return self.smoothed / self.eligible if self.eligible else 1.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready numbers (with :attr:`share_smoothed`)."""
        d = asdict(self)
        d["share_smoothed"] = self.share_smoothed
        return d

    def summary(self) -> str:
        empty = f"; no detections in {', '.join(self.empty_files)}" if self.empty_files else ""
        t = f" = {self.window}" if self.window else ""
        names = {
            PATH_WHOLE: "whole",
            PATH_WINDOWS: f"windows of T{t}",
            PATH_PADDED: f"shorter than T{t}, padded with missed frames",
            PATH_FALLBACK: f"shorter than T{t}, by the fallback {FALLBACK_AGENT}",
            PATH_SINGLE: "too few detections, unchanged",
        }
        parts = [
            f"{self.path_tracks[p]} {names[p]} ({self.path_detections.get(p, 0)} detections)"
            for p in PATHS
            if self.path_tracks.get(p)
        ]
        return (
            f"smoothed {self.smoothed} of {self.detections} detections in {self.files} files: "
            f"{100 * self.share_smoothed:.1f} % of the {self.eligible} in linked tracks of >= 2 "
            f"detections; tracks: {'; '.join(parts) or 'none'}; {self.gate_splits} track(s) split by "
            f"the link gate; in {self.seconds:.1f} s{empty}"
        )


@dataclass
class _LinkedFile:
    """One file read and linked, waiting for its estimates: the file, its tracks, their ego poses
    (world-frame agents) and the statistics so far."""

    rf: ResultFile
    tracks: list[LinkedTrack]
    poses: list[FloatArray] | None
    stats: SmoothStats


def _link_file(path: Path, sequence: int, s: SmoothSettings, T_world_cam: FloatArray | None) -> _LinkedFile:
    """Read and link one file (module docstring, step 1) and cut its tracks' ego poses."""
    rf = read_result_file(path)
    stats = SmoothStats(files=1, detections=len(rf.objects), window=s.window)
    if len(rf.objects) == 0:
        logger.warning("%s: no Car detections; written unchanged", path)
        stats.empty_files.append(str(path))
        return _LinkedFile(rf, [], None, stats)
    linked = link_tracks_stats(rf.objects, sequence, s.link, source=str(path))
    stats.gate_splits = linked.gate_splits
    track_poses = None
    if T_world_cam is not None:
        last = int(rf.objects.frame.max())
        if last >= len(T_world_cam):
            raise KittiFormatError(f"{path}: frame {last} has no ego pose ({len(T_world_cam)} frames given)")
        end = len(T_world_cam) - 1
        track_poses = [
            T_world_cam[np.minimum(t.frames[0] + np.arange(max(len(t), s.window)), end)]
            for t in linked.tracks
        ]
        ratio = ego_motion_ratio(linked.tracks, T_world_cam)
        if ratio > EGO_CHECK_RATIO:
            logger.warning(
                "%s: in the world frame of its ego poses the tracks move %.2g× less smoothly than in "
                "the camera frame (their own sequence's poses make them smoother): are the ego poses "
                "of this sequence?",
                path,
                ratio,
            )
    return _LinkedFile(rf, linked.tracks, track_poses, stats)


#: Frames between the three detections of :func:`ego_motion_ratio`'s second differences.
EGO_CHECK_LAG = 5
#: :func:`ego_motion_ratio` above which the ego poses look like another sequence's (module docstring).
EGO_CHECK_RATIO = 1.3


def ego_motion_ratio(tracks: Sequence[LinkedTrack], T_world_cam: FloatArray) -> float:
    """How much less smooth the tracks move in the world frame of these ego poses than in the
    camera frame: the median over detection triples ``k`` frames apart (``k`` =
    :data:`EGO_CHECK_LAG`) of ``|p(t) − 2 p(t−k) + p(t−2k)|`` in the world frame, over the same in the
    camera frame (NaN without such a triple). The sequence's own poses remove the ego car's turns
    and speed changes: 0.30–1.03 on the repository's 26 files (13 PointRCNN, 13 lifted RRC, their
    own poses); another sequence's add some: above :data:`EGO_CHECK_RATIO` smoothing warns, which
    flags 110 of the 238 pairings of those files with a long-enough pose file of another sequence
    and none with their own. A heuristic: a warning, not a refusal (an ego car that barely moves
    gives ≈ 1 with any poses)."""
    k = EGO_CHECK_LAG
    cam: list[FloatArray] = []
    world: list[FloatArray] = []
    for t in tracks:
        if len(t) < 2 * k + 1:
            continue
        d = t.detected
        ok = d[2 * k :] & d[k:-k] & d[: -2 * k]
        if not ok.any():
            continue
        p = t.meas[:, :3]
        w = poses_to_world(t.meas, T_world_cam[t.frames])[:, :3]
        for a, out in ((p, cam), (w, world)):
            out.append(np.linalg.norm(a[2 * k :] - 2 * a[k:-k] + a[: -2 * k], axis=1)[ok])
    if not cam:
        return float("nan")
    c = float(np.median(np.concatenate(cam)))
    return float(np.median(np.concatenate(world))) / c if c > 0 else float("nan")


def _written(f: _LinkedFile, paths: Sequence[str], estimates: Sequence[FloatArray | None]) -> str:
    """The smoothed text of a linked file from its tracks' estimates (module docstring, step 3);
    counts into ``f.stats``."""
    stats = f.stats
    rows: list[IntArray] = []
    poses: list[FloatArray] = []
    stats.tracks = len(f.tracks)
    for t, p, est in zip(f.tracks, paths, estimates, strict=True):
        n_det = int(t.detected.sum())
        stats.path_tracks[p] = stats.path_tracks.get(p, 0) + 1
        stats.path_detections[p] = stats.path_detections.get(p, 0) + n_det
        if p != PATH_SINGLE:
            stats.eligible += n_det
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
    p_ = np.concatenate(poses) if poses else np.zeros((0, 4))
    stats.smoothed = len(r)
    return f.rf.with_poses(r, p_) if f.tracks else f.rf.text


def smooth_files(
    agent: Agent,
    files: Sequence[tuple[Path, int, FloatArray | None]],
    settings: SmoothSettings | None = None,
) -> list[tuple[str, SmoothStats]]:
    """The smoothed text and statistics of each file of one batch ``files`` (path, sequence, the
    sequence's ego poses ``T_world_cam`` (F, 4, 4) for world-frame agents, else None): every file
    read and linked, then the tracks of all of them estimated together
    (:func:`~train.track_estimates.estimate_tracks`: one batched call per length bucket over the
    batch), then each file written. A pure function of its arguments; the batch decides how the
    agent's calls are batched, so callers split a directory into the same batches
    (:func:`file_groups`) however many workers run them.

    Raises:
        KittiFormatError: a detection in a frame the ego poses do not cover.
        ValueError: ego poses given for some files of the batch and not for others.
    """
    s = settings or SmoothSettings()
    if len({T is None for _, _, T in files}) > 1:
        raise ValueError("ego poses must be given for every file of a batch or for none")
    linked = [_link_file(path, seq, s, T) for path, seq, T in files]
    tracks = [t for f in linked for t in f.tracks]
    world = bool(files) and files[0][2] is not None
    poses = [p for f in linked for p in (f.poses or [])] if world else None
    covers = [c for f in linked for c in scene_cover(f.tracks)] if reads_scene(agent) else None
    paths = track_paths(agent, tracks, s)
    estimates = estimate_tracks(agent, tracks, s, poses, covers=covers)
    out = []
    lo = 0
    for f in linked:
        hi = lo + len(f.tracks)
        out.append((_written(f, paths[lo:hi], estimates[lo:hi]), f.stats))
        lo = hi
    return out


def smooth_file(
    agent: Agent,
    path: Path,
    sequence: int,
    settings: SmoothSettings | None = None,
    T_world_cam: FloatArray | None = None,
) -> tuple[str, SmoothStats]:
    """The smoothed text of one result file and what was done (module docstring); ``T_world_cam``
    (F, 4, 4): the sequence's ego pose of every frame, for world-frame agents. The file alone as
    one batch of :func:`smooth_files`.

    Raises:
        KittiFormatError: a detection in a frame the ego poses do not cover.
    """
    return smooth_files(agent, [(path, sequence, T_world_cam)], settings)[0]


def file_groups(sizes: Sequence[int], group_bytes: int) -> list[list[int]]:
    """The batches of :func:`smooth_files` a directory is smoothed in: the indices of files of
    ``sizes`` bytes (in sequence order) cut into consecutive groups, each closed once it holds
    ``group_bytes`` or more (:attr:`~train.track_estimates.SmoothSettings.group_bytes`). The same
    groups for one process and for every engine, so their output is the same bytes."""
    groups: list[list[int]] = []
    size = 0
    for i, n in enumerate(sizes):
        if not groups or size >= group_bytes:
            groups.append([])
            size = 0
        groups[-1].append(i)
        size += int(n)
    return groups


def smooth_directory(
    agent: Agent,
    detections: str | Path,
    out: str | Path,
    sequences: Sequence[int] | None = None,
    settings: SmoothSettings | None = None,
    ego_poses: str | Path | None = None,
    overwrite: bool = False,
) -> SmoothStats:
    """Smooth every ``NNNN.txt`` of ``detections`` (or those of ``sequences``) into ``out``;
    ``ego_poses``: the folder of per-sequence ego-pose files a world-frame agent reads.

    All or nothing (:func:`kalpose_env.atomic.staged_folder`): the files are written into a
    temporary folder beside ``out``, renamed into place only when every file succeeded; a
    non-empty ``out`` is refused unless ``overwrite`` (which replaces it whole, so no file of an
    earlier run is kept and scored with the new ones).

    Raises:
        FileNotFoundError: the directory is missing, holds no ``NNNN.txt`` file, or lacks the file
            of a requested sequence; an ego-pose file is missing.
        ValueError: ``out`` is the detections directory itself; a world-frame agent without
            ``ego_poses``.
        FileExistsError: ``out`` is not empty and ``overwrite`` is False.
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
    pose_paths: dict[int, Path] = {}
    if world and ego_poses is not None:
        for seq in files:  # every ego-pose file checked before the first file is smoothed
            pose_paths[seq] = Path(ego_poses) / f"{seq:04d}.txt"
            if not pose_paths[seq].is_file():
                raise FileNotFoundError(f"ego-pose file not found for sequence {seq:04d}: {pose_paths[seq]}")
    total = SmoothStats()
    s = settings or SmoothSettings()
    items = list(files.items())
    groups = file_groups([path.stat().st_size for _, path in items], s.group_bytes)
    with staged_folder(out_dir, overwrite) as stage:
        done = 0
        for group in groups:
            batch = []
            for i in group:
                seq, path = items[i]
                batch.append((path, seq, parse_ego_poses(pose_paths[seq]) if seq in pose_paths else None))
            for (path, _, _), (text, st) in zip(batch, smooth_files(agent, batch, s), strict=True):
                write_text(stage / path.name, text)
                total.add(st)
            done += len(group)
            if len(files) > 5:
                logger.info("smoothed %s (%d of %d files)", batch[-1][0].name, done, len(files))
    total.seconds = time.perf_counter() - t0
    return total
