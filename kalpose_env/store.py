"""The artefact store: every file KalPose writes to be loaded again goes through here.

An artefact ``NAME`` is a JSON *sidecar* ``NAME.json`` plus zero or more payload files beside it,
each named ``NAME<suffix>`` (``NAME.safetensors`` for network weights, ``NAME.zip`` for an SB3
model; a KF noise fit has no payload: it is all metadata). The sidecar holds::

    {"format": "kalpose-artifact", "format_version": 2, "kind": "edlkf",
     "files": {".safetensors": {"sha256": "…", "bytes": 123}},
     ...the writer's metadata (config, normalisation, training facts)...,
     "meta_sha256": "…"}

Guarantees, for every kind (EDLKF and COB checkpoints, RL models, KF fits):

* **Atomic.** Payloads are written first, the sidecar last, each through a temporary file and
  :func:`os.replace` (:mod:`kalpose_env.atomic`): a crash leaves the old artefact or a sidecar
  that does not match the new payload, never a half-written file that loads.
* **Everything hashed.** The sidecar records the SHA-256 of every payload *and* of its own content
  (``meta_sha256``, over the canonical JSON of every other key), so a flipped byte in the weights,
  a truncated zip, an edited number in the metadata (a NaN normalisation, a changed config) or a
  payload from another run is refused before anything is parsed.
* **Renamable.** Payload names are derived from the sidecar's own name, never stored: a pair
  renamed together (``a.json`` + ``a.safetensors`` → ``b.json`` + ``b.safetensors``) still loads.
* **Clear refusals.** Every failure is an :class:`ArtifactError` (a ``ValueError``) naming the
  file and what is wrong: missing, not JSON, another format or version, another kind, edited
  metadata, a payload missing, truncated or corrupt.

Format version 1 (the first round's checkpoints: weights hashed, metadata not) is refused with the
command that re-hashes a file the user trusts (:func:`upgrade_v1`).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from kalpose_env.atomic import atomic_write_bytes, atomic_write_text

FORMAT: Final[str] = "kalpose-artifact"
FORMAT_VERSION: Final[int] = 2
RESERVED: Final[frozenset[str]] = frozenset({"format", "format_version", "kind", "files", "meta_sha256"})
PAYLOAD_SUFFIXES: Final[tuple[str, ...]] = (".safetensors", ".zip", ".bin")
LEGACY_FORMATS: Final[frozenset[str]] = frozenset({"kalpose-checkpoint"})
PathLike = str | os.PathLike[str]


class ArtifactError(ValueError):
    """A stored artefact is missing, corrupt, truncated, edited, of another kind or version."""


@dataclass(frozen=True)
class Artifact:
    """One loaded, verified artefact: its sidecar path, kind, metadata and payload bytes."""

    path: Path
    kind: str
    meta: dict[str, Any]
    payloads: dict[str, bytes]

    def payload(self, suffix: str) -> bytes:
        """The bytes of payload ``suffix`` (e.g. ``".safetensors"``)."""
        if suffix not in self.payloads:
            raise ArtifactError(f"{self.path} has no {suffix} payload (it has {sorted(self.payloads)})")
        return self.payloads[suffix]

    def payload_path(self, suffix: str) -> Path:
        """Where payload ``suffix`` of this artefact lives."""
        return payload_path(self.path, suffix)


def sidecar_path(path: PathLike) -> Path:
    """``NAME.json`` for ``NAME``, ``NAME.json`` or ``NAME.<payload suffix>``."""
    p = Path(path)
    if p.suffix in (".json", *PAYLOAD_SUFFIXES):
        p = p.with_suffix("")
    return p.with_name(p.name + ".json")


def payload_path(path: PathLike, suffix: str) -> Path:
    """``NAME<suffix>`` beside the sidecar of ``path``."""
    js = sidecar_path(path)
    return js.with_name(js.name.removesuffix(".json") + suffix)


def canonical(obj: Any) -> bytes:
    """The bytes that are hashed: sorted keys, no spaces, NaN refused (JSON has none)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _check_finite(obj: Any, where: str) -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise ArtifactError(f"metadata value {where} is {obj}: artefacts store finite numbers only")
    if isinstance(obj, Mapping):
        for k, v in obj.items():
            _check_finite(v, f"{where}.{k}" if where else str(k))
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            _check_finite(v, f"{where}[{i}]")


def _plain(obj: Any) -> Any:
    """JSON-native copy of ``obj`` (tuples to lists, keys to str), so the hash survives a reload."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_plain(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy / torch scalars
        return obj.item()
    return obj


def write_artifact(
    path: PathLike, kind: str, meta: Mapping[str, Any], payloads: Mapping[str, bytes] | None = None
) -> Path:
    """Store an artefact: every payload ``NAME<suffix>`` first, then ``NAME.json``; returns the JSON path.

    ``meta`` is the writer's metadata (JSON-serialisable, finite numbers; keys other than the
    reserved ``format``, ``format_version``, ``kind``, ``files``, ``meta_sha256``).
    """
    js = sidecar_path(path)
    clash = sorted(RESERVED & set(meta))
    if clash:
        raise ValueError(f"artefact metadata may not use the reserved keys {clash}")
    plain = _plain(dict(meta))
    _check_finite(plain, "")
    files: dict[str, dict[str, Any]] = {}
    for suffix, data in (payloads or {}).items():
        if not suffix.startswith(".") or suffix == ".json":
            raise ValueError(f"payload suffix must start with '.' and not be .json: {suffix!r}")
        atomic_write_bytes(payload_path(js, suffix), data)
        files[suffix] = {"sha256": _sha(data), "bytes": len(data)}
    doc: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION, "kind": kind, "files": files}
    doc.update(plain)
    doc["meta_sha256"] = _sha(canonical(doc))
    atomic_write_text(js, json.dumps(doc, indent=2) + "\n")
    return js


def read_sidecar(path: PathLike) -> dict[str, Any]:
    """The verified sidecar document of ``path`` (format, version and ``meta_sha256`` checked)."""
    js = sidecar_path(path)
    if not js.is_file():
        raise ArtifactError(f"{js} not found")
    try:
        doc = json.loads(js.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ArtifactError(f"{js} is not valid JSON (truncated or corrupt?): {exc}") from exc
    if not isinstance(doc, dict):
        raise ArtifactError(f"{js} is not a KalPose artefact (a JSON object expected)")
    fmt, version = doc.get("format"), doc.get("format_version")
    if fmt in LEGACY_FORMATS or (fmt == FORMAT and version == 1):
        raise ArtifactError(
            f"{js} was written by an older KalPose (format version 1: its metadata is not hashed); "
            f"if you trust it, re-hash it with `python -m kalpose_env.store upgrade {js}`"
        )
    if fmt != FORMAT:
        raise ArtifactError(f"{js} is not a KalPose artefact (format {FORMAT!r} expected, found {fmt!r})")
    if version != FORMAT_VERSION:
        raise ArtifactError(
            f"{js} has artefact format version {version!r}; this KalPose reads version {FORMAT_VERSION}"
        )
    stored = doc.pop("meta_sha256", None)
    try:
        digest = _sha(canonical(doc))
    except ValueError as exc:  # a NaN / Infinity typed into the JSON
        raise ArtifactError(f"{js}: metadata holds a non-finite number ({exc})") from exc
    if digest != stored:
        raise ArtifactError(
            f"{js}: metadata does not match its hash (edited, truncated or corrupt): "
            f"SHA-256 {digest[:12]}… ≠ {str(stored)[:12]}…"
        )
    if not isinstance(doc.get("files"), dict) or not isinstance(doc.get("kind"), str):
        raise ArtifactError(f"{js}: malformed sidecar (no 'files' or 'kind')")
    return doc


def read_artifact(path: PathLike, kind: str | Sequence[str] | None = None) -> Artifact:
    """Load and verify the artefact at ``path``; ``kind`` (one or several) is checked if given."""
    js = sidecar_path(path)
    doc = read_sidecar(js)
    found = doc["kind"]
    if kind is not None:
        kinds = (kind,) if isinstance(kind, str) else tuple(kind)
        if found not in kinds:
            raise ArtifactError(f"{js} holds a {found!r} artefact, expected {' or '.join(map(repr, kinds))}")
    payloads: dict[str, bytes] = {}
    for suffix, info in doc["files"].items():
        p = payload_path(js, suffix)
        if not p.is_file():
            raise ArtifactError(f"{p} not found: it is the {suffix} payload that {js} describes")
        data = p.read_bytes()
        if len(data) != info.get("bytes"):
            raise ArtifactError(
                f"{p} has {len(data)} bytes, {js} says {info.get('bytes')}: "
                "truncated, corrupt or from another run"
            )
        digest = _sha(data)
        if digest != info.get("sha256"):
            raise ArtifactError(
                f"{p} does not match {js} (SHA-256 {digest[:12]}… ≠ {str(info.get('sha256'))[:12]}…): "
                "corrupt or from another run"
            )
        payloads[suffix] = data
    meta = {k: v for k, v in doc.items() if k not in RESERVED}
    return Artifact(js, found, meta, payloads)


def exists(path: PathLike) -> bool:
    """Whether the sidecar of ``path`` exists (its payloads are checked on load)."""
    return sidecar_path(path).is_file()


def upgrade_v1(path: PathLike, kind: str | None = None, payload_suffixes: Sequence[str] = ()) -> Path:
    """Re-write a trusted version-1 sidecar as version 2 (payload bytes untouched).

    A version-1 EDLKF/COB checkpoint (``format: kalpose-checkpoint``) records the SHA-256 of its
    weights; that hash is checked before re-writing. Other version-1 sidecars name their payloads
    with ``payload_suffixes``.
    """
    js = sidecar_path(path)
    doc = json.loads(js.read_text(encoding="utf-8"))
    if doc.get("format") == "kalpose-checkpoint":
        weights = js.with_name(str(doc.get("weights")))
        data = weights.read_bytes()
        if _sha(data) != doc.get("sha256"):
            raise ArtifactError(f"{weights} does not match {js}: not upgrading a corrupt checkpoint")
        meta = {
            k: v for k, v in doc.items() if k not in {"format", "format_version", "kind", "weights", "sha256"}
        }
        return write_artifact(js, kind or str(doc["kind"]), meta, {".safetensors": data})
    meta = {k: v for k, v in doc.items() if k not in RESERVED}
    payloads = {s: payload_path(js, s).read_bytes() for s in payload_suffixes}
    return write_artifact(js, kind or str(doc.get("kind", "unknown")), meta, payloads)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m kalpose_env.store upgrade PATH...``: re-hash trusted version-1 checkpoints."""
    p = argparse.ArgumentParser(prog="python -m kalpose_env.store", description=main.__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    u = sub.add_parser("upgrade", help="re-write version-1 EDLKF/COB checkpoints as version 2")
    u.add_argument("paths", nargs="+")
    ns = p.parse_args(argv)
    for path in ns.paths:
        print(upgrade_v1(path))  # the CLI prints; the library functions do not
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
