"""The data resolver (kalpose_env/paths.py): the repository carries its data, environment variables
point elsewhere, a missing folder is a clear error, and nothing reads outside the repository."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from kalpose_env import paths
from kalpose_env.scenarios import SCENARIOS
from kalpose_env.windows import build_windows

ROOT = Path(__file__).resolve().parents[2]


def test_the_repository_carries_its_data(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(paths.DATA_ENV, raising=False)
    monkeypatch.delenv(paths.KITTI_ROOT_ENV, raising=False)
    root = paths.data_root()
    assert root == ROOT / "data"
    assert len(list((root / "kitti_tracking" / "label_02").glob("*.txt"))) == 21
    assert len(list((root / "kitti_tracking" / "ego_poses").glob("*.txt"))) == 21
    for det in ("pointrcnn", "lifted2d_rrc"):
        assert len(list((root / "detections" / det).glob("*.txt"))) == 13
    assert (root / "ap_reference" / "reference.json").is_file()
    for readme in ("README.md", "kitti_tracking/README.md", "detections/README.md", "ap_reference/README.md"):
        assert "CC BY-NC-SA 3.0" in (root / readme).read_text(), readme
    assert paths.kitti_root() == root / "kitti_tracking"
    assert SCENARIOS["kitti-pointrcnn"].default_detections() == root / "detections" / "pointrcnn"


def test_environment_variables_point_elsewhere(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    copy = tmp_path / "mydata"
    shutil.copytree(ROOT / "data" / "kitti_tracking", copy / "kitti_tracking")
    # A user's own copy, as a pip-installed (non-editable) user without the repository would have it.
    monkeypatch.setattr(paths, "REPO_DATA", tmp_path / "not-installed")
    monkeypatch.delenv(paths.KITTI_ROOT_ENV, raising=False)
    monkeypatch.setenv(paths.DATA_ENV, str(copy))
    assert paths.kitti_root() == copy / "kitti_tracking"
    ds = build_windows(source="kitti", detector="mono", split="subval", sequences=[4], seed=0)
    assert len(ds) > 0
    monkeypatch.setenv(paths.KITTI_ROOT_ENV, str(tmp_path / "kitti"))
    assert paths.kitti_root() == tmp_path / "kitti"
    assert paths.kitti_root("explicit") == Path("explicit")


def test_missing_data_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(paths, "REPO_DATA", tmp_path / "not-installed")
    monkeypatch.delenv(paths.DATA_ENV, raising=False)
    with pytest.raises(FileNotFoundError, match="KALPOSE_DATA"):
        paths.data_root()
    monkeypatch.setenv(paths.DATA_ENV, str(tmp_path / "nope"))
    with pytest.raises(FileNotFoundError, match=r"KALPOSE_DATA=.*nope.*not a folder"):
        paths.data_root()


#: The old data location beside the checkout, spelled apart so that this file does not name it.
OLD_DIR = "sha" + "red"
OLD_NAMES = ("../" + OLD_DIR, OLD_DIR + "/data", f'"{OLD_DIR}"')


def test_nothing_reads_outside_the_repository() -> None:
    """No code, test, benchmark or build file names the old data location beside the checkout."""
    offenders = []
    for folder in ("kalpose_env", "agents", "train", "tests", "benchmarks", ".ci"):
        for f in (ROOT / folder).rglob("*"):
            if f.is_file() and f.suffix in {".py", ".toml", ".cfg", ""}:
                text = f.read_text(errors="ignore")
                if any(name in text for name in OLD_NAMES):
                    offenders.append(str(f.relative_to(ROOT)))
    for f in ("Makefile", "pyproject.toml"):
        if OLD_DIR in (ROOT / f).read_text():
            offenders.append(f)
    assert not offenders, f"files that name the old data location ../{OLD_DIR}: {offenders}"
