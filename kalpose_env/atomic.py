"""Atomic file writes: a crash mid-write never leaves a half-written result or checkpoint.

The data is written to a temporary file in the same directory, flushed and fsynced, then moved
over the target with :func:`os.replace` (atomic on POSIX and Windows). A folder of outputs is
written the same way (:func:`staged_folder`): into a temporary folder beside it, renamed into place
only when every file succeeded.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; parent directories are created."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file normal permissions
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_csv(
    path: str | os.PathLike[str], fields: Sequence[str], rows: Iterable[Mapping[str, Any]]
) -> Path:
    """Write ``rows`` as CSV with header ``fields`` (a key a row lacks is written empty), atomically."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(fields), lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: row.get(k, "") for k in fields})
    return atomic_write_text(path, buf.getvalue())


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically (NaN written as null)."""
    return atomic_write_text(path, json.dumps(_clean(obj), indent=2, sort_keys=False) + "\n")


def _clean(obj: Any) -> Any:
    if isinstance(obj, float) and obj != obj:
        return None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


def folder_entries(path: str | os.PathLike[str]) -> list[str]:
    """The names in folder ``path`` (sorted; [] when it does not exist)."""
    p = Path(path)
    return sorted(e.name for e in p.iterdir()) if p.is_dir() else []


def check_output_folder(path: str | os.PathLike[str], overwrite: bool, option: str = "--out") -> None:
    """Refuse a non-empty output folder unless ``overwrite`` (which will replace it whole).

    Raises:
        FileExistsError: ``path`` holds files and ``overwrite`` is False (naming a few of them).
        NotADirectoryError: ``path`` is a file.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise NotADirectoryError(f"{option} {p} is a file, not a folder")
    names = folder_entries(p)
    if names and not overwrite:
        shown = ", ".join(names[:3]) + (", …" if len(names) > 3 else "")
        raise FileExistsError(
            f"{option} {p} is not empty ({len(names)} entries: {shown}); files of an earlier run would "
            "be mixed with the new ones: pass --overwrite to replace the folder whole, or give a new one"
        )


@contextmanager
def staged_folder(path: str | os.PathLike[str], overwrite: bool = False) -> Iterator[Path]:
    """All-or-nothing output folder: yields a fresh temporary folder beside ``path``; when the block
    ends without an exception, ``path`` (its old content removed when ``overwrite``) is replaced by
    it with one :func:`os.rename`; on an exception the temporary folder is deleted and ``path`` is
    left as it was. So a run that fails on its 16th file of 21 leaves no file, and files of an
    earlier run never mix with the new ones.

    Raises:
        FileExistsError: ``path`` is not empty and ``overwrite`` is False (before the block runs).
    """
    target = Path(path)
    check_output_folder(target, overwrite)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
        os.rename(target, old / "content")
    try:
        os.rename(tmp, target)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(target, 0o777 & ~umask)  # mkdtemp creates 0700: give the folder normal permissions
    except BaseException:
        if old is not None and not target.exists():
            os.rename(old / "content", target)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
