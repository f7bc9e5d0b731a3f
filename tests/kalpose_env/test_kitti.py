"""KITTI labels and detection files: loading, gaps, errors with file:line, association."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from kalpose_env.kitti import FileDetector, KittiFormatError, load_kitti_tracks, parse_kitti_file
from kalpose_env.windows import _CACHE, build_windows


def test_all_sequences_load_with_facts_from_readme(kitti_root: Path) -> None:
    tracks = load_kitti_tracks(kitti_root, range(21))
    assert sum(len(t) for t in tracks) == 27300  # Car boxes, README facts
    assert len({(t.sequence, t.track_id) for t in tracks}) == 579  # Car tracks
    z = np.concatenate([t.gt[:, 2] for t in tracks])
    assert np.median(z) == pytest.approx(26.6, abs=0.1)
    assert not any(t.sequence == 17 for t in tracks)  # 0017 has no Car
    assert {t.fx for t in tracks if t.sequence == 15} == {707.0493}
    for t in tracks:
        assert np.all(np.diff(t.frames) == 1)


def test_kitti_windows_split_and_root_env(kitti_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    ds = build_windows("kitti", "gaussian", split="subval", kitti_root=kitti_root)
    assert set(np.unique(ds.sequence)) <= {1, 4, 11, 12, 13, 14, 15, 18}
    assert ds.occlusion.max() <= 3 and ds.truncation.max() <= 1.0
    monkeypatch.setenv("KALPOSE_KITTI_ROOT", "/nonexistent/kitti")
    _CACHE.clear()
    with pytest.raises(FileNotFoundError, match=r"/nonexistent/kitti.*KALPOSE_KITTI_ROOT"):
        build_windows("kitti", "gaussian", split="subval")


def _write(tmp: Path, name: str, text: str) -> Path:
    p = tmp / name
    p.write_text(text)
    return p


def test_malformed_lines_report_file_and_line(tmp_path: Path) -> None:
    good = "0 1 Car 0 0 -1.5 10 10 50 50 1.5 1.6 3.9 1.0 1.6 20.0 -1.57"
    p = _write(tmp_path, "a.txt", good + "\n" + good.replace(" 20.0 ", " abc ") + "\n")
    with pytest.raises(KittiFormatError, match=r"a\.txt:2: non-numeric"):
        parse_kitti_file(p, with_score=False)
    p = _write(tmp_path, "b.txt", good + "\n\n0 1 Car 0 0\n")
    with pytest.raises(KittiFormatError, match=r"b\.txt:3: expected 17 fields"):
        parse_kitti_file(p, with_score=False)
    p = _write(tmp_path, "c.txt", good.replace(" 20.0 ", " nan ") + "\n")
    with pytest.raises(KittiFormatError, match=r"c\.txt:1: non-finite"):
        parse_kitti_file(p, with_score=False)


def test_empty_and_dontcare_only_sequence(tmp_path: Path) -> None:
    (tmp_path / "label_02").mkdir()
    _write(tmp_path / "label_02", "0000.txt", "")
    dc = "0 -1 DontCare -1 -1 -10 1 1 5 5 -1000 -1000 -1000 -10 -1 -1 -1\n"
    _write(tmp_path / "label_02", "0001.txt", dc * 3)
    assert load_kitti_tracks(tmp_path, [0, 1]) == []
    _CACHE.clear()
    with pytest.raises(ValueError, match="empty"):
        build_windows("kitti", "gaussian", split="all", kitti_root=tmp_path, sequences=[0, 1])


def test_file_detector_association(kitti_root: Path, tmp_path: Path) -> None:
    """Detections written from GT (+ small noise, a dropped frame, a false positive) match back."""
    seq = 12
    src = kitti_root / "label_02" / f"{seq:04d}.txt"
    rng = np.random.default_rng(0)
    lines = []
    dropped = False
    for line in src.read_text().splitlines():
        f = line.split()
        if f[2] != "Car":
            continue
        if not dropped:
            dropped = True
            continue  # a missed detection
        x, y, z = (float(v) + rng.normal(0, 0.1) for v in f[13:16])
        score = f"{0.55 + 0.01 * (int(f[0]) % 40):.2f}"  # a score that varies with the frame
        lines.append(" ".join([*f[:1], "-1", *f[2:13], f"{x:.3f}", f"{y:.3f}", f"{z:.3f}", f[16], score]))
    lines.append("3 -1 Car 0 0 0 1 1 5 5 1.5 1.6 3.9 -30 1.6 70 0 0.8")  # false positive
    lines.append("4 -1 Car 0 0 0 1 1 5 5 1.5 1.6 3.9 0 1.6 30 0 0.1")  # below threshold
    det_dir = tmp_path / "dets"
    det_dir.mkdir()
    _write(det_dir, f"{seq:04d}.txt", "\n".join(lines) + "\n")
    tracks = load_kitti_tracks(kitti_root, [seq])
    fd = FileDetector(det_dir, score_threshold=0.5)
    out = fd.detect(tracks, seed=0)
    n_gt = sum(len(t) for t in tracks)
    assert fd.stats.gt_frames == n_gt
    assert fd.stats.matched == n_gt - 1
    assert fd.stats.unmatched_detections == 1
    assert "recall" in fd.stats.summary()
    for t, (meas, det), sc in zip(tracks, out, fd.scores, strict=True):
        np.testing.assert_allclose(meas[det, :3], t.gt[det, :3], atol=0.6)
        # every matched frame has its row's score, a missed frame 0
        np.testing.assert_allclose(sc[det], 0.55 + 0.01 * (t.frames[det] % 40), atol=1e-9)
        assert np.all(sc[~det] == 0.0)
    # the whole path through build_windows
    shutil.copy(det_dir / f"{seq:04d}.txt", det_dir / "copy.txt")
    ds = build_windows(
        "kitti", "file", split="all", sequences=[seq], detections=det_dir, kitti_root=kitti_root
    )
    assert 0.95 < ds.detected.mean() <= 1.0
    frames = ds.first_frame[:, None] + np.arange(ds.window)
    want = np.where(ds.detected, 0.55 + 0.01 * (frames % 40), 0.0)
    np.testing.assert_allclose(ds.score, want, atol=1e-6)  # the windows carry the scores
    bad = tmp_path / "bad"
    bad.mkdir()
    _write(bad, f"{seq:04d}.txt", "0 -1 Car 0 0 0 1 1 5 5 1.5 1.6 3.9 0 1.6 30 0\n")
    with pytest.raises(KittiFormatError, match=r"0012\.txt:1: expected 18 fields"):
        FileDetector(bad).detect(tracks, 0)


def test_one_extra_column_in_a_result_line_is_refused(tmp_path: Path) -> None:
    det = "0 -1 Car -1 -1 -1.5 10 10 50 50 1.5 1.6 3.9 1.0 1.6 20.0 -1.57 0.9"
    p = _write(tmp_path, "0000.txt", det + "\n" + det + " 0.5\n")
    with pytest.raises(KittiFormatError, match=r"0000\.txt:2: expected 18 fields \(result format\), got 19"):
        parse_kitti_file(p, with_score=True)
    p = _write(tmp_path, "0001.txt", det + "\n" + det.rsplit(" ", 1)[0] + "\n")  # a label line: no score
    with pytest.raises(KittiFormatError, match=r"0001\.txt:2: expected 18 fields \(result format\), got 17"):
        parse_kitti_file(p, with_score=True)
    assert len(parse_kitti_file(_write(tmp_path, "0002.txt", det + "\n"), with_score=True)) == 1


def test_depth_behind_the_camera_is_refused_unless_truncated(kitti_root: Path, tmp_path: Path) -> None:
    label = "0 1 Car {t} 0 -1.5 10 10 50 50 1.5 1.6 3.9 1.0 1.6 {z} -1.57"
    p = _write(tmp_path, "l.txt", label.format(t=0, z=20.0) + "\n" + label.format(t=0, z=-0.5) + "\n")
    with pytest.raises(KittiFormatError, match=r"l\.txt:2: depth z = -0\.5 <= 0 with truncated = 0"):
        parse_kitti_file(p, with_score=False)
    p = _write(tmp_path, "z.txt", label.format(t=0, z=0.0) + "\n")
    with pytest.raises(KittiFormatError, match=r"z\.txt:1: depth z = 0 <= 0"):
        parse_kitti_file(p, with_score=False)
    det = "0 -1 Car -1 -1 -1.5 10 10 50 50 1.5 1.6 3.9 1.0 1.6 {z} -1.57 0.9"
    p = _write(tmp_path, "d.txt", det.format(z=12.0) + "\n" + det.format(z=-1.7) + "\n")  # LiDAR-like z
    with pytest.raises(KittiFormatError, match=r"d\.txt:2: depth z = -1\.7 <= 0 with truncated = -1"):
        parse_kitti_file(p, with_score=True)
    # a truncated car passing the camera (KITTI 0009:2628 is one) and DontCare regions still load
    dont_care = "0 -1 DontCare -1 -1 -10 1 1 5 5 -1 -1 -1 -1000 -1000 -1000 -10\n"
    ok = label.format(t=2, z=-0.18) + "\n" + dont_care
    assert len(parse_kitti_file(_write(tmp_path, "ok.txt", ok), with_score=False, types=None)) == 2
    assert len(parse_kitti_file(kitti_root / "label_02" / "0009.txt", with_score=False, types=None)) > 0
