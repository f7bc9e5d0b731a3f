"""The stored noise fits of the model-based KF / RTS: their settings, records and JSON file.

A fit is a :class:`~agents.kalman.models.KFNoise` found under :class:`FitSettings` (motion model,
angle and R options); :func:`spec_for` turns the pair into a filter spec. The fitted values live
in ``agents/params/kf_tuned.json``, an artefact of kind ``kf-fits`` in :mod:`kalpose_env.store`
(no payload; its metadata, hashed, is)::

    {"entries": {SCENARIO: {MODEL: {OBJECTIVE: {"noise": {...}, "settings": {...},
                                                           "value": float, "n_windows": int,
                                                           "split": "subtrain", "seed": int}}}}}

``SCENARIO`` is a scenario name, or ``SCENARIO@world`` for fits of the filter run in the world
frame (:func:`frame_key`). Read with :func:`read_params` / :func:`load_tuned` / :func:`fit_cost`
and merged with :func:`store_fit` (the store's atomic write). The fitting itself is
:mod:`agents.kalman.fit` (and, with exact gradients, :mod:`agents.kalman.fastfit`).

A fit may record ``data_sha256``, the :func:`data_sha256` of the windows, settings, objective
and iteration budget it was fitted with; :func:`find_fit` looks a fit up by it, so a fit made on
the fly (a tuned agent given ``train=`` windows of a scenario without shipped values, e.g. a
detections directory) is stored once in the fit cache (:func:`default_fit_cache`) under the
pseudo-scenario ``data-<sha256>`` and reused whenever the same data comes again.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from agents.kalman.flip import FlipMode
from agents.kalman.models import KFNoise, MotionModel, make_spec
from agents.kalman.spec import KFSpec
from kalpose_env import store
from kalpose_env.serial import config_from_dict, config_to_dict
from kalpose_env.store import ArtifactError

PARAMS_DIR: Final[Path] = Path(__file__).resolve().parent.parent / "params"
PARAMS_PATH: Final[Path] = PARAMS_DIR / "kf_tuned.json"
FORMAT: Final[int] = 1
#: The artefact kind of the fits file in :mod:`kalpose_env.store`.
KIND: Final[str] = "kf-fits"
#: Environment variable naming the fit cache file (default: ``~/.cache/kalpose/kf_fit_cache.json``).
FIT_CACHE_ENV: Final[str] = "KALPOSE_FIT_CACHE"


@dataclass(frozen=True)
class FitSettings:
    """The non-fitted choices a fit was made with (stored next to the noise values)."""

    model: str = "cv"
    yaw_order: int = 0
    depth_dependent: bool = False
    wrap_yaw: bool = False
    heading_flip: bool = False
    flip_mode: FlipMode = "prediction"

    def motion(self) -> MotionModel:
        return MotionModel.named(self.model, self.yaw_order)

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "KF fit settings") -> FitSettings:
        return config_from_dict(cls, d, source)


@dataclass(frozen=True)
class FitResult:
    """A fitted :class:`KFNoise` with the objective value reached and evaluations used."""

    noise: KFNoise
    settings: FitSettings
    objective: str
    value: float
    n_eval: int
    n_windows: int
    window: int = 20
    """Frames per window T of the fitting windows."""
    wall_s: float | None = None
    """Seconds the fit took (for a paper objective started without ``init``: with its ML fit)."""
    maxiter: int | None = None
    """The optimiser iteration budget it ran with (reproducing a fit needs the same)."""


def default_settings(scenario: str | None, model: str = "cv", yaw_order: int = 0) -> FitSettings:
    """Angle and R options for a scenario: linear-gaussian keeps yaw unwrapped, no flips, fixed
    R; real detectors (synthetic/kitti mono, detection files) wrap, correct flips and use a
    depth-dependent R."""
    real = scenario != "linear-gaussian"
    return FitSettings(
        model=model,
        yaw_order=yaw_order,
        depth_dependent=real,
        wrap_yaw=real,
        heading_flip=real,
        flip_mode="prediction",
    )


def frame_key(scenario: str, frame: str = "camera") -> str:
    """The entry of a scenario's fits for the filter run in ``frame``: ``SCENARIO`` (camera, the
    paper) or ``SCENARIO@world`` (ego motion removed, :mod:`agents.frame`)."""
    if frame not in ("camera", "world"):
        raise ValueError(f"unknown frame {frame!r}; valid frames: camera, world")
    return scenario if frame == "camera" else f"{scenario}@world"


def spec_for(noise: KFNoise, settings: FitSettings) -> KFSpec:
    """The filter spec of ``noise`` under ``settings`` (motion model, wrap / flip / depth options)."""
    return make_spec(
        settings.motion(),
        noise,
        wrap_yaw=settings.wrap_yaw,
        heading_flip=settings.heading_flip,
        flip_mode=settings.flip_mode,
        depth_dependent=settings.depth_dependent,
    )


# --------------------------------------------------------------------------------------------
# storage
# --------------------------------------------------------------------------------------------


def read_params(path: str | os.PathLike[str] = PARAMS_PATH) -> dict[str, Any]:
    """The stored fits (empty structure if the file does not exist), verified by the store."""
    p = Path(path)
    if not p.exists():
        return {"format": FORMAT, "entries": {}}
    art = store.read_artifact(p, kind=KIND)
    entries = art.meta.get("entries")
    if not isinstance(entries, dict):
        raise ArtifactError(f"{p}: no 'entries' object in the KF fits file")
    return {"format": FORMAT, "entries": entries}


def write_params(data: dict[str, Any], path: str | os.PathLike[str] = PARAMS_PATH) -> None:
    """Write ``data`` through the artefact store (atomic, metadata hashed)."""
    store.write_artifact(path, KIND, {"entries": data["entries"]})


def load_tuned(
    scenario: str | None,
    model: str,
    objective: str,
    path: str | os.PathLike[str] = PARAMS_PATH,
) -> tuple[KFNoise, FitSettings] | None:
    """Stored ``(noise, settings)`` of ``scenario/model/objective``, or None if not stored."""
    if scenario is None:
        return None
    entry = read_params(path)["entries"].get(scenario, {}).get(model, {}).get(objective)
    if entry is None:
        return None
    return KFNoise.from_dict(entry["noise"]), FitSettings.from_dict(entry["settings"])


def fit_cost(
    scenario: str, model: str, objective: str, path: str | os.PathLike[str] = PARAMS_PATH
) -> dict[str, Any] | None:
    """What the stored fit of ``scenario/model/objective`` cost: its own entry plus the ML fit a
    paper objective starts from. ``frames`` = objective evaluations × windows × T (each
    evaluation filters every fitting window); ``wall_s`` None where the entry predates timing."""
    entries = read_params(path)["entries"].get(scenario, {}).get(model, {})
    names = ["ml"] if objective == "ml" else ["ml", objective]
    if any(n not in entries for n in names):
        return None
    parts: dict[str, dict[str, Any]] = {}
    for n in names:
        e = entries[n]
        frames = int(e["n_eval"]) * int(e["n_windows"]) * int(e.get("window", 20))
        wall = e.get("wall_s")
        parts[f"{model}/{n}"] = {
            "frames": frames,
            "env_steps": 0,
            "wall_s": None if wall is None else float(wall),
        }
    walls = [p["wall_s"] for p in parts.values()]
    return {
        "wall_s": None if any(w is None for w in walls) else float(sum(walls)),
        "frames": sum(p["frames"] for p in parts.values()),
        "env_steps": 0,
        "parts": parts,
    }


def default_fit_cache() -> Path:
    """The fit cache file: ``$KALPOSE_FIT_CACHE``, else ``$XDG_CACHE_HOME/kalpose/kf_fit_cache.json``
    (``~/.cache`` when XDG_CACHE_HOME is unset). Never the shipped ``kf_tuned.json``."""
    env = os.environ.get(FIT_CACHE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "kalpose" / "kf_fit_cache.json"


def data_sha256(
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    gt: npt.ArrayLike | None,
    settings: FitSettings,
    objective: str,
    maxiter: int,
) -> str:
    """SHA-256 of everything a fit depends on: the windows (float64 / bool bytes and shapes),
    the ground truth when the objective reads it, the settings, the objective and ``maxiter``."""
    h = hashlib.sha256()
    h.update(repr((settings.to_dict(), objective, int(maxiter))).encode())
    arrays = [np.asarray(meas, dtype=np.float64), np.asarray(detected, dtype=bool)]
    if gt is not None and objective != "ml":
        arrays.append(np.asarray(gt, dtype=np.float64))
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(repr((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def find_fit(
    sha: str, model: str, objective: str, path: str | os.PathLike[str]
) -> tuple[KFNoise, FitSettings, dict[str, Any]] | None:
    """The fit stored with ``data_sha256 == sha`` for ``model/objective`` (noise, settings and
    its whole entry), or None. Looks at every scenario of the file."""
    for sc in read_params(path)["entries"].values():
        e = sc.get(model, {}).get(objective)
        if e is not None and e.get("data_sha256") == sha:
            return KFNoise.from_dict(e["noise"]), FitSettings.from_dict(e["settings"]), e
    return None


def store_fit(
    scenario: str,
    fit: FitResult,
    *,
    split: str,
    seed: int,
    path: str | os.PathLike[str] = PARAMS_PATH,
    data_sha256: str | None = None,
) -> None:
    """Merge one fit into the params file (read, update, atomic write); ``data_sha256`` (see
    :func:`data_sha256`) is recorded when given."""
    data = read_params(path)
    ent = data["entries"].setdefault(scenario, {}).setdefault(fit.settings.model, {})
    ent[fit.objective] = {
        "noise": fit.noise.to_dict(),
        "settings": fit.settings.to_dict(),
        "value": fit.value,
        "n_eval": fit.n_eval,
        "n_windows": fit.n_windows,
        "window": fit.window,
        "wall_s": fit.wall_s,
        "maxiter": fit.maxiter,
        "split": split,
        "seed": seed,
    }
    if data_sha256 is not None:
        ent[fit.objective]["data_sha256"] = data_sha256
    write_params(data, path)
