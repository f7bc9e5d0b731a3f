"""Checkpoints: safetensors weights plus a JSON sidecar, stored through :mod:`kalpose_env.store`.

A checkpoint ``NAME`` is two files side by side:

* ``NAME.safetensors`` — the tensors (no pickle anywhere: loading never runs code);
* ``NAME.json`` — the store's sidecar (format, version, kind, SHA-256 of the weights and of the
  metadata) plus ``shapes``, ``dtypes`` and whatever the writer adds (the network ``config``, the
  ``normalisation``, training facts).

The store writes the weights first and the JSON last, atomically, and hashes both, so a crash
between the two writes, a truncated or corrupt weights file, a weights file from another run or an
edited JSON (a NaN normalisation, a changed config) is refused by :func:`load_tensors` as a
:class:`CheckpointError` naming the file and what is wrong. Loading then checks the tensor names
and every shape against the JSON, and :func:`load_state_into` checks them once more against the
module they are loaded into. A pair renamed together still loads (the weights' name is derived
from the JSON's).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Final

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save
from torch import nn

from kalpose_env import store
from kalpose_env.store import ArtifactError

FORMAT_VERSION: Final[int] = store.FORMAT_VERSION
WEIGHTS: Final[str] = ".safetensors"
PathLike = str | os.PathLike[str]


class CheckpointError(ArtifactError):
    """A checkpoint is missing, corrupt, truncated, of another version or does not fit the model."""


def checkpoint_paths(path: PathLike) -> tuple[Path, Path]:
    """``(NAME.safetensors, NAME.json)`` for ``NAME``, ``NAME.json`` or ``NAME.safetensors``."""
    return store.payload_path(path, WEIGHTS), store.sidecar_path(path)


def exists(path: PathLike) -> bool:
    """Whether both files of checkpoint ``path`` exist."""
    st, js = checkpoint_paths(path)
    return st.is_file() and js.is_file()


def save_tensors(path: PathLike, tensors: dict[str, torch.Tensor], kind: str, meta: dict[str, Any]) -> Path:
    """Write checkpoint ``path`` (weights, then JSON); returns the JSON path."""
    clean = {k: v.detach().to("cpu").contiguous() for k, v in tensors.items()}
    data = st_save(clean, metadata={"kind": kind})
    doc: dict[str, Any] = {
        "shapes": {k: list(v.shape) for k, v in clean.items()},
        "dtypes": {k: str(v.dtype).removeprefix("torch.") for k, v in clean.items()},
        **meta,
    }
    return store.write_artifact(path, kind, doc, {WEIGHTS: data})


def read_meta(path: PathLike) -> dict[str, Any]:
    """The verified JSON half of a checkpoint (with ``kind`` and ``format_version``)."""
    try:
        doc = store.read_sidecar(path)
    except ArtifactError as exc:
        raise CheckpointError(f"checkpoint {exc}") from exc
    return doc


def load_tensors(path: PathLike, kind: str | None = None) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read checkpoint ``path``: ``(tensors, meta)``, everything verified (see the module doc)."""
    try:
        art = store.read_artifact(path, kind)
        data = art.payload(WEIGHTS)
    except ArtifactError as exc:
        raise CheckpointError(f"checkpoint {exc}") from exc
    weights = art.payload_path(WEIGHTS)
    try:
        tensors = st_load(data)
    except (SafetensorError, ValueError, RuntimeError) as exc:  # pragma: no cover - hash guards this
        raise CheckpointError(f"cannot parse safetensors file {weights}: {exc}") from exc
    meta = {"kind": art.kind, "format_version": FORMAT_VERSION, **art.meta}
    shapes = meta.get("shapes", {})
    if set(shapes) != set(tensors):
        raise CheckpointError(f"{weights}: tensor names differ from {art.path}")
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
