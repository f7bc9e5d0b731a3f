"""KITTI tracking result files as text: read them keeping every byte, rewrite poses, write new ones.

A result file ``NNNN.txt`` holds one detection per line (exactly 18 space-separated fields, as
:mod:`kalpose_env.kitti` parses them)::

    frame track_id type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y score
      0       1     2      3         4      5    6  7  8  9 10 11 12 13 14 15    16       17

A tool that refines detections must hand back the *same* file with only the refined fields changed:
:class:`ResultFile` keeps the file's lines (line endings included) beside the parsed rows of the
requested types and the line each row came from, and :meth:`ResultFile.with_poses` replaces the
characters of x, y, z, rotation_y and alpha of chosen rows, leaving every other character of the
file — the other fields, the separators, other types' lines, blank lines — as it was.
:func:`sequence_files` (the ``NNNN.txt`` files of a directory) is defined in
:mod:`kalpose_env.result_names` and re-exported here.

Observation angle (KITTI object devkit ``readme.txt``; checked on ``label_02`` and on PointRCNN's
files, which agree to their printed precision)::

    alpha = wrap(rotation_y − atan2(x, z))   ∈ [−π, π)

Replaced values are written with :data:`POSE_DECIMALS` decimals (the labels' precision), so a pose
survives a write/read round trip to 5e-7.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

from kalpose_env.atomic import atomic_write_bytes
from kalpose_env.geometry import POSE_DIM, YAW, Z, wrap_angle
from kalpose_env.kitti import CAR, KittiFormatError, KittiObjects, parse_kitti_file

# the file-name listing lives below kitti.py (whose FileDetector uses it); re-exported here
from kalpose_env.result_names import LOOKS_LIKE_RESULT as LOOKS_LIKE_RESULT
from kalpose_env.result_names import SEQUENCE_FILE as SEQUENCE_FILE
from kalpose_env.result_names import sequence_files as sequence_files

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

#: Field positions of a tracking result line.
FRAME_FIELD: Final[int] = 0
TRACK_FIELD: Final[int] = 1
TYPE_FIELD: Final[int] = 2
ALPHA_FIELD: Final[int] = 5
#: Fields of x, y, z, rotation_y, in the pose order of :mod:`kalpose_env.geometry`.
POSE_FIELDS: Final[tuple[int, int, int, int]] = (13, 14, 15, 16)
SCORE_FIELD: Final[int] = 17
#: Decimals of the values this module writes.
POSE_DECIMALS: Final[int] = 6
_SEPARATORS = re.compile(r"(\s+)")
_ENCODING = "utf-8"
_ERRORS = "surrogateescape"  # undecodable bytes survive the round trip
logger = logging.getLogger(__name__)


def observation_angle(pose: npt.ArrayLike) -> FloatArray:
    """KITTI's observation angle ``alpha = wrap(ry − atan2(x, z))`` of poses (..., 4)."""
    p = np.asarray(pose, dtype=np.float64)
    return np.asarray(wrap_angle(p[..., YAW] - np.arctan2(p[..., 0], p[..., Z])), dtype=np.float64)


def _num(v: float) -> str:
    s = f"{v:.{POSE_DECIMALS}f}"
    return "0." + "0" * POSE_DECIMALS if s == "-0." + "0" * POSE_DECIMALS else s


def replace_fields(line: str, values: Mapping[int, str]) -> str:
    """``line`` with the whitespace-separated fields at the given positions replaced by ``values``;
    every other character (separators, other fields, the line ending) is kept.

    Raises:
        ValueError: a position beyond the line's fields.
    """
    parts = _SEPARATORS.split(line)  # fields at the even places, the separators between them
    first = 2 if parts[0] == "" else 0  # a line that starts with whitespace
    n_fields = len(parts[first::2]) - (1 if parts[-1] == "" and len(parts) > first else 0)
    if values and max(values) >= n_fields:
        raise ValueError(f"line has {n_fields} fields, cannot replace field {max(values)}: {line!r}")
    for i, v in values.items():
        parts[first + 2 * i] = v
    return "".join(parts)


@dataclass(frozen=True)
class ResultFile:
    """One result file: its text lines (endings kept) and the parsed rows of ``types``.

    ``objects`` are the rows whose type is in ``types``, in file order; ``line_index[i]`` is the
    line of row ``i``. ``"".join(lines)`` is the file's text exactly.
    """

    path: Path
    lines: tuple[str, ...]
    objects: KittiObjects
    line_index: IntArray

    @property
    def text(self) -> str:
        return "".join(self.lines)

    def with_poses(self, rows: npt.ArrayLike, pose: npt.ArrayLike) -> str:
        """The file's text with x, y, z, rotation_y of ``rows`` (indices into ``objects``) set to
        ``pose`` (len(rows), 4) — rotation_y wrapped to [−π, π) — and their alpha recomputed
        (:func:`observation_angle`); every other character unchanged.

        Raises:
            ValueError: shapes that do not match, a row out of range or a non-finite pose.
        """
        r = np.asarray(rows, dtype=np.int64).reshape(-1)
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (len(r), POSE_DIM):
            raise ValueError(f"pose must have shape ({len(r)}, {POSE_DIM}) for {len(r)} rows, got {p.shape}")
        if len(r) and (r.min() < 0 or r.max() >= len(self.objects)):
            raise ValueError(f"row index out of range 0..{len(self.objects) - 1} in {self.path}")
        if not np.all(np.isfinite(p)):
            raise ValueError(f"non-finite pose for {self.path}")
        p = p.copy()
        p[:, YAW] = wrap_angle(p[:, YAW])
        alpha = observation_angle(p)
        lines = list(self.lines)
        fields = (*POSE_FIELDS, ALPHA_FIELD)
        values = np.column_stack([p, alpha]).tolist()  # Python floats: formatted without numpy scalars
        for li, row_values in zip(self.line_index[r].tolist(), values, strict=True):
            lines[li] = replace_fields(lines[li], dict(zip(fields, map(_num, row_values), strict=True)))
        return "".join(lines)


def read_result_file(path: str | Path, types: Sequence[str] | None = (CAR,)) -> ResultFile:
    """Read a tracking result file keeping its text (see :class:`ResultFile`).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        KittiFormatError: a malformed line (``file:line``), as :func:`~kalpose_env.kitti.parse_kitti_file`.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"detection result file not found: {p}")
    text = p.read_bytes().decode(_ENCODING, errors=_ERRORS)
    objects = parse_kitti_file(p, with_score=True, types=types)
    want = None if types is None else set(types)
    lines = tuple(text.splitlines(keepends=True))
    index = [
        i
        for i, line in enumerate(lines)
        if (parts := line.split()) and (want is None or parts[TYPE_FIELD] in want)
    ]
    if len(index) != len(objects):  # parse_kitti_file reads the same lines; guard the invariant
        raise KittiFormatError(f"{p}: {len(index)} lines of {types} but {len(objects)} rows parsed")
    # KITTI's rotation_y is in [-pi, pi]; detectors overshoot it a little (PointRCNN: up to 3.29),
    # which reads fine as an angle, but beyond 2 pi the column is likely not radians in that range
    outside = np.abs(objects.pose[:, YAW]) > 2.0 * np.pi
    if outside.any():
        first = int(np.flatnonzero(outside)[0])
        logger.warning(
            "%s: %d row(s) with |rotation_y| > 2 pi (first: line %d, %.4g; KITTI's is radians in "
            "[-pi, pi], degrees?): read as angles; smoothed rows are written wrapped, rows left "
            "unchanged keep their value",
            p,
            int(outside.sum()),
            index[first] + 1,
            float(objects.pose[first, YAW]),
        )
    return ResultFile(path=p, lines=lines, objects=objects, line_index=np.asarray(index, dtype=np.int64))


def write_text(path: str | Path, text: str) -> Path:
    """Write a result file's text atomically, byte for byte as :func:`read_result_file` read it."""
    return atomic_write_bytes(path, text.encode(_ENCODING, errors=_ERRORS))


def format_result_lines(obj: KittiObjects) -> str:
    """KITTI tracking result lines of ``obj`` (one per row, ``\\n``-terminated): frame and track id as
    integers, truncated and occluded ``-1`` where negative (unknown, as real detectors write), every
    other number with :data:`POSE_DECIMALS` decimals."""
    lines = []
    n = len(obj)
    names = obj.type_name if len(obj.type_name) == n else np.full(n, CAR)
    for i in range(n):
        trunc = "-1" if obj.truncated[i] < 0 else _num(float(obj.truncated[i]))
        occ = "-1" if obj.occluded[i] < 0 else str(int(obj.occluded[i]))
        nums = [obj.alpha[i], *obj.bbox[i], *obj.dims[i], *obj.pose[i], obj.score[i]]
        fields = [str(int(obj.frame[i])), str(int(obj.track_id[i])), str(names[i]), trunc, occ]
        lines.append(" ".join(fields + [_num(float(v)) for v in nums]) + "\n")
    return "".join(lines)
