"""The windows dataset: the single source of truth for the env, the trainer and the evaluation.

``build_windows(source, detector, window, stride, split, seed)`` produces a :class:`WindowsDataset`
of N windows of T frames cut (stride ``stride``, the paper uses 1) from ground-truth tracks, with
measurements from a detector model. A window never spans a frame without ground truth, because
tracks are split at gaps before cutting. The same arguments always give the same arrays.

Arrays (N windows, T frames):

=============== ============ =========================================================
``gt``          (N, T, 4)    ground-truth pose [x, y, z, yaw] (float64)
``meas``        (N, T, 4)    detected pose; 0 where the detector missed the car
``detected``    (N, T)       detector saw the car (bool)
``depth``       (N, T)       ground-truth depth z, metres
``occlusion``   (N, T)       KITTI occlusion level 0 visible … 3 fully occluded / unknown
``truncation``  (N, T)       truncated fraction 0..1
``dims``        (N, T, 3)    box [h, w, l], metres
``score``       (N, T)       the detector's confidence of the detection, 0 where missed: the
                             simulated mono detector's score (the one its result files have,
                             :func:`kalpose_env.simulated_detections.track_scores`), a result
                             file's score column, 1 for a detector without one (``gaussian``)
``T_world_cam`` (N, T, 4, 4) camera pose in the sequence's world frame (float64; identity
                             for a source without ego motion; :mod:`kalpose_env.ego`)
``sequence``    (N,)         sequence index;  ``track`` (N,) track id;  ``first_frame`` (N,)
=============== ============ =========================================================

The named scenarios and their splits live in :mod:`kalpose_env.scenarios`;
:func:`scenario_windows` builds a scenario's windows from them.

The keyword options and their checks are :mod:`kalpose_env.window_options`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from kalpose_env.checks import (
    check_instance,
    check_int,
    check_name,
    check_optional_name,
    check_path,
)
from kalpose_env.detectors import Detector, GaussianDetector
from kalpose_env.ego import identity_poses
from kalpose_env.geometry import Z
from kalpose_env.linear_gaussian import LinearGaussianModel, linear_gaussian_tracks
from kalpose_env.paths import kitti_root
from kalpose_env.scenarios import (
    SCENARIOS,
    SPLITS,
    TEST_SPLIT,
    check_choice,
    locked_test_build,
    scenario_detections,
    split_sequences,
)
from kalpose_env.tracks import Track
from kalpose_env.window_options import (
    DETECTORS,
    SOURCES,
    check_build_options,
    check_options,
    check_sequences,
    checked_detector_kwargs,
    checked_score_model,
    refuse_without_effect,
)

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class WindowsConfig:
    """Everything that determines a windows dataset (hashable: used as a cache key)."""

    source: str = "synthetic"
    detector: str = "mono"
    window: int = 20
    stride: int = 1
    split: str = "all"
    seed: int = 0
    options: tuple[tuple[str, Any], ...] = ()


@dataclass(frozen=True, eq=False)
class WindowsDataset:
    """N windows of T frames; see the module docstring for the arrays."""

    gt: FloatArray
    meas: FloatArray
    detected: npt.NDArray[np.bool_]
    depth: FloatArray
    occlusion: npt.NDArray[np.int8]
    truncation: npt.NDArray[np.float32]
    dims: npt.NDArray[np.float32]
    sequence: npt.NDArray[np.int64]
    track: npt.NDArray[np.int64]
    first_frame: npt.NDArray[np.int64]
    config: WindowsConfig = field(default_factory=WindowsConfig)
    model: LinearGaussianModel | None = None
    reversed_time: bool = False
    #: Free-form notes from the build, e.g. ``{"association": "..."}`` for the file detector.
    notes: dict[str, str] = field(default_factory=dict)
    #: (N, T, 4, 4) camera poses in the world frame; not given: the identity (no ego motion).
    T_world_cam: FloatArray = field(default_factory=lambda: identity_poses(0, 0))
    #: (N, T) detection confidence, 0 where missed; not given: 1 on every detected frame.
    score: npt.NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 0), dtype=np.float32))

    def __post_init__(self) -> None:
        n, t = self.gt.shape[:2]
        score = np.asarray(self.score, dtype=np.float32)
        if score.shape == (0, 0):
            score = np.asarray(self.detected, dtype=np.float32)
        if score.shape != (n, t):
            raise ValueError(f"score must have shape ({n}, {t}), got {score.shape}")
        object.__setattr__(self, "score", score)
        poses = np.asarray(self.T_world_cam, dtype=np.float64)
        if poses.shape == (0, 0, 4, 4):
            poses = identity_poses(n, t)
        if poses.shape != (n, t, 4, 4):
            raise ValueError(f"T_world_cam must have shape ({n}, {t}, 4, 4), got {poses.shape}")
        object.__setattr__(self, "T_world_cam", poses)

    @property
    def source(self) -> str:
        return self.config.source

    @property
    def n_windows(self) -> int:
        return int(self.gt.shape[0])

    @property
    def window(self) -> int:
        return int(self.gt.shape[1])

    def __len__(self) -> int:
        return self.n_windows

    def ids(self, i: int) -> dict[str, Any]:
        """The identifiers of window ``i``: source, sequence, track and first frame."""
        return {
            "source": self.source,
            "sequence": int(self.sequence[i]),
            "track": int(self.track[i]),
            "first_frame": int(self.first_frame[i]),
        }

    def subset(self, index: npt.ArrayLike) -> WindowsDataset:
        """The windows selected by ``index`` (an int array or a boolean mask)."""
        idx = np.asarray(index)
        return replace(
            self,
            **{name: getattr(self, name)[idx] for name in _PER_WINDOW},
        )

    def spread(self, n: int | None) -> WindowsDataset:
        """``n`` windows evenly spread over the dataset, deterministic (all if ``n`` is None or
        not smaller than the number of windows)."""
        if n is None or n >= self.n_windows:
            return self
        if n <= 0:
            raise ValueError(f"the number of windows must be positive, got {n}")
        return self.subset(np.unique(np.linspace(0, self.n_windows - 1, n).round().astype(np.int64)))

    def reversed(self) -> WindowsDataset:
        """Time-reversed windows (the paper's backward input S^b): frame k ↔ frame T-1-k."""
        rev = {name: getattr(self, name)[:, ::-1].copy() for name in _PER_FRAME}
        return replace(self, **rev, reversed_time=not self.reversed_time)

    def mean_substituted(self) -> FloatArray:
        """Measurements with missed frames replaced by the mean of the window's valid ones.

        This is the paper's handling of missed detections. A window with no detection at all
        falls back to zeros (there is nothing to average).
        """
        return mean_substitute(self.meas, self.detected)


_PER_FRAME = ("gt", "meas", "detected", "depth", "occlusion", "truncation", "dims", "T_world_cam", "score")
_PER_WINDOW = (*_PER_FRAME, "sequence", "track", "first_frame")


def mean_substitute(meas: FloatArray, detected: npt.NDArray[np.bool_]) -> FloatArray:
    """Replace missed frames of each window by the mean of its detected frames (paper).

    ``meas`` (..., T, 4), ``detected`` (..., T). The yaw is averaged as an angle
    (``atan2`` of the mean sine and cosine) so that ±π does not average to 0.
    """
    m = np.asarray(meas, dtype=np.float64)
    d = np.asarray(detected, dtype=bool)[..., None]
    cnt = d.sum(axis=-2, keepdims=True)
    safe = np.maximum(cnt, 1)
    mean = np.where(d, m, 0.0).sum(axis=-2, keepdims=True) / safe
    yaw = m[..., 3:4]
    s = np.where(d, np.sin(yaw), 0.0).sum(axis=-2, keepdims=True)
    c = np.where(d, np.cos(yaw), 0.0).sum(axis=-2, keepdims=True)
    mean[..., 3:4] = np.arctan2(s, c)
    mean = np.where(cnt > 0, mean, 0.0)
    return np.where(d, m, mean)


def cut_windows(
    tracks: Sequence[Track],
    detections: Sequence[tuple[FloatArray, npt.NDArray[np.bool_]]],
    window: int,
    stride: int,
    config: WindowsConfig,
    model: LinearGaussianModel | None = None,
    scores: Sequence[FloatArray] | None = None,
) -> WindowsDataset:
    """Cut every track of at least ``window`` frames into windows (vectorised per track);
    ``scores`` (one (L,) array per track): the detections' confidence (default 1 where detected)."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    parts: dict[str, list[np.ndarray]] = {name: [] for name in _PER_WINDOW}
    if scores is None:
        scores = [np.asarray(det, dtype=np.float64) for _, det in detections]
    for tr, (meas, det), sc in zip(tracks, detections, scores, strict=True):
        n = len(tr)
        if n < window:
            continue
        starts = np.arange(0, n - window + 1, stride)
        idx = starts[:, None] + np.arange(window)[None, :]
        meas = np.where(det[:, None], meas, 0.0)
        parts["gt"].append(tr.gt[idx])
        parts["meas"].append(meas[idx])
        parts["detected"].append(det[idx])
        parts["depth"].append(tr.gt[idx, Z])
        parts["occlusion"].append(tr.occlusion[idx])
        parts["truncation"].append(tr.truncation[idx])
        parts["dims"].append(tr.dims[idx])
        parts["T_world_cam"].append(tr.T_world_cam[idx])
        parts["score"].append(np.where(det, sc, 0.0)[idx])
        parts["sequence"].append(np.full(len(starts), tr.sequence))
        parts["track"].append(np.full(len(starts), tr.track_id))
        parts["first_frame"].append(tr.frames[starts])
    if not parts["gt"]:
        raise ValueError(
            f"no track of {config.source!r} (split {config.split!r}) is at least "
            f"{window} frames long: the windows dataset would be empty"
        )
    cat = {name: np.concatenate(v, axis=0) for name, v in parts.items()}
    return WindowsDataset(
        gt=cat["gt"].astype(np.float64),
        meas=cat["meas"].astype(np.float64),
        detected=cat["detected"].astype(bool),
        depth=cat["depth"].astype(np.float64),
        occlusion=cat["occlusion"].astype(np.int8),
        truncation=cat["truncation"].astype(np.float32),
        dims=cat["dims"].astype(np.float32),
        sequence=cat["sequence"].astype(np.int64),
        track=cat["track"].astype(np.int64),
        first_frame=cat["first_frame"].astype(np.int64),
        T_world_cam=cat["T_world_cam"].astype(np.float64),
        score=cat["score"].astype(np.float32),
        config=config,
        model=model,
    )


def make_tracks(
    source: str, split: str, seed: int, window: int, **options: Any
) -> tuple[list[Track], LinearGaussianModel | None]:
    """Ground-truth tracks of one source and split (see the ``Sources`` in the README)."""
    check_choice("source", source, SOURCES)
    check_choice("split", split, SPLITS)
    if source == "linear-gaussian":
        check_sequences(source, options.get("sequences"))
        return linear_gaussian_tracks(
            split,
            seed,
            length=int(options.get("track_length", window)),
            n_tracks=int(options.get("n_tracks", 2000)),
        )
    if source == "synthetic":
        from kalpose_env.scenes import synthetic_tracks

        seqs = check_sequences(source, options.get("sequences")) or split_sequences(split)
        return synthetic_tracks(seqs, seed=seed), None
    from kalpose_env.kitti import load_kitti_tracks

    seqs = check_sequences(source, options.get("sequences")) or split_sequences(split)
    return load_kitti_tracks(kitti_root(options.get("kitti_root")), seqs), None


def make_detector(name: str, source: str, model: LinearGaussianModel | None, **options: Any) -> Detector:
    """A detector by name; ``options`` go to its constructor (see :mod:`kalpose_env.detectors`)."""
    check_choice("detector", name, DETECTORS)
    kwargs = dict(options.get("detector_kwargs") or {})
    if name == "gaussian":
        if model is not None:
            kwargs.setdefault("std", model.meas_std)
            kwargs.setdefault("wrap_yaw", False)
        return GaussianDetector(**kwargs)
    if name == "mono":
        from kalpose_env.detectors import MonoDetector

        return MonoDetector(**kwargs)
    if source != "kitti":
        raise ValueError("the 'file' detector reads KITTI tracking result files: use source 'kitti'")
    from kalpose_env.kitti import FileDetector

    det_dir = options.get("detections")
    if det_dir is None:
        raise ValueError("the 'file' detector needs a detections directory (detections=DIR)")
    from kalpose_env.kitti import seqmap_frame_counts

    # a detection beyond its sequence's frames (another sequence's file) is refused by the detector
    kwargs.setdefault("frame_counts", seqmap_frame_counts(kitti_root(options.get("kitti_root"))))
    return FileDetector(
        Path(det_dir),
        score_threshold=float(options.get("score_threshold", 0.0)),
        **kwargs,
    )


def scenario_windows(
    scenario: str,
    split: str | None = None,
    *,
    window: int = 20,
    seed: int = 0,
    detections: str | os.PathLike[str] | None = None,
    **options: Any,
) -> WindowsDataset:
    """The windows of a named scenario (:data:`SCENARIOS`): its source and detector, ``split``
    (default: the scenario's evaluation split; a split of the scenario's own table selects its
    sequences unless ``sequences`` is given), stride 1 — what the trainers, the tuners and the
    evaluation read. ``detections`` (a directory of KITTI result files) is used by the ``file``
    detector only and required by it unless the scenario has a default directory
    (``kitti-pointrcnn``); ``options`` go to :func:`build_windows`."""
    scenario = check_name("scenario", scenario, SCENARIOS)
    window = check_int("window", window, low=1)
    seed = check_int("seed", seed, low=0)
    if detections is not None:
        check_path("detections", detections)
    sc = SCENARIOS[scenario]
    if split is not None:
        check_instance("split", split, str, "string")
    name = split or sc.split
    if sc.detector == "file":
        det_dir = scenario_detections(scenario, detections)
        if det_dir is None:
            raise ValueError(f"scenario {scenario!r} needs --detections DIR (KITTI result files)")
        options["detections"] = det_dir
    own = dict(sc.splits)
    if name == TEST_SPLIT:  # the locked test split: fresh seeds, marked so that no fit can read it
        base, seed, options["detector_seed"] = locked_test_build(scenario, seed, options.get("detector_seed"))
        ds = build_windows(sc.source, sc.detector, window, 1, base, seed, **options)
        return replace(ds, notes={**ds.notes, "split": TEST_SPLIT})
    if name in own:
        if options.get("sequences") is None:
            options["sequences"] = list(own[name])
        base = name if name in SPLITS else "all"  # the sequences option says which; this only labels
    else:
        if name not in SPLITS:
            raise ValueError(
                f"unknown split {name!r} of scenario {scenario!r}; "
                f"valid splits: {', '.join(sc.split_names())}"
            )
        base = name
    return build_windows(sc.source, sc.detector, window, 1, base, seed, **options)


_CACHE: dict[WindowsConfig, WindowsDataset] = {}
_CACHE_MAX = 8


def build_windows(
    source: str = "synthetic",
    detector: str | None = None,
    window: int = 20,
    stride: int = 1,
    split: str = "all",
    seed: int = 0,
    **options: Any,
) -> WindowsDataset:
    """Build (or fetch from the in-process cache) the windows dataset for these arguments.

    Args:
        source: ``synthetic`` (default), ``linear-gaussian`` or ``kitti``.
        detector: ``gaussian``, ``mono`` or ``file``; default ``gaussian`` for linear-gaussian,
            ``mono`` otherwise.
        window: frames per window T (paper: 20).
        stride: offset between consecutive windows of a track (paper: 1).
        split: ``subtrain``, ``subval`` or ``all``.
        seed: seeds the scenes and the detector noise.
        **options: ``detector_seed`` (seeds the detector noise alone: the same tracks measured
            afresh, as the learned smoothers train on new detector draws every epoch; default
            ``seed``), ``score_model`` (dict of
            :class:`~kalpose_env.simulated_detections.MonoFileModel` fields for the mono
            detector's ``score``, e.g. ``{"score_error": 0.0}``), ``kitti_root``, ``sequences``,
            ``detections`` (file detector directory), ``score_threshold``, ``detector_kwargs``
            (dict for the detector), ``n_tracks`` and ``track_length`` (linear-gaussian). Any
            other keyword raises TypeError; ``sequences`` must be distinct indices the source has
            (:func:`check_sequences`); ``detector_kwargs`` and ``score_model`` are checked key by
            key (:func:`checked_detector_kwargs`, :func:`checked_score_model`); an option without
            effect on this source / detector is a ValueError (:func:`refuse_without_effect`).
    """
    check_options(options)
    source = check_name("source", source, SOURCES)
    detector = check_optional_name("detector", detector, DETECTORS)
    window = check_int("window", window, low=1)
    stride = check_int("stride", stride, low=1)
    split = check_name("split", split, SPLITS)
    seed = check_int("seed", seed, low=0)
    check_build_options(options)
    if detector is None:
        detector = "gaussian" if source == "linear-gaussian" else "mono"
    refuse_without_effect(source, detector, window, options, stride)
    options = dict(options)  # the checked values, plain (hashable once frozen): the caller's stay as given
    if options.get("sequences") is not None:
        options["sequences"] = check_sequences(source, options["sequences"])
    if options.get("detector_kwargs") is not None:
        options["detector_kwargs"] = checked_detector_kwargs(detector, options["detector_kwargs"])
    if options.get("score_model") is not None:
        options["score_model"] = checked_score_model(options["score_model"])
    key = WindowsConfig(source, detector, int(window), int(stride), split, int(seed), _freeze(options))
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    tracks, model = make_tracks(source, split, seed, window, **options)
    det = make_detector(detector, source, model, **options)
    det_seed = options.get("detector_seed")
    draw = seed if det_seed is None else int(det_seed)
    detections = det.detect(tracks, draw)
    scores = detection_scores(det, tracks, detections, draw, options.get("score_model"))
    ds = cut_windows(tracks, detections, window, stride, key, model, scores)
    stats = getattr(det, "stats", None)
    if stats is not None and hasattr(stats, "summary"):
        ds.notes["association"] = str(stats.summary())
    for name in _PER_WINDOW:
        getattr(ds, name).setflags(write=False)
    if len(_CACHE) >= _CACHE_MAX:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = ds
    return ds


def detection_scores(
    det: Detector,
    tracks: Sequence[Track],
    detections: Sequence[tuple[FloatArray, npt.NDArray[np.bool_]]],
    seed: int,
    score_model: dict[str, Any] | None = None,
) -> list[FloatArray] | None:
    """The confidence of every detection (one (L,) array per track): the simulated mono detector's
    (its result files' scores, same seed; ``score_model`` overrides fields of its
    :class:`~kalpose_env.simulated_detections.MonoFileModel`), a file detector's matched rows'
    scores, else None."""
    if score_model is not None and det.name != "mono":
        raise ValueError(f"score_model applies to the simulated mono detector only, not {det.name!r}")
    if det.name == "mono":
        from kalpose_env.simulated_detections import MonoFileModel, track_scores

        try:
            mdl = MonoFileModel(**dict(score_model or {}))
        except TypeError as exc:
            raise ValueError(f"score_model: {exc}") from exc
        return [track_scores(t, m, d, seed, mdl) for t, (m, d) in zip(tracks, detections, strict=True)]
    scores = getattr(det, "scores", None)
    return list(scores) if scores is not None else None


def _freeze(options: dict[str, Any]) -> tuple[tuple[str, Any], ...]:
    def freeze(v: Any) -> Any:
        if isinstance(v, dict):
            return tuple(sorted((k, freeze(x)) for k, x in v.items()))
        if isinstance(v, list | tuple):
            return tuple(freeze(x) for x in v)
        if isinstance(v, os.PathLike):
            return os.fspath(v)
        return v

    return tuple(sorted((k, freeze(v)) for k, v in options.items() if v is not None))
