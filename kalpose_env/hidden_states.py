"""The simulated mono detector's hidden per-frame states, cut into the windows of a dataset.

A :class:`~kalpose_env.windows.WindowsDataset` holds only what a detector user sees (and the
ground truth to score against). The oracle ``rts-oracle``, which knows the simulated detector's
hidden states, needs what the simulated detector knows about each of its measurements — the
heavy-tail state, the frame's error scale, the yaw mode and its offset
(:class:`~kalpose_env.detectors.MonoHidden`). :func:`hidden_windows` rebuilds them from the
dataset's own :class:`~kalpose_env.windows.WindowsConfig`: the same tracks, the same detector and
seed, the draws of
:meth:`~kalpose_env.detectors.MonoDetector.hidden_track` (one code path with the measurements),
cut into windows exactly as :func:`~kalpose_env.windows.cut_windows` cuts the tracks, then
matched to the dataset's windows by ``(sequence, track, first_frame)`` (so a
:meth:`~kalpose_env.windows.WindowsDataset.spread` or ``subset`` works, and reversed windows are
flipped). The rebuilt measurements are checked bit for bit against the dataset's: states and
measurements cannot drift apart silently.

Nothing but the oracle should read this module (a test checks that the other model-based agents
never call it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from kalpose_env.detectors import MonoDetector, MonoHidden
from kalpose_env.windows import WindowsDataset, make_detector, make_tracks

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class HiddenWindows:
    """:class:`~kalpose_env.detectors.MonoHidden` cut into windows: every array (N, T), plus the
    detector that drew them (its error model, :meth:`MonoDetector.error_model`)."""

    detector: MonoDetector
    tail: npt.NDArray[np.bool_]
    error_scale: FloatArray
    yaw_mode: npt.NDArray[np.int8]
    yaw_offset: FloatArray
    fx: FloatArray


_FIELDS = ("tail", "error_scale", "yaw_mode", "yaw_offset", "fx")


def _thaw(options: tuple[tuple[str, Any], ...]) -> dict[str, Any]:
    """The build options of a :class:`WindowsConfig` back as keyword arguments."""
    out = dict(options)
    if "detector_kwargs" in out:
        out["detector_kwargs"] = dict(out["detector_kwargs"])
    if "sequences" in out:
        out["sequences"] = list(out["sequences"])
    return out


def hidden_windows(ds: WindowsDataset) -> HiddenWindows:
    """The hidden detector states of every window of ``ds`` (module docstring).

    Raises:
        ValueError: the dataset was not measured by the simulated ``mono`` detector, or its
            windows cannot be rebuilt from its config (then the states would not be its own).
    """
    cfg = ds.config
    if cfg.detector != "mono":
        raise ValueError(
            f"hidden detector states exist for the simulated mono detector only; these windows come "
            f"from the {cfg.detector!r} detector (source {cfg.source!r})"
        )
    options = _thaw(cfg.options)
    tracks, model = make_tracks(cfg.source, cfg.split, cfg.seed, cfg.window, **options)
    # the detector's own seed, as build_windows draws it (``detector_seed``: the same tracks measured afresh)
    det_seed = cfg.seed if options.get("detector_seed") is None else int(options["detector_seed"])
    det = make_detector(cfg.detector, cfg.source, model, **options)
    if not isinstance(det, MonoDetector):  # pragma: no cover - make_detector("mono") is one
        raise ValueError(f"expected the mono detector, got {type(det).__name__}")
    t = cfg.window
    keys: dict[tuple[int, int, int], tuple[int, int]] = {}
    per_track: list[tuple[MonoHidden, FloatArray]] = []
    for tr in tracks:
        if len(tr) < t:
            continue
        meas, detected, hid = det.detect_track_with_states(tr, det_seed)
        meas = np.where(detected[:, None], meas, 0.0)
        j = len(per_track)
        per_track.append((hid, meas))
        for start in range(0, len(tr) - t + 1, cfg.stride):
            keys[(int(tr.sequence), int(tr.track_id), int(tr.frames[start]))] = (j, start)
    n = ds.n_windows
    out = {name: np.empty((n, t), dtype=np.asarray(getattr(per_track[0][0], name)).dtype) for name in _FIELDS}
    meas_w = np.empty((n, t, 4))
    frames = np.arange(t)
    for i in range(n):
        first = int(ds.first_frame[i])
        key = (int(ds.sequence[i]), int(ds.track[i]), first)
        if key not in keys:
            raise ValueError(
                f"window {i} (sequence {key[0]}, track {key[1]}, first frame {key[2]}) is not among the "
                "windows its config builds: its hidden states cannot be recovered"
            )
        j, start = keys[key]
        hid, meas = per_track[j]
        idx = start + frames
        for name in _FIELDS:
            out[name][i] = np.asarray(getattr(hid, name))[idx]
        meas_w[i] = meas[idx]
    if ds.reversed_time:
        out = {name: np.ascontiguousarray(a[:, ::-1]) for name, a in out.items()}
        meas_w = np.ascontiguousarray(meas_w[:, ::-1])
    if not np.array_equal(meas_w, np.asarray(ds.meas)):
        raise ValueError(
            "the rebuilt measurements differ from the dataset's: its hidden states cannot be recovered "
            "(was meas edited after the build?)"
        )
    return HiddenWindows(det, **out)
