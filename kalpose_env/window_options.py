"""The keyword options of :func:`kalpose_env.windows.build_windows` and their checks, before any
work: the names it understands (:data:`BUILD_OPTIONS`), their types and ranges, the options refused
where they would have no effect on the chosen source and detector, and the ``detector_kwargs`` /
``score_model`` / ``sequences`` values. Every caller of the builder (env, trainer, evaluation) gets
the same checks through it.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Sequence
from typing import Any, Final

import numpy as np

from kalpose_env.checks import check_float, check_int, check_kwargs, check_path
from kalpose_env.detectors import GaussianDetector
from kalpose_env.scenarios import N_SEQUENCES

SOURCES: Final[tuple[str, ...]] = ("synthetic", "linear-gaussian", "kitti")
DETECTORS: Final[tuple[str, ...]] = ("gaussian", "mono", "file")
#: The keyword options :func:`build_windows` understands (anything else is a TypeError: a typo such
#: as ``spilt=`` or ``sequnces=`` must not silently give the default windows).
BUILD_OPTIONS: Final[tuple[str, ...]] = (
    "kitti_root",
    "sequences",
    "detections",
    "score_threshold",
    "detector_kwargs",
    "n_tracks",
    "track_length",
    "detector_seed",
    "score_model",
)


def check_options(options: dict[str, Any], caller: str = "build_windows()") -> None:
    """Raise TypeError naming the first keyword of ``options`` that is not in :data:`BUILD_OPTIONS`."""
    for name in options:
        if name not in BUILD_OPTIONS:
            raise TypeError(
                f"{caller} got an unexpected keyword argument {name!r}; "
                f"valid windows options: {', '.join(BUILD_OPTIONS)}"
            )


def check_build_options(options: dict[str, Any]) -> None:
    """The types and ranges of :data:`BUILD_OPTIONS` (:mod:`kalpose_env.checks`); None is "not given".

    Raises:
        TypeError: a wrong type, naming the option (``n_tracks=2.5``, ``detections=3``).
        ValueError: a value out of range or non-finite (``score_threshold=nan``, ``n_tracks=0``).
    """
    for name in ("kitti_root", "detections"):
        if options.get(name) is not None:
            check_path(name, options[name])
    for name in ("n_tracks", "track_length"):
        if options.get(name) is not None:
            check_int(name, options[name], low=1)
    if options.get("detector_seed") is not None:
        check_int("detector_seed", options["detector_seed"], low=0)
    if options.get("score_threshold") is not None:
        check_float("score_threshold", options["score_threshold"])
    for name in ("detector_kwargs", "score_model"):
        if options.get(name) is not None and not isinstance(options[name], dict):
            raise TypeError(f"{name} must be a dict of keyword arguments, got {type(options[name]).__name__}")


def _given(options: dict[str, Any], name: str) -> bool:
    return options.get(name) is not None


#: The most frames a linear-gaussian split may draw (n_tracks × track_length): 2000 tracks of 10,000.
MAX_LINEAR_GAUSSIAN_FRAMES = 20_000_000


def refuse_without_effect(
    source: str, detector: str, window: int, options: dict[str, Any], stride: int = 1
) -> None:
    """Refuse (``ValueError`` naming it) a build option that would do nothing with this source and
    detector, as ``KalPoseEnv(dataset=...)`` refuses its build arguments: ``kitti_root`` without
    the kitti source, ``detections`` / ``score_threshold`` without the file detector, ``n_tracks``
    / ``track_length`` without the linear-gaussian source, ``score_model`` without the mono
    detector, ``stride`` on linear-gaussian tracks that are one window long; also a
    ``track_length`` shorter than ``window`` (no window could be cut), a linear-gaussian split of
    more than :data:`MAX_LINEAR_GAUSSIAN_FRAMES` frames, and the file detector without the kitti
    source or without ``detections``. None is "not given"."""

    def no_effect(name: str, on: str, only: str) -> ValueError:
        return ValueError(f"{name} has no effect on {on} ({only}); drop it")

    if _given(options, "kitti_root") and source != "kitti":
        raise no_effect("kitti_root", f"the {source} source", "only source 'kitti' reads KITTI")
    for name in ("detections", "score_threshold"):
        if _given(options, name) and detector != "file":
            raise no_effect(name, f"the {detector} detector", "only detector 'file' reads result files")
    for name in ("n_tracks", "track_length"):
        if _given(options, name) and source != "linear-gaussian":
            raise no_effect(name, f"the {source} source", "only source 'linear-gaussian' draws its tracks")
    if _given(options, "score_model") and detector != "mono":
        raise no_effect(
            "score_model", f"the {detector} detector", "it applies to the simulated mono detector only"
        )
    if source == "linear-gaussian":
        length = int(options["track_length"]) if _given(options, "track_length") else window
        n_tracks = int(options["n_tracks"]) if _given(options, "n_tracks") else 2000
        if stride != 1 and length == window:
            raise ValueError(
                f"stride has no effect on the linear-gaussian source with track_length = window ({window}): "
                "each track is one window; drop it, or give a longer track_length"
            )
        if n_tracks * length > MAX_LINEAR_GAUSSIAN_FRAMES:
            raise ValueError(
                f"the linear-gaussian source would draw n_tracks × track_length = {n_tracks} × {length} = "
                f"{n_tracks * length:,} frames per split (more than {MAX_LINEAR_GAUSSIAN_FRAMES:,}, several "
                "GB): give fewer n_tracks or a shorter window / track_length"
            )
    if _given(options, "track_length") and options["track_length"] < window:
        raise ValueError(
            f"track_length must be >= window ({window}), got {options['track_length']}: "
            "no window could be cut from the tracks"
        )
    if detector == "file":
        if source != "kitti":
            raise ValueError("detector 'file' reads KITTI tracking result files: use source 'kitti'")
        if not _given(options, "detections"):
            raise ValueError("detector 'file' needs a detections directory (detections=DIR)")


def detector_defaults(detector: str) -> dict[str, Any]:
    """The keywords ``detector_kwargs`` may set for ``detector``, with their defaults: the fields of
    :class:`~kalpose_env.detectors.GaussianDetector` / :class:`~kalpose_env.detectors.MonoDetector`
    (not ``name``), the arguments of :class:`~kalpose_env.kitti.FileDetector` besides ``directory``
    and ``score_threshold`` (build options of their own)."""
    if detector == "file":
        from kalpose_env.kitti import FileDetector

        params = inspect.signature(FileDetector).parameters
        return {k: p.default for k, p in params.items() if k not in ("directory", "score_threshold")}
    from kalpose_env.detectors import MonoDetector

    cls = GaussianDetector if detector == "gaussian" else MonoDetector
    return {f.name: f.default for f in dataclasses.fields(cls) if f.init and f.name != "name"}


def checked_detector_kwargs(detector: str, value: Any) -> dict[str, Any]:
    """``detector_kwargs`` checked against ``detector``'s keywords (:func:`detector_defaults`,
    :func:`~kalpose_env.checks.check_kwargs`) and, for the simulated detectors, by making the
    detector (its own range checks), all before any work; a ``ValueError`` / ``TypeError`` names
    ``detector_kwargs``."""
    kwargs = check_kwargs("detector_kwargs", value, detector_defaults(detector), f"the {detector} detector")
    if detector == "gaussian" and "std" in kwargs and min(kwargs["std"]) < 0:
        raise ValueError(f"detector_kwargs['std'] must be 4 non-negative values, got {kwargs['std']}")
    if detector == "mono":
        from kalpose_env.detectors import MonoDetector

        try:
            MonoDetector(**kwargs)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"detector_kwargs: {exc}") from None
    if detector == "file" and "min_recall" in kwargs and not 0.0 <= kwargs["min_recall"] <= 1.0:
        raise ValueError(f"detector_kwargs['min_recall'] must be in [0, 1], got {kwargs['min_recall']}")
    return kwargs


def checked_score_model(value: Any) -> dict[str, Any]:
    """``score_model`` checked against the fields of
    :class:`~kalpose_env.simulated_detections.MonoFileModel` (each finite, of its field's kind) and
    by making the model (its own range checks), before any work; errors name ``score_model``."""
    from kalpose_env.simulated_detections import MonoFileModel

    defaults = {f.name: f.default for f in dataclasses.fields(MonoFileModel) if f.init}
    kwargs = check_kwargs("score_model", value, defaults, "the mono detector's score model")
    try:
        MonoFileModel(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"score_model: {exc}") from None
    return kwargs


def check_sequences(source: str, sequences: Any) -> list[int] | None:
    """The ``sequences`` option as a list of distinct non-negative integers (None: not given).

    The synthetic source has :data:`N_SEQUENCES` scenes (0 … 20, mirroring KITTI's tracking
    training sequences), so an index outside that range is refused rather than invented; KITTI
    indices are checked against the label files when they are read; the linear-gaussian source
    has no sequences.
    """
    if sequences is None:
        return None
    if source == "linear-gaussian":
        raise ValueError("the linear-gaussian source has no sequences; drop the sequences option")
    if (
        isinstance(sequences, str | bytes)
        or not isinstance(sequences, Sequence | np.ndarray)
        or (isinstance(sequences, np.ndarray) and sequences.ndim != 1)
    ):
        shown = f"{sequences!r}"[:80]
        raise TypeError(
            f"sequences must be a list of sequence indices, got {shown} ({type(sequences).__name__})"
        )
    out: list[int] = []
    for s in sequences:
        if isinstance(s, bool | np.bool_) or not isinstance(s, int | np.integer):
            raise TypeError(f"sequences: indices must be integers, got {s!r} ({type(s).__name__})")
        if s < 0 or (source == "synthetic" and s >= N_SEQUENCES):
            valid = f"0 … {N_SEQUENCES - 1}" if source == "synthetic" else "non-negative"
            raise ValueError(
                f"sequences: no sequence {int(s)} in the {source} source (valid indices: {valid})"
            )
        if int(s) in out:
            raise ValueError(f"sequences: sequence {int(s)} is listed twice (its windows would count twice)")
        out.append(int(s))
    if not out:
        raise ValueError("sequences is empty: give at least one sequence index, or none to use the split")
    return out
