"""Config (de)serialisation: one helper for every frozen-dataclass config that is stored in JSON.

``config_to_dict(cfg)`` gives a JSON-native dict (tuples become lists, nested configs dicts);
``config_from_dict(Cls, d, source=...)`` rebuilds the dataclass and refuses, naming the source
and the key, what would otherwise load silently wrong:

* a key the class does not have (a typo such as ``hiden``, or a file from a newer version);
* a value of the wrong type (a string where a number goes, ``true`` for an integer, 2.7 for an
  integer, a list of the wrong length for a fixed-length tuple);
* a non-finite float (NaN or ±inf never is a valid setting).

Missing keys take the class defaults (so older files with fewer fields still load); the class's
own ``__post_init__`` then checks ranges and choices as it does for a config built in code.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

T = TypeVar("T")


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The dataclass ``cfg`` as a JSON-native dict (tuples → lists, nested dataclasses → dicts)."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise TypeError(f"config_to_dict needs a dataclass instance, got {type(cfg).__name__}")
    return {f.name: _to_plain(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}


def _to_plain(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return config_to_dict(v)
    if isinstance(v, tuple | list):
        return [_to_plain(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): _to_plain(x) for k, x in v.items()}
    return v


def config_from_dict(cls: type[T], d: Any, source: str = "config") -> T:
    """Rebuild dataclass ``cls`` from ``d``, every key and value checked (see the module doc)."""
    name = cls.__name__
    if not isinstance(d, Mapping):
        raise ValueError(f"{source}: {name} must be a JSON object, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"unknown {source} keys {unknown} ({name}; valid: {', '.join(fields)})")
    kw = {k: _coerce(hints[k], v, f"{source}: {name}.{k}") for k, v in d.items() if fields[k].init}
    return cls(**kw)


def _coerce(tp: Any, v: Any, where: str) -> Any:
    """``v`` converted to type ``tp`` exactly, or a ValueError naming ``where``."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return v
    if origin is typing.Union or origin is types.UnionType:
        args = typing.get_args(tp)
        if v is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, v, where)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0] if len(errors) == 1 else f"{where}: {v!r} fits none of {tp}")
    if origin is typing.Literal:
        if v not in typing.get_args(tp):
            raise ValueError(f"{where}: {v!r} is not one of {list(typing.get_args(tp))}")
        return v
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(v, list | tuple):
            raise ValueError(f"{where}: a list expected, got {v!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], x, f"{where}[{i}]") for i, x in enumerate(v))
        if len(v) != len(args):
            raise ValueError(f"{where}: {len(args)} values expected, got {len(v)}")
        return tuple(_coerce(a, x, f"{where}[{i}]") for i, (a, x) in enumerate(zip(args, v, strict=True)))
    if origin in (list, dict) or tp in (list, dict):
        want = origin or tp
        if not isinstance(v, want):
            raise ValueError(f"{where}: a {want.__name__} expected, got {v!r}")
        return v
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return config_from_dict(tp, v, where)
    if tp is bool:
        if not isinstance(v, bool):
            raise ValueError(f"{where}: true or false expected, got {v!r}")
        return v
    if tp is int:
        if (
            isinstance(v, bool)
            or not isinstance(v, int | float)
            or (isinstance(v, float) and not v.is_integer())
        ):
            raise ValueError(f"{where}: an integer expected, got {v!r}")
        return int(v)
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ValueError(f"{where}: a number expected, got {v!r}")
        if not math.isfinite(float(v)):
            raise ValueError(f"{where}: {v!r} is not finite")
        return float(v)
    if tp is str:
        if not isinstance(v, str):
            raise ValueError(f"{where}: a string expected, got {v!r}")
        return v
    return v
