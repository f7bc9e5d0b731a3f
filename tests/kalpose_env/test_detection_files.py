"""Result files as text: pose rewrites keep every other byte, alpha follows the KITTI definition,
written lines parse back to the same numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kalpose_env.detection_files import (
    ALPHA_FIELD,
    POSE_FIELDS,
    format_result_lines,
    observation_angle,
    read_result_file,
    replace_fields,
    sequence_files,
    write_text,
)
from kalpose_env.kitti import KittiObjects, parse_kitti_file
from kalpose_env.paths import data_root

DATA = data_root()
POINTRCNN = DATA / "detections" / "pointrcnn"

ODD = (
    "0 -1 Car -1 -1 -1.7867 298.31 165.18 458.23 293.44 1.9605 1.8137 4.7549 "
    "-4.5720 1.8435 13.5308 -2.1125 8.2981\r\n"
    "\n"
    "0  3\tPedestrian -1 -1 0.5 1 2 3 4 1.7 0.6 0.8 1.0 1.6 9.0 0.1 0.9\n"
    "1 7 Car 0 1 0.25 10.5 20.25 30.125 40.0 1.5 1.6 3.9 2.0 1.7 20.0 0.3 0.75   \n"
    "2 7 Car 0 1 0.25 10.5 20.25 30.125 40.0 1.5 1.6 3.9 2.5 1.7 21.0 3.1 0.5"
)


def _fields(line: str) -> list[str]:
    return line.split()


def test_replace_fields_keeps_every_other_character() -> None:
    line = "a  bb\tccc   d \r\n"
    assert replace_fields(line, {1: "X", 3: "YY"}) == "a  X\tccc   YY \r\n"
    assert replace_fields(line, {}) == line
    with pytest.raises(ValueError, match="cannot replace field 4"):
        replace_fields(line, {4: "z"})


def test_with_poses_changes_only_pose_and_alpha(tmp_path: Path) -> None:
    src = tmp_path / "0003.txt"
    src.write_bytes(ODD.encode())
    rf = read_result_file(src)
    assert rf.text == ODD and len(rf.objects) == 3  # the pedestrian is kept as text only
    assert list(rf.line_index) == [0, 3, 4]
    new = np.array([[1.0, 2.0, 30.0, 4.0], [-3.0, 1.5, 12.0, -0.5]])
    text = rf.with_poses([0, 2], new)
    out = text.splitlines(keepends=True)
    orig = ODD.splitlines(keepends=True)
    assert out[1:4] == orig[1:4]  # blank, pedestrian and the untouched car line: byte for byte
    for k, li in enumerate((0, 4)):
        a, b = _fields(orig[li]), _fields(out[li])
        changed = {*POSE_FIELDS, ALPHA_FIELD}
        assert [x for i, x in enumerate(a) if i not in changed] == [
            x for i, x in enumerate(b) if i not in changed
        ]
        pose = [float(b[i]) for i in POSE_FIELDS]
        want = new[k].copy()
        want[3] = (want[3] + np.pi) % (2 * np.pi) - np.pi  # 4.0 rad wraps to 4 − 2π
        np.testing.assert_allclose(pose, want, atol=5e-7)
        np.testing.assert_allclose(float(b[ALPHA_FIELD]), observation_angle(want), atol=5e-7)
    assert out[0].endswith("\r\n") and out[4].endswith(" 0.5")  # separators and tail kept
    # the separators between fields are the original ones
    assert out[0].count(" ") == orig[0].count(" ")
    write_text(tmp_path / "out" / "0003.txt", text)
    assert (tmp_path / "out" / "0003.txt").read_bytes() == text.encode()


def test_with_poses_rejects_bad_input(tmp_path: Path) -> None:
    src = tmp_path / "0000.txt"
    src.write_text(ODD)
    rf = read_result_file(src)
    with pytest.raises(ValueError, match="shape"):
        rf.with_poses([0], np.zeros((2, 4)))
    with pytest.raises(ValueError, match="out of range"):
        rf.with_poses([5], np.zeros((1, 4)))
    with pytest.raises(ValueError, match="non-finite"):
        rf.with_poses([0], np.full((1, 4), np.nan))
    with pytest.raises(FileNotFoundError, match="not found"):
        read_result_file(tmp_path / "nope.txt")


def test_observation_angle_matches_pointrcnn_files() -> None:
    obj = parse_kitti_file(POINTRCNN / "0005.txt", with_score=True)
    d = observation_angle(obj.pose) - obj.alpha
    d = (d + np.pi) % (2 * np.pi) - np.pi
    assert len(obj) > 1000 and np.abs(d).max() < 1.5e-4  # the files print 4 decimals
    # closed form: a car straight ahead (x = 0) has alpha = ry; at 45° right, ry − π/4
    np.testing.assert_allclose(observation_angle(np.array([[0.0, 1.0, 10.0, 0.3]])), [0.3])
    np.testing.assert_allclose(observation_angle(np.array([[5.0, 1.0, 5.0, 0.0]])), [-np.pi / 4])


def test_formatted_lines_parse_back(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    n = 7
    obj = KittiObjects(
        frame=np.arange(n, dtype=np.int64),
        track_id=np.array([-1, 0, 1, -1, 2, 3, -1], dtype=np.int64),
        truncated=np.full(n, -1.0),
        occluded=np.full(n, -1, dtype=np.int64),
        dims=rng.uniform(1, 4, (n, 3)),
        pose=rng.uniform(-3, 3, (n, 4)) + np.array([0.0, 0.0, 4.0, 0.0]),  # in front of the camera
        score=rng.random(n),
        type_name=np.full(n, "Car"),
        alpha=rng.uniform(-3, 3, n),
        bbox=rng.uniform(0, 300, (n, 4)),
    )
    path = write_text(tmp_path / "0001.txt", format_result_lines(obj))
    back = parse_kitti_file(path, with_score=True)
    for name in ("frame", "track_id"):
        np.testing.assert_array_equal(getattr(back, name), getattr(obj, name))
    for name in ("dims", "pose", "score", "alpha", "bbox"):
        np.testing.assert_allclose(getattr(back, name), getattr(obj, name), atol=5e-7)
    assert all(line.split()[3:5] == ["-1", "-1"] for line in path.read_text().splitlines())
    assert sequence_files(tmp_path) == {1: path}
    (tmp_path / "README.txt").write_text("not a sequence")
    assert sequence_files(tmp_path) == {1: path}
    with pytest.raises(FileNotFoundError, match="not found"):
        sequence_files(tmp_path / "missing")
