"""``kalpose smooth`` as a library: untouched fields byte for byte, the combination rule, and the
smoothed files scored through the windows path give compare's estimates."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from agents import make_agent
from agents.base import Agent
from agents.frame import WorldFrameAgent
from kalpose_env.detection_files import ALPHA_FIELD, POSE_FIELDS, observation_angle
from kalpose_env.detectors import MonoDetector
from kalpose_env.kitti import load_kitti_tracks, parse_kitti_file
from kalpose_env.linking import LinkedTrack
from kalpose_env.metrics import evaluate
from kalpose_env.paths import data_root
from kalpose_env.simulated_detections import MonoFileModel, write_mono_detections
from kalpose_env.windows import build_windows
from train.smooth import smooth_directory, smooth_file
from train.track_estimates import SmoothSettings, central_window_start, estimate_tracks, takes_whole_tracks

DATA = data_root()
POINTRCNN = DATA / "detections" / "pointrcnn"
REPLACED = {*POSE_FIELDS, ALPHA_FIELD}


def _pieces(line: str) -> list[str]:
    """Fields and the separators between them (the separators at odd positions)."""
    return re.split(r"(\s+)", line)


@pytest.mark.parametrize("agent_name", ["rts-cv-tuned", "deepkalpose"])
def test_round_trip_keeps_untouched_fields_byte_for_byte(tmp_path: Path, agent_name: str) -> None:
    agent = make_agent(agent_name, scenario="kitti-mono", frame="camera")
    stats = smooth_directory(agent, POINTRCNN, tmp_path, sequences=[6])
    src = (POINTRCNN / "0006.txt").read_bytes().decode().splitlines(keepends=True)
    out = (tmp_path / "0006.txt").read_bytes().decode().splitlines(keepends=True)
    assert len(out) == len(src) and stats.files == 1 and stats.smoothed > 0.5 * stats.detections
    changed = 0
    for a, b in zip(src, out, strict=True):
        pa, pb = _pieces(a), _pieces(b)
        assert len(pa) == len(pb)
        fa, fb = pa[0::2], pb[0::2]
        assert pa[1::2] == pb[1::2]  # every separator, and the line ending
        assert [x for i, x in enumerate(fa) if i not in REPLACED] == [
            x for i, x in enumerate(fb) if i not in REPLACED
        ]
        if a != b:
            changed += 1
            pose = np.array([float(fb[i]) for i in POSE_FIELDS])
            assert abs(float(fb[ALPHA_FIELD]) - observation_angle(pose)) < 1e-6
            assert -np.pi <= pose[3] < np.pi
    assert changed == stats.smoothed
    # the raw agent changes nothing: one output file per input file, each the input byte for byte
    raw = smooth_directory(make_agent("raw"), POINTRCNN, tmp_path / "raw")
    names = sorted(p.name for p in POINTRCNN.glob("*.txt"))
    assert raw.smoothed == 0 and raw.files == len(names) == 13
    assert sorted(p.name for p in (tmp_path / "raw").iterdir()) == names
    for name in names:
        assert (tmp_path / "raw" / name).read_bytes() == (POINTRCNN / name).read_bytes()


def test_combination_rule_and_eligibility() -> None:
    np.testing.assert_array_equal(central_window_start(25, 20), [0] * 11 + [1, 2, 3, 4, 5] + [5] * 9)
    np.testing.assert_array_equal(central_window_start(20, 20), np.zeros(20))
    with pytest.raises(ValueError, match="no window"):
        central_window_start(19, 20)

    class Position(Agent):
        """Outputs each frame's position in its window (to see which window a frame came from)."""

        def estimate_arrays(self, meas: np.ndarray, detected: np.ndarray) -> np.ndarray:
            n, t, _ = meas.shape
            out = np.zeros((n, t, 4))
            out[..., 0] = np.arange(t)
            out[..., 1] = meas[:, :1, 2]  # the window's first frame, via its z
            return out

    L = 26
    z = np.arange(L, dtype=float)
    track = LinkedTrack(0, 0, np.arange(L), np.arange(L), np.stack([z, z, z, z], 1), np.ones(L, dtype=bool))
    short = LinkedTrack(0, 1, np.arange(5), np.arange(5), np.ones((5, 4)), np.ones(5, dtype=bool))
    est = estimate_tracks(Position(), [track, short], SmoothSettings(window=20))
    assert est[1] is not None  # shorter than a window: one padded window (test_smooth_short_tracks.py)
    e = est[0]
    assert e is not None
    s = central_window_start(L, 20)
    np.testing.assert_array_equal(e[:, 0], np.arange(L) - s)  # position in the chosen window
    np.testing.assert_array_equal(e[:, 1], s)  # the chosen window's first frame
    assert takes_whole_tracks(make_agent("rts-cv")) and not takes_whole_tracks(
        make_agent("deepkalpose", scenario="kitti-mono")
    )


def _runs(ds) -> list[tuple[int, int]]:  # type: ignore[no-untyped-def]
    """(first window, number of windows) of every track piece of a stride-1 windows dataset."""
    runs, i = [], 0
    while i < ds.n_windows:
        j = i
        while (
            j + 1 < ds.n_windows
            and ds.sequence[j + 1] == ds.sequence[i]
            and ds.track[j + 1] == ds.track[i]
            and ds.first_frame[j + 1] == ds.first_frame[j] + 1
        ):
            j += 1
        runs.append((i, j - i + 1))
        i = j + 1
    return runs


@pytest.mark.parametrize(
    ("agent_name", "frame", "tol"),
    [("deepkalpose", "camera", 1e-4), ("rts-cv-tuned", "camera", 2e-6), ("rts-cv-tuned", "world", 2e-6)],
)
def test_smoothed_files_scored_give_compares_estimates(
    kitti_root: Path, tmp_path: Path, agent_name: str, frame: str, tol: float
) -> None:
    """Files of the simulated detector (with track ids) → smooth → scored through the windows path
    with the file detector, against the labels: on every track piece whose detections span it (its
    first and last frames detected, no gap longer than the linking's max_gap), each frame is the
    estimate compare computes on the kitti-mono windows of that piece — from the window where the
    frame is most central for a windowed agent, from the whole piece for a whole-track one — and
    the metrics are the same numbers. A world-frame agent reads the sequences' ego poses."""
    seqs, seed, T = [4, 12, 18], 0, 20
    write_mono_detections(tmp_path / "det", kitti_root, seqs, seed, model=MonoFileModel(write_track_ids=True))
    agent = make_agent(agent_name, scenario="kitti-mono", frame=frame)
    ego = kitti_root / "ego_poses" if frame == "world" else None
    smooth_directory(agent, tmp_path / "det", tmp_path / "sm", ego_poses=ego)
    ds = build_windows("kitti", "mono", T, 1, "all", seed, sequences=seqs)  # compare's windows
    scored = build_windows(
        "kitti", "file", T, 1, "all", seed, sequences=seqs, detections=str(tmp_path / "sm")
    )
    gt_tracks = load_kitti_tracks(kitti_root, seqs)
    detections = MonoDetector().detect(gt_tracks, seed)  # the draw the windows were cut from
    tracks = {
        (t.sequence, t.track_id, int(t.frames[0])): (*md, t.T_world_cam)
        for t, md in zip(gt_tracks, detections, strict=True)
    }
    est = agent.estimate(ds)  # what compare scores
    oracle = np.zeros_like(ds.meas)
    spanned = np.zeros(ds.n_windows, dtype=bool)
    for i, n in _runs(ds):
        meas, det, T_wc = tracks[(int(ds.sequence[i]), int(ds.track[i]), int(ds.first_frame[i]))]
        frames = np.flatnonzero(det)
        spanned[i : i + n] = det[0] and det[-1] and np.diff(frames).max(initial=1) - 1 <= 5
        L = n + T - 1
        assert len(det) == L
        if takes_whole_tracks(agent):
            z = np.where(det[:, None], meas, 0.0)[None]
            if frame == "world":
                assert isinstance(agent, WorldFrameAgent)
                comb = agent.estimate_world(z, det[None], T_wc[None])[0]
            else:
                comb = agent.estimate_arrays(z, det[None])[0]
        else:
            s = central_window_start(L, T)
            comb = est[i + s, np.arange(L) - s]
        for w in range(n):
            oracle[i + w] = comb[w : w + T]
    assert spanned.sum() > 300
    if frame == "world":  # the ego motion matters: the camera-frame smoother gives other poses
        smooth_directory(
            make_agent(agent_name, scenario="kitti-mono", frame="camera"), tmp_path / "det", tmp_path / "cam"
        )
        cam = build_windows(
            "kitti", "file", T, 1, "all", seed, sequences=seqs, detections=str(tmp_path / "cam")
        )
        assert np.abs(cam.meas - scored.meas)[spanned].max() > 0.1
    sub = spanned[:, None] & ds.detected
    np.testing.assert_array_equal(scored.detected[spanned], ds.detected[spanned])  # every detection found
    yaw = np.angle(np.exp(1j * (scored.meas[..., 3] - oracle[..., 3])))
    err = np.maximum(np.abs(scored.meas[..., :3] - oracle[..., :3]).max(-1), np.abs(yaw))
    assert err[sub].max() < tol
    a = evaluate(
        scored.meas[spanned], ds.gt[spanned], ds.detected[spanned], ds.depth[spanned], ds.occlusion[spanned]
    )
    b = evaluate(
        oracle[spanned], ds.gt[spanned], ds.detected[spanned], ds.depth[spanned], ds.occlusion[spanned]
    )
    for key in ("ared_pct", "acc_pi6_pct", "acc_pi18_pct", "mederr_deg"):
        assert a[key] == pytest.approx(b[key], abs=1e-3), key


def test_directory_errors_and_empty_file_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    agent = make_agent("rts-cv", frame="camera")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no KITTI tracking result files"):
        smooth_directory(agent, empty, tmp_path / "o")
    with pytest.raises(FileNotFoundError, match="not found"):
        smooth_directory(agent, tmp_path / "missing", tmp_path / "o")
    with pytest.raises(FileNotFoundError, match="sequence\\(s\\) 0001"):
        smooth_directory(agent, POINTRCNN, tmp_path / "o", sequences=[1])
    with pytest.raises(ValueError, match="must differ"):
        smooth_directory(agent, POINTRCNN, POINTRCNN)
    with pytest.raises(ValueError, match="needs the ego poses"):
        smooth_directory(make_agent("rts-cv", frame="world"), POINTRCNN, tmp_path / "o")
    with pytest.raises(FileNotFoundError, match="ego-pose file not found for sequence 0006"):
        smooth_directory(make_agent("rts-cv", frame="world"), POINTRCNN, tmp_path / "o", [6], ego_poses=empty)
    (empty / "0003.txt").write_text("")
    (empty / "0004.txt").write_text("0 -1 Pedestrian -1 -1 0 1 2 3 4 1.7 0.6 0.8 1 1.6 9 0.1 0.9\n")
    with caplog.at_level("WARNING"):
        stats = smooth_directory(agent, empty, tmp_path / "o")
    assert "0003.txt" in caplog.text and "0004.txt" in caplog.text
    assert len(stats.empty_files) == 2 and (tmp_path / "o" / "0004.txt").read_text().startswith(
        "0 -1 Pedestrian"
    )
    text, st = smooth_file(agent, POINTRCNN / "0017.txt", 17)  # all false positives: smoothed anyway
    assert st.detections == len(parse_kitti_file(POINTRCNN / "0017.txt", with_score=True)) and text
