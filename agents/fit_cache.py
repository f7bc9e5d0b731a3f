"""Fits made once per machine: a disk cache keyed by the fingerprint of what a fit was fitted on.

Some agents fit a model when first made (``rts-robust-tuned`` and ``hybrid-rts`` fit the robust
smoother on the scenario's subtrain windows: ~25 s of CPU, most of a ``kalpose smooth`` run). The
fit is a pure function of its inputs (the training arrays, the switches, the stored noise it
starts from) and of the code that computes it, so the result can be stored and reused:

* **key** — :func:`fingerprint`: SHA-256 over a kind name, every input (a NumPy array by dtype,
  shape and bytes; a dataclass by its class name and fields, recursively; anything else by
  ``repr``) and the source bytes of the modules that compute the fit (``code``), so an edit of the
  fitting code, or new data, is a new key and the old entry is simply never read again;
* **where** — :func:`cache_root`: ``$KALPOSE_CACHE``, else ``$XDG_CACHE_HOME/kalpose``, else
  ``~/.cache/kalpose``; entries are ``fits/KIND/KEY.pkl``. ``KALPOSE_CACHE=off`` turns the cache
  off (every fit is made, nothing written);
* **how** — :func:`cached_fit`: a hit is unpickled (the exact float64 numbers of the fit, so an
  agent built from it gives byte-identical output); a miss runs the fit and writes it atomically
  (:func:`kalpose_env.atomic.atomic_write_bytes`: a reader never sees half an entry, two processes
  fitting at once both write the same bytes). One INFO log line says which happened. An entry that
  cannot be read (truncated by a full disk, an older Python) is logged as a warning and refitted.

The entries are pickles: the cache folder is trusted like any per-user cache (it must be your own;
never point ``$KALPOSE_CACHE`` at a folder others can write).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import logging
import os
import pickle
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Final, TypeVar

import numpy as np

from kalpose_env.atomic import atomic_write_bytes

LOG = logging.getLogger(__name__)
T = TypeVar("T")

#: The environment variable naming the cache folder (``off``: no cache).
CACHE_ENV: Final = "KALPOSE_CACHE"
#: Bumped when the entry format changes (part of every key).
FORMAT_VERSION: Final = 1


#: The entries this process used or made (``fits/KIND/KEY.pkl`` relative to the cache root ->
#: absolute path): what :func:`used_entries` ships to worker processes on other machines.
_USED: dict[str, Path] = {}


def cache_root() -> Path | None:
    """The cache folder (module docstring), or None when ``$KALPOSE_CACHE`` is ``off``."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return None if env.strip().lower() == "off" else Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "kalpose"


def _feed(h: Any, obj: Any) -> None:
    """Add ``obj`` to the hash ``h`` unambiguously (type-tagged, length-prefixed)."""
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        h.update(f"ndarray{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        h.update(f"dataclass:{type(obj).__qualname__}(".encode())
        for f in dataclasses.fields(obj):
            h.update(f"{f.name}=".encode())
            _feed(h, getattr(obj, f.name))
        h.update(b")")
    elif isinstance(obj, tuple | list):
        h.update(f"{type(obj).__name__}[{len(obj)}](".encode())
        for item in obj:
            _feed(h, item)
        h.update(b")")
    elif isinstance(obj, dict):
        h.update(f"dict[{len(obj)}](".encode())
        for k in sorted(obj, key=repr):
            _feed(h, k)
            _feed(h, obj[k])
        h.update(b")")
    else:
        text = repr(obj).encode()
        h.update(f"{type(obj).__name__}:{len(text)}:".encode())
        h.update(text)


def code_digest(modules: Iterable[str]) -> str:
    """SHA-256 of the source files of ``modules`` (importable names), in the order given; a package
    stands for every ``.py`` file under its folder (sorted by path).

    Raises:
        ModuleNotFoundError: a module that cannot be found (a typo must not make a constant key).
    """
    h = hashlib.sha256()
    for name in modules:
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            raise ModuleNotFoundError(f"fit cache: no source for module {name!r}")
        files = [Path(spec.origin)]
        if spec.submodule_search_locations:
            files = sorted(f for d in spec.submodule_search_locations for f in Path(d).rglob("*.py"))
        for f in files:
            h.update(f"{name}:{f.name}".encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def fingerprint(kind: str, *inputs: Any, code: Iterable[str] = ()) -> str:
    """The cache key (64 hex digits) of a fit of ``kind`` on ``inputs`` computed by ``code``."""
    h = hashlib.sha256()
    _feed(h, (FORMAT_VERSION, kind, code_digest(code)))
    for x in inputs:
        _feed(h, x)
    return h.hexdigest()


def entry_path(kind: str, key: str, root: Path) -> Path:
    """Where the entry of ``kind`` with ``key`` lives under ``root``."""
    if not kind or "/" in kind or kind.startswith("."):
        raise ValueError(f"fit cache kind must be a plain name, got {kind!r}")
    return root / "fits" / kind / f"{key}.pkl"


def cached_fit(kind: str, key: str, make: Callable[[], T]) -> T:
    """The fit stored under ``key`` (:func:`fingerprint`), else ``make()`` stored there (module
    docstring); one INFO log line either way."""
    root = cache_root()
    if root is None:
        return make()
    path = entry_path(kind, key, root)
    if path.is_file():
        try:
            with path.open("rb") as fh:
                value: T = pickle.load(fh)
        except Exception as exc:  # a damaged entry is refitted, never fatal
            LOG.warning("fit cache: cannot read %s (%s: %s); fitting again", path, type(exc).__name__, exc)
        else:
            LOG.info("fit cache: used the %s fit %s", kind, path)
            _USED[path.relative_to(root).as_posix()] = path
            return value
    t0 = time.process_time()
    value = make()
    cpu = time.process_time() - t0
    try:
        atomic_write_bytes(path, pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL))
    except OSError as exc:  # a read-only home still gets its fit, just not cached
        LOG.warning("fit cache: made the %s fit in %.1f s CPU but cannot write %s: %s", kind, cpu, path, exc)
    else:
        LOG.info("fit cache: made the %s fit in %.1f s CPU, stored %s", kind, cpu, path)
        _USED[path.relative_to(root).as_posix()] = path
    return value


def used_entries() -> dict[str, bytes]:
    """The bytes of every entry this process used or made, by path relative to the cache root: a
    driver ships them to workers (:func:`install_entries`), which then load instead of refitting."""
    return {rel: path.read_bytes() for rel, path in _USED.items() if path.is_file()}


def install_entries(entries: dict[str, bytes]) -> int:
    """Write shipped entries (:func:`used_entries`) into this machine's cache where missing; returns
    how many were written (0 with the cache off).

    Raises:
        ValueError: a relative path that is not ``fits/KIND/KEY.pkl`` (never written outside the cache).
    """
    root = cache_root()
    if root is None:
        return 0
    written = 0
    for rel, data in entries.items():
        parts = rel.split("/")
        if len(parts) != 3 or parts[0] != "fits" or not parts[2].endswith(".pkl") or ".." in parts:
            raise ValueError(f"fit cache: refusing to install an entry outside fits/KIND/KEY.pkl: {rel!r}")
        target = entry_path(parts[1], parts[2][: -len(".pkl")], root)
        if not target.is_file():
            atomic_write_bytes(target, data)
            written += 1
    return written


#: The code a robust fit depends on: the Kalman package (the fit, the model, its filters) and the
#: geometry and ego-motion helpers it calls.
ROBUST_FIT_CODE: Final = ("agents.kalman", "agents.inputs", "kalpose_env.geometry", "kalpose_env.ego")


def fit_robust_cached(
    meas: np.ndarray,
    detected: np.ndarray,
    gt: np.ndarray,
    switches: Any,
    *,
    plain: Any = None,
    smoother: bool = True,
    T_world_cam: np.ndarray | None = None,
) -> Any:
    """:func:`agents.kalman.robust_fit.fit_robust` with the same arguments, made once per machine
    (:func:`cached_fit` under kind ``robust``, keyed by every argument and :data:`ROBUST_FIT_CODE`)."""
    from agents.kalman.robust_fit import fit_robust

    arrays = [
        np.asarray(meas, dtype=np.float64),
        np.asarray(detected, dtype=bool),
        np.asarray(gt, np.float64),
    ]
    poses = None if T_world_cam is None else np.asarray(T_world_cam, dtype=np.float64)
    from agents.kalman import robust_shipped

    # the shipped layer (agents/params/robust_fits.json) is keyed by the data alone, the disk
    # cache by the data and the fitting code
    data_key = fingerprint("robust", *arrays, switches, plain, bool(smoother), poses)
    model = robust_shipped.shipped_fit(data_key)
    if model is None:
        key = fingerprint("robust", *arrays, switches, plain, bool(smoother), poses, code=ROBUST_FIT_CODE)
        model = cached_fit(
            "robust",
            key,
            lambda: fit_robust(
                meas, detected, gt, switches, plain=plain, smoother=smoother, T_world_cam=T_world_cam
            ),
        )
    robust_shipped.record(data_key, model)
    return model
