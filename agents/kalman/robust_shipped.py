"""Robust fits shipped with the package, so that the first ``rts-robust-tuned`` of a machine is instant.

The robust smoother's fit (:func:`agents.kalman.robust_fit.fit_robust`) takes 1–2 CPU-minutes on a
scenario's subtrain windows. The disk cache (:mod:`agents.fit_cache`) makes it once per machine;
this module adds a read-only layer in front of it: ``agents/params/robust_fits.json`` holds the fits
of the scenarios the demo and the documented commands use, each under the **data key** of what it
was fitted on — :func:`agents.fit_cache.fingerprint` over the training arrays, the switches, the
stored plain fit, the smoother flag and the ego poses, *without* the code digest the disk cache adds.
A fit request whose inputs hash to a shipped key gets the shipped model (one log line says so); any
other request (other windows, other switches, a user's data) is fitted as before.

Exactness: JSON stores every float64 by its shortest ``repr``, which reads back bit for bit, so an
agent built from a shipped fit gives byte-identical output to one built from a fresh fit — as long
as the fitting code has not changed since the file was made. ``tests/agents/test_robust_shipped.py``
checks the round trip, and (slow) that a fresh fit of one shipped entry equals the stored one;
after an edit of the fitting code, remake the file (:mod:`agents.kalman.robust_ship_build`)::

    python -m agents.kalman.robust_ship_build       # refits every entry below (a few CPU-minutes)

``KALPOSE_SHIPPED_FITS=off`` ignores the file (every fit is made or read from the disk cache).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from pathlib import Path
from typing import Any, Final

import numpy as np

from agents.kalman.models import KFNoise
from agents.kalman.robust import TailModel
from agents.kalman.robust_model import RobustModel, RobustSwitches

LOG = logging.getLogger(__name__)

#: The shipped file, inside the package.
SHIPPED_PATH: Final = Path(__file__).resolve().parents[1] / "params" / "robust_fits.json"
#: ``off`` ignores the shipped file.
SHIPPED_ENV: Final = "KALPOSE_SHIPPED_FITS"
FORMAT: Final = 1

#: What :mod:`agents.kalman.robust_ship_build` ships by default: (agent, scenario, frame) as the
#: demo and the documented ``smooth`` commands make them (``hybrid-rts`` runs on its base's fit:
#: the same data key as ``rts-robust-tuned`` of its scenario and frame, so it needs no entry of
#: its own).
DEFAULT_ENTRIES: Final[tuple[tuple[str, str, str], ...]] = (
    ("rts-robust-tuned", "synthetic-mono", "world"),
    ("rts-robust-tuned", "kitti-pointrcnn", "camera"),
    ("rts-robust-tuned", "kitti-mono", "world"),
)

_LOADED: dict[str, dict[str, Any]] | None = None
#: Fits requested in this process (data key -> model), what the builder writes.
_SEEN: dict[str, RobustModel] = {}


def _encode(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return {"ndarray": v.tolist(), "dtype": str(v.dtype)}
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, dict):
        return {str(k): _encode(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_encode(x) for x in v]
    return v


def _decode(v: Any) -> Any:
    if isinstance(v, dict) and set(v) == {"ndarray", "dtype"}:
        return np.asarray(v["ndarray"], dtype=v["dtype"])
    if isinstance(v, dict):
        return {k: _decode(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_decode(x) for x in v]
    return v


def model_to_dict(model: RobustModel) -> dict[str, Any]:
    """A JSON-able dict of ``model`` that :func:`model_from_dict` reads back bit for bit."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(model):
        v = getattr(model, f.name)
        if f.name == "switches":
            out[f.name] = dataclasses.asdict(v)
        elif f.name == "tail":
            out[f.name] = dataclasses.asdict(v)
        elif f.name == "plain":
            out[f.name] = None if v is None else v.to_dict()
        else:
            out[f.name] = _encode(v)
    return out


def model_from_dict(d: dict[str, Any], source: str = "robust fit") -> RobustModel:
    """The :class:`RobustModel` of :func:`model_to_dict`'s dict.

    Raises:
        ValueError: a missing or unknown field, naming ``source``.
    """
    names = {f.name for f in dataclasses.fields(RobustModel)}
    if not isinstance(d, dict) or set(d) != names:
        got = sorted(d) if isinstance(d, dict) else type(d).__name__
        raise ValueError(f"{source}: a robust fit has the fields {sorted(names)}, got {got}")
    kw: dict[str, Any] = {k: _decode(v) for k, v in d.items() if k not in ("switches", "tail", "plain")}
    kw["switches"] = RobustSwitches(**d["switches"])
    kw["tail"] = TailModel(**d["tail"])
    kw["plain"] = None if d["plain"] is None else KFNoise.from_dict(d["plain"], source)
    return RobustModel(**kw)


def _shipped() -> dict[str, dict[str, Any]]:
    global _LOADED
    if _LOADED is None:
        _LOADED = {}
        if SHIPPED_PATH.is_file():
            doc = json.loads(SHIPPED_PATH.read_text(encoding="utf-8"))
            if doc.get("format") != FORMAT:
                raise ValueError(f"{SHIPPED_PATH}: format {doc.get('format')!r}, this code reads {FORMAT}")
            _LOADED = dict(doc["fits"])
    return _LOADED


def shipped_fit(key: str) -> RobustModel | None:
    """The shipped fit under data key ``key``, or None (none shipped, or ``$KALPOSE_SHIPPED_FITS=off``)."""
    if os.environ.get(SHIPPED_ENV, "").strip().lower() == "off":
        return None
    entry = _shipped().get(key)
    if entry is None:
        return None
    LOG.info("robust fit: the shipped fit of %s (%s)", entry["label"], SHIPPED_PATH.name)
    return model_from_dict(entry["model"], f"{SHIPPED_PATH.name}[{key}]")


def record(key: str, model: RobustModel) -> None:
    """Note a fit made or read in this process (what :mod:`agents.kalman.robust_ship_build` ships)."""
    _SEEN[key] = model
