"""``kalpose smooth`` and ``kalpose detect`` write all or nothing (issue #29 item 4), and a
detections folder never loses a file without a word.

Before: a smooth that failed on file 16 of 21 left 15 files in ``--out`` (and ``kalpose ap`` scored
them); files of an earlier run in ``--out`` were kept and scored with the new ones; ``00006.txt``
or ``6.txt`` were skipped silently. Now the files go into a temporary folder beside ``--out``,
renamed into place only when every file succeeded; a non-empty ``--out`` is refused unless
``--overwrite`` (which replaces it whole); misnamed result files, broken links and symlink loops
are errors naming them."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from agents import make_agent
from kalpose_env.atomic import staged_folder
from kalpose_env.detection_files import sequence_files
from kalpose_env.kitti import FileDetector, KittiFormatError
from kalpose_env.paths import data_path
from train.cli import main
from train.smooth import smooth_directory

POINTRCNN = data_path("detections", "pointrcnn")
SMALL = ("0003.txt", "0006.txt", "0017.txt")


def _detections(tmp_path: Path, names: tuple[str, ...] = SMALL) -> Path:
    det = tmp_path / "det"
    det.mkdir()
    for n in names:
        shutil.copy(POINTRCNN / n, det / n)
    return det


def _left_over(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if ".partial-" in p.name or ".old-" in p.name)


def test_a_failing_file_leaves_no_output(tmp_path: Path) -> None:
    det = _detections(tmp_path)
    # sequence 0010 sorts between 0006 and 0017: two files are smoothed before it fails
    (det / "0010.txt").write_text((POINTRCNN / "0010.txt").read_text() + "0 -1 Car 0 0 0 1 2 3 4 5\n")
    out = tmp_path / "out"
    with pytest.raises(KittiFormatError, match=r"0010\.txt:\d+"):
        smooth_directory(make_agent("rts-cv", frame="camera"), det, out)
    assert not out.exists() and _left_over(tmp_path) == []
    # an existing folder (with --overwrite) is left exactly as it was when the run fails
    out.mkdir()
    (out / "0099.txt").write_text("old\n")
    with pytest.raises(KittiFormatError):
        smooth_directory(make_agent("raw"), det, out, overwrite=True)
    assert [p.name for p in out.iterdir()] == ["0099.txt"] and _left_over(tmp_path) == []


def test_non_empty_out_refused_and_overwrite_replaces_it_whole(tmp_path: Path) -> None:
    det = _detections(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "0099.txt").write_text("a file of an earlier run\n")
    with pytest.raises(FileExistsError, match=r"out .* is not empty \(1 entries: 0099\.txt\).*--overwrite"):
        smooth_directory(make_agent("raw"), det, out)
    stats = smooth_directory(make_agent("raw"), det, out, overwrite=True)
    assert stats.files == 3 and sorted(p.name for p in out.iterdir()) == list(SMALL)
    assert _left_over(tmp_path) == []
    # an empty folder is fine without --overwrite
    (tmp_path / "empty").mkdir()
    smooth_directory(make_agent("raw"), det, tmp_path / "empty")
    assert sorted(p.name for p in (tmp_path / "empty").iterdir()) == list(SMALL)


def test_cli_refuses_a_non_empty_out_before_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    det = _detections(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("x\n")
    args = ["--detections", str(det), "--agent", "raw", "--out", str(out)]
    assert main(["smooth", *args]) == 2
    err = capsys.readouterr().err
    assert "is not empty" in err and "stale.txt" in err and "--overwrite" in err
    assert main(["smooth", *args, "--overwrite"]) == 0
    assert sorted(p.name for p in out.iterdir()) == list(SMALL)
    capsys.readouterr()
    # kalpose detect: the same rule
    assert main(["detect", "--out", str(out), "--sequences", "4"]) == 2
    assert "is not empty" in capsys.readouterr().err
    assert main(["detect", "--out", str(out), "--sequences", "4", "--overwrite"]) == 0
    assert [p.name for p in out.iterdir()] == ["0004.txt"] and _left_over(tmp_path) == []


def test_staged_folder_keeps_the_old_folder_on_failure(tmp_path: Path) -> None:
    out = tmp_path / "o"
    with pytest.raises(RuntimeError), staged_folder(out) as stage:
        (stage / "a.txt").write_text("half\n")
        raise RuntimeError("file 16 of 21 failed")
    assert not out.exists() and _left_over(tmp_path) == []
    with staged_folder(out) as stage:
        (stage / "a.txt").write_text("whole\n")
    assert (out / "a.txt").read_text() == "whole\n"
    (tmp_path / "f").write_text("")
    with pytest.raises(NotADirectoryError, match="is a file"), staged_folder(tmp_path / "f"):
        pass


@pytest.mark.parametrize(
    ("name", "kind", "message"),
    [
        ("6.txt", ValueError, r"6\.txt looks like a result file but is not named NNNN\.txt"),
        ("00006.txt", ValueError, r"00006\.txt looks like a result file"),
        ("0006.TXT", ValueError, r"0006\.TXT looks like a result file"),
        ("broken", FileNotFoundError, r"0008\.txt is a broken link"),
        ("loop", FileNotFoundError, r"0009\.txt is a symlink loop"),
    ],
)
def test_odd_names_and_links_are_errors_naming_them(
    tmp_path: Path, name: str, kind: type[Exception], message: str, caplog: pytest.LogCaptureFixture
) -> None:
    det = _detections(tmp_path, ("0003.txt",))
    (det / "README.md").write_text("not a result file: ignored\n")
    (det / "notes.txt").write_text("ignored too\n")
    if name == "broken":
        (det / "0008.txt").symlink_to(tmp_path / "gone.txt")
    elif name == "loop":
        (det / "0009.txt").symlink_to(det / "0009b.txt")
        (det / "0009b.txt").symlink_to(det / "0009.txt")
    else:
        shutil.copy(POINTRCNN / "0006.txt", det / name)
    with pytest.raises(kind, match=message):
        sequence_files(det)
    with pytest.raises(kind, match=message):  # smooth, before any work
        smooth_directory(make_agent("raw"), det, tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(kind, match=message):  # training / scoring read the folder the same way
        FileDetector(det)
    with caplog.at_level("WARNING"):
        assert list(sequence_files(det, strict=False)) == [3]
    assert "left out" in caplog.text
