"""The one argument checker of the Python API: every public keyword is checked here, by name.

The env (:class:`~kalpose_env.env.KalPoseEnv`), :func:`~kalpose_env.windows.build_windows` and
:func:`agents.make_agent` hand each keyword to one of these functions before any work starts, so a
wrong value fails at once, with a message that names the keyword, instead of deep inside numpy or
torch (or, worse, not at all):

=================================== ================================================================
``window=True``                     ``TypeError: window must be an integer, got True (bool)``
``data_seed=1.9``                   ``TypeError: data_seed must be an integer, got 1.9 (float)``
``window="20"``                     ``TypeError: window must be an integer, got '20' (str)``
``ego_pose="no"``                   ``TypeError: ego_pose must be True or False, got 'no' (str)``
``seed=float("nan")``               ``TypeError: seed must be an integer, got nan (float)``
``score_threshold=float("inf")``    ``ValueError: score_threshold must be finite, got inf``
``stride=0``                        ``ValueError: stride must be >= 1, got 0``
``dataset="foo"``                   ``TypeError: dataset must be a WindowsDataset, got 'foo' (str)``
=================================== ================================================================

The rules, the same for every keyword:

* **Integers** (:func:`check_int`): a Python ``int`` or a numpy integer. ``bool`` is refused (``True``
  is an ``int`` to Python, and ``window=True`` would give T = 1), and so is a float even when it is
  whole (``1.0``) or a string of digits: a silent ``int(1.9) == 1`` or ``int("20")`` is a choice made
  for the caller. Wrong type: ``TypeError``; out of range: ``ValueError``.
* **Numbers** (:func:`check_float`): ``int``, ``float`` or a numpy real scalar, never ``bool`` or a
  string; NaN and ±inf are refused unless ``finite=False``. Ranges are closed unless ``open_low``.
* **Flags** (:func:`check_bool`): ``True``/``False`` (or a numpy bool) only: ``"no"`` is truthy.
* **Names** (:func:`check_name`): a ``str`` that is one of the valid values, listed in the message.
* **Paths** (:func:`check_path`): a ``str`` or ``os.PathLike``; optionally one that must exist, as a
  file or a folder.
* **Keyword dicts** (:func:`check_kwargs`, e.g. ``detector_kwargs``, ``score_model``): a dict whose
  keys are the target's own keywords and whose values are of each default's kind (a number, a
  flag, a string, a list of as many numbers), checked by the rules above under ``name[key]``.

Every function returns the value converted to its plain Python type (``np.int64(3)`` → ``3``), so
callers keep the checked value, not the original.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np


def _shown(value: Any) -> str:
    """``value`` as the messages show it: its repr (cut to 80 characters) and its type."""
    text = repr(value)
    if len(text) > 80:
        text = text[:77] + "..."
    return f"{text} ({type(value).__name__})"


def is_int(value: Any) -> bool:
    """True for a Python or numpy integer that is not a bool."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def check_int(name: str, value: Any, *, low: int | None = None, high: int | None = None) -> int:
    """``value`` as an ``int`` in ``[low, high]`` (either bound optional).

    Raises:
        TypeError: not an integer (a bool, a float — even ``2.0`` —, a string, None, …).
        ValueError: outside the range.
    """
    if not is_int(value):
        raise TypeError(f"{name} must be an integer, got {_shown(value)}")
    out = int(value)
    if low is not None and out < low:
        raise ValueError(f"{name} must be >= {low}, got {out}")
    if high is not None and out > high:
        raise ValueError(f"{name} must be <= {high}, got {out}")
    return out


def check_float(
    name: str,
    value: Any,
    *,
    low: float | None = None,
    high: float | None = None,
    open_low: bool = False,
    finite: bool = True,
) -> float:
    """``value`` as a ``float`` (an int or a real numpy scalar is fine; a bool or a string is not).

    ``low``/``high``: closed bounds (``open_low=True``: ``value > low``); ``finite``: NaN and ±inf
    are refused (NaN is always refused when a bound is given: it compares false with everything).

    Raises:
        TypeError: not a real number.
        ValueError: non-finite or outside the range.
    """
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"{name} must be a number, got {_shown(value)}")
    out = float(value)
    if math.isnan(out) and (finite or low is not None or high is not None):
        raise ValueError(f"{name} must be a number, got nan")
    if finite and not math.isfinite(out):
        raise ValueError(f"{name} must be finite, got {out}")
    if low is not None and (out <= low if open_low else out < low):
        raise ValueError(f"{name} must be {'>' if open_low else '>='} {low:g}, got {out:g}")
    if high is not None and out > high:
        raise ValueError(f"{name} must be <= {high:g}, got {out:g}")
    return out


def check_bool(name: str, value: Any) -> bool:
    """``value`` as a ``bool``: only ``True``/``False`` (or numpy's); ``"no"`` or ``0`` is refused."""
    if not isinstance(value, bool | np.bool_):
        raise TypeError(f"{name} must be True or False, got {_shown(value)}")
    return bool(value)


def check_name(name: str, value: Any, valid: Iterable[str]) -> str:
    """``value`` as one of ``valid`` (a str; the message lists the valid ones)."""
    choices = list(valid)
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a string, one of {', '.join(choices)}; got {_shown(value)}")
    if value not in choices:
        raise ValueError(f"unknown {name} {value!r}; valid {name}s: {', '.join(choices)}")
    return value


def check_optional_name(name: str, value: Any, valid: Iterable[str]) -> str | None:
    """:func:`check_name`, with None passed through (an option whose default is chosen later)."""
    return None if value is None else check_name(name, value, valid)


def check_path(name: str, value: Any, *, kind: str | None = None) -> Path:
    """``value`` (a str or ``os.PathLike``) as a :class:`~pathlib.Path`.

    ``kind``: ``"file"`` or ``"dir"``: it must exist as that (``FileNotFoundError`` naming the
    keyword and the path); None: any path.
    """
    if isinstance(value, bytes) or not isinstance(value, str | os.PathLike):
        raise TypeError(f"{name} must be a path (str or os.PathLike), got {_shown(value)}")
    text = os.fspath(value)
    if not str(text).strip():
        raise ValueError(f"{name} must be a path, got an empty string")
    path = Path(text)
    if kind == "file" and not path.is_file():
        what = "is a folder, not a file" if path.is_dir() else "does not exist"
        raise FileNotFoundError(f"{name}: {path} {what}")
    if kind == "dir" and not path.is_dir():
        what = "is a file, not a folder" if path.exists() else "does not exist"
        raise FileNotFoundError(f"{name}: {path} {what}")
    return path


def check_instance(name: str, value: Any, cls: type, what: str | None = None) -> Any:
    """``value`` unless it is not an instance of ``cls`` (``TypeError`` naming ``what`` or the class)."""
    if not isinstance(value, cls):
        raise TypeError(f"{name} must be a {what or cls.__name__}, got {_shown(value)}")
    return value


def check_pose_array(
    name: str, value: Any, *, ndim: int, last: int | None = None, allow_nan: bool = False
) -> np.ndarray:
    """``value`` as a float64 array of ``ndim`` dimensions (``last``: the size of the last axis),
    real numbers only (no strings, objects, complex), finite unless ``allow_nan``.

    Raises:
        TypeError: not an array of real numbers (e.g. a string, a dict, an object array).
        ValueError: wrong number of dimensions, wrong last axis, or a non-finite entry.
    """
    if isinstance(value, np.ndarray):  # the common case (an env's observation): no conversion
        arr = value
    elif isinstance(value, str | bytes | dict) or value is None:
        raise TypeError(f"{name} must be an array of numbers, got {_shown(value)}")
    else:
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name} must be an array of numbers: {exc}") from None
    if arr.dtype.kind not in "biuf":
        raise TypeError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    if arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {arr.shape}")
    if last is not None and arr.shape[-1] != last:
        raise ValueError(f"{name} must have {last} entries on its last axis, got shape {arr.shape}")
    if not allow_nan and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got a NaN or inf entry")
    return arr.astype(np.float64)


def check_kwargs(name: str, value: Any, defaults: Mapping[str, Any], what: str) -> dict[str, Any]:
    """``value`` as a dict of keyword arguments of ``what`` (e.g. ``"the gaussian detector"``), each
    key one of ``defaults`` and each value of its default's kind, checked as ``name['key']``:

    * a bool default: :func:`check_bool`; a float default: :func:`check_float` (finite); an int
      default: :func:`check_int`; a str default: a string;
    * a tuple of numbers: a list / tuple / 1-D array of as many numbers (each finite); a tuple of
      strings: a non-empty list or tuple of strings;
    * None or a dict default: a dict (or None); any other default: not checked.

    Returns a new dict with plain values (tuples for the lists), so it can go into a cache key.

    Raises:
        TypeError: not a dict, a value of the wrong type.
        ValueError: an unknown key (the message lists the valid ones, as :func:`check_name`), a
            non-finite number or a list of the wrong length.
    """
    if not isinstance(value, Mapping):
        raise TypeError(f"{name} must be a dict of keyword arguments of {what}, got {_shown(value)}")
    out: dict[str, Any] = {}
    for key, v in value.items():
        if not isinstance(key, str) or key not in defaults:
            raise ValueError(
                f"{name}: {what} has no keyword {key!r}; valid {name} keys: {', '.join(defaults)}"
            )
        out[key] = _like(f"{name}[{key!r}]", v, defaults[key])
    return out


def _like(label: str, value: Any, default: Any) -> Any:
    """``value`` checked to be of the kind of ``default`` (:func:`check_kwargs`)."""
    if isinstance(default, bool):
        return check_bool(label, value)
    if isinstance(default, float):
        return check_float(label, value)
    if isinstance(default, int):
        return check_int(label, value)
    if isinstance(default, str):
        return check_instance(label, value, str, "string")
    if isinstance(default, tuple):
        items = value.tolist() if isinstance(value, np.ndarray) and value.ndim == 1 else value
        if isinstance(items, str | bytes) or not isinstance(items, list | tuple):
            raise TypeError(f"{label} must be a list of values, got {_shown(value)}")
        if default and all(isinstance(d, str) for d in default):
            if not items:
                raise ValueError(f"{label} must hold at least one string, got an empty list")
            return tuple(check_instance(f"{label}[{i}]", x, str, "string") for i, x in enumerate(items))
        if len(items) != len(default):
            raise ValueError(f"{label} must have {len(default)} values, got {len(items)}")
        return tuple(
            _like(f"{label}[{i}]", x, d) for i, (x, d) in enumerate(zip(items, default, strict=True))
        )
    if default is None or isinstance(default, Mapping):
        if value is not None and not isinstance(value, Mapping):
            raise TypeError(f"{label} must be a dict, got {_shown(value)}")
        return value
    return value
