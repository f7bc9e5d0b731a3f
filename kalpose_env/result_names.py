"""The per-sequence result files of a detections directory, by name: ``NNNN.txt``.

Low in the package (it imports nothing of it), so that both :mod:`kalpose_env.kitti` (whose
:class:`~kalpose_env.kitti.FileDetector` checks its directory) and
:mod:`kalpose_env.detection_files` (which re-exports :func:`sequence_files`) can use it.
"""

from __future__ import annotations

import errno
import logging
import os
import re
from pathlib import Path
from typing import Final

logger = logging.getLogger(__name__)

#: File names of per-sequence result files.
SEQUENCE_FILE: Final[re.Pattern[str]] = re.compile(r"\d{4}\.txt")
#: A name that looks like a result file but is not ``NNNN.txt`` (``6.txt``, ``00006.txt``, ``0006.TXT``).
LOOKS_LIKE_RESULT: Final[re.Pattern[str]] = re.compile(r"\d+\.txt", re.IGNORECASE)


def sequence_files(directory: str | Path, strict: bool = True) -> dict[int, Path]:
    """The per-sequence result files ``NNNN.txt`` of a directory, by sequence number.

    Nothing is skipped without a word: a file that looks like a result file but is not named
    ``NNNN.txt`` (``6.txt``, ``00006.txt``, ``0006.TXT``), a broken symbolic link and a symlink loop
    are errors naming them (``strict=False``: one warning each, and they are left out). Other
    names (``README.md``, ``notes.txt``) are not result files and are ignored.

    Raises:
        FileNotFoundError: the directory does not exist; a broken link or a symlink loop.
        ValueError: a misnamed result file.
    """
    d = Path(directory)
    if not d.is_dir():
        raise FileNotFoundError(f"detections directory not found: {d}")
    out: dict[int, Path] = {}
    problems: list[tuple[type[Exception], str]] = []
    for f in sorted(d.iterdir()):
        if f.is_symlink():
            try:
                f.stat()
            except OSError as exc:  # ELOOP: a loop; ENOENT: the target is gone
                what = "a symlink loop" if exc.errno == errno.ELOOP else "a broken link"
                problems.append((FileNotFoundError, f"{f} is {what} (to {os.readlink(f)})"))
                continue
        if SEQUENCE_FILE.fullmatch(f.name):
            if f.is_file():
                out[int(f.stem)] = f
            else:
                problems.append((ValueError, f"{f} is not a file"))
        elif LOOKS_LIKE_RESULT.fullmatch(f.name):
            problems.append(
                (ValueError, f"{f} looks like a result file but is not named NNNN.txt (four digits)")
            )
    if problems and strict:
        kind = problems[0][0]
        lines = "; ".join(text for _, text in problems)
        raise kind(f"detections directory {d}: {lines}; rename, remove or fix these")
    for _, text in problems:
        logger.warning("%s: left out", text)
    return out
