"""Checkpoints: safetensors weights plus a JSON of config, normalisation and format version.

A checkpoint ``NAME`` is two files side by side:

* ``NAME.safetensors`` — the tensors (no pickle anywhere: loading never runs code);
* ``NAME.json`` — ``{"format", "format_version", "kind", "weights", "sha256", "shapes", ...}``
  plus whatever the writer adds (the network ``config``, the ``normalisation``, training facts).

Both are written atomically (:mod:`kalpose_env.atomic`), weights first; the JSON records the
SHA-256 of the weights it describes, so a crash between the two writes, a truncated or corrupt
weights file, or a weights file from another run is detected and reported by
:func:`load_tensors` as a :class:`CheckpointError` naming the file and what is wrong. Loading checks
the format version, the hash, the tensor names and every shape against the JSON, and
:func:`load_state_into` checks them once more against the module they are loaded into.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, Final

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

from kalpose_env.atomic import atomic_write_bytes, atomic_write_json

FORMAT: Final[str] = "kalpose-checkpoint"
FORMAT_VERSION: Final[int] = 1
PathLike = str | os.PathLike[str]


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, truncated, of another version or does not fit the model."""


def checkpoint_paths(path: PathLike) -> tuple[Path, Path]:
    """``(NAME.safetensors, NAME.json)`` for ``NAME``, ``NAME.json`` or ``NAME.safetensors``."""
    p = Path(path)
    if p.suffix in (".json", ".safetensors"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def exists(path: PathLike) -> bool:
    """Whether both files of checkpoint ``path`` exist."""
    st, js = checkpoint_paths(path)
    return st.is_file() and js.is_file()


def save_tensors(path: PathLike, tensors: dict[str, torch.Tensor], kind: str, meta: dict[str, Any]) -> Path:
    """Write checkpoint ``path`` (weights, then JSON); returns the JSON path."""
    st_path, js_path = checkpoint_paths(path)
    clean = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    data = st_save(clean, metadata={"format": FORMAT, "format_version": str(FORMAT_VERSION), "kind": kind})
    atomic_write_bytes(st_path, data)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "weights": st_path.name,
        "sha256": hashlib.sha256(data).hexdigest(),
        "shapes": {k: list(v.shape) for k, v in clean.items()},
        "dtypes": {k: str(v.dtype).removeprefix("torch.") for k, v in clean.items()},
    }
    doc.update(meta)
    atomic_write_json(js_path, doc)
    return js_path


def read_meta(path: PathLike) -> dict[str, Any]:
    """The JSON half of a checkpoint, with format and version checked."""
    _, js_path = checkpoint_paths(path)
    if not js_path.is_file():
        raise CheckpointError(f"checkpoint {js_path} not found")
    try:
        doc = json.loads(js_path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(
            f"checkpoint {js_path} is not valid JSON (truncated or corrupt?): {exc}"
        ) from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"{js_path} is not a KalPose checkpoint (format {FORMAT!r} expected)")
    version = doc.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{js_path} has checkpoint format version {version!r}; this KalPose reads version "
            f"{FORMAT_VERSION}: retrain or convert it"
        )
    return doc


def load_tensors(path: PathLike, kind: str | None = None) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read checkpoint ``path``: ``(tensors, meta)``, everything verified (see the module doc)."""
    st_path, js_path = checkpoint_paths(path)
    meta = read_meta(path)
    if kind is not None and meta.get("kind") != kind:
        raise CheckpointError(f"{js_path} holds a {meta.get('kind')!r} checkpoint, expected {kind!r}")
    weights = js_path.with_name(str(meta.get("weights", st_path.name)))
    if not weights.is_file():
        raise CheckpointError(f"weights file {weights} of checkpoint {js_path} not found")
    data = weights.read_bytes()
    digest = hashlib.sha256(data).hexdigest()
    if digest != meta.get("sha256"):
        raise CheckpointError(
            f"weights file {weights} does not match {js_path} (SHA-256 {digest[:12]}… ≠ "
            f"{str(meta.get('sha256'))[:12]}…): truncated, corrupt or from another run"
        )
    try:
        tensors = st_load(data)
    except (SafetensorError, ValueError, RuntimeError) as exc:  # pragma: no cover - hash guards this
        raise CheckpointError(f"cannot parse safetensors file {weights}: {exc}") from exc
    shapes = meta.get("shapes", {})
    if set(shapes) != set(tensors):
        raise CheckpointError(f"{weights}: tensor names differ from {js_path}")
    for name, t in tensors.items():
        if list(t.shape) != list(shapes[name]):
            raise CheckpointError(
                f"{weights}: tensor {name!r} has shape {list(t.shape)}, JSON says {shapes[name]}"
            )
    return tensors, meta


def load_state_into(
    module: nn.Module, tensors: dict[str, torch.Tensor], source: str, prefix: str = ""
) -> None:
    """Load ``tensors[prefix + name]`` into every entry of ``module.state_dict()``, shapes checked."""
    own = module.state_dict()
    sub = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
    missing = sorted(set(own) - set(sub))
    extra = sorted(set(sub) - set(own))
    if missing or extra:
        raise CheckpointError(
            f"{source} does not fit the model: missing {missing[:5]}{'…' if len(missing) > 5 else ''}, "
            f"unexpected {extra[:5]}{'…' if len(extra) > 5 else ''}"
        )
    for name, value in own.items():
        if tuple(sub[name].shape) != tuple(value.shape):
            raise CheckpointError(
                f"{source}: {name!r} has shape {tuple(sub[name].shape)}, "
                f"the model expects {tuple(value.shape)}"
            )
    module.load_state_dict({k: sub[k].to(v.dtype) for k, v in own.items()}, strict=True)


def file_size(path: PathLike) -> int:
    """Bytes on disk of both files of a checkpoint."""
    return sum(p.stat().st_size for p in checkpoint_paths(path))
