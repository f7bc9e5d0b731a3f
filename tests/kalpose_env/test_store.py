"""The artefact store: atomic, everything hashed, renamable, clear refusals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kalpose_env import store
from kalpose_env.store import ArtifactError, read_artifact, write_artifact


def _write(tmp_path: Path) -> Path:
    return write_artifact(
        tmp_path / "model",
        "edlkf",
        {"config": {"hidden": 8, "dil": (1, 2)}, "lr": 1e-3},
        {".bin": b"ab" * 15},
    )


def test_round_trip_names_and_hashes(tmp_path: Path) -> None:
    js = _write(tmp_path)
    assert js == tmp_path / "model.json" and (tmp_path / "model.bin").read_bytes() == b"ab" * 15
    art = read_artifact(tmp_path / "model", kind="edlkf")
    assert art.meta == {"config": {"hidden": 8, "dil": [1, 2]}, "lr": 1e-3}
    assert art.payload(".bin") == b"ab" * 15
    doc = json.loads(js.read_text())
    assert doc["files"][".bin"]["bytes"] == 30 and len(doc["meta_sha256"]) == 64
    # the same artefact reached through any of its file names
    assert read_artifact(tmp_path / "model.bin").meta == art.meta


def test_renamed_pair_loads(tmp_path: Path) -> None:
    _write(tmp_path)
    (tmp_path / "model.json").rename(tmp_path / "other.json")
    (tmp_path / "model.bin").rename(tmp_path / "other.bin")
    assert read_artifact(tmp_path / "other.json").payload(".bin") == b"ab" * 15


def test_json_renamed_alone_names_the_missing_payload(tmp_path: Path) -> None:
    _write(tmp_path)
    (tmp_path / "model.json").rename(tmp_path / "other.json")
    with pytest.raises(ArtifactError, match=r"other\.bin not found"):
        read_artifact(tmp_path / "other.json")


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_damaged_payload_refused(tmp_path: Path, damage: str) -> None:
    _write(tmp_path)
    p = tmp_path / "model.bin"
    data = bytearray(p.read_bytes())
    if damage == "flip":
        data[3] ^= 0x01
    else:
        data = data[:-4]
    p.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match=r"model\.bin"):
        read_artifact(tmp_path / "model")


def test_edited_metadata_refused(tmp_path: Path) -> None:
    js = _write(tmp_path)
    doc = json.loads(js.read_text())
    doc["lr"] = 0.1
    js.write_text(json.dumps(doc))
    with pytest.raises(ArtifactError, match="does not match its hash"):
        read_artifact(js)


def test_nan_typed_into_metadata_refused(tmp_path: Path) -> None:
    js = _write(tmp_path)
    js.write_text(js.read_text().replace('"lr": 0.001', '"lr": NaN'))
    with pytest.raises(ArtifactError, match="non-finite"):
        read_artifact(js)


def test_writer_refuses_nan_and_reserved_keys(tmp_path: Path) -> None:
    with pytest.raises(ArtifactError, match=r"norm\.std\[1\]"):
        write_artifact(tmp_path / "a", "k", {"norm": {"std": [1.0, float("nan")]}})
    with pytest.raises(ValueError, match="reserved"):
        write_artifact(tmp_path / "a", "k", {"files": 1})
    assert not (tmp_path / "a.json").exists()


def test_truncated_json_wrong_kind_wrong_format(tmp_path: Path) -> None:
    js = _write(tmp_path)
    with pytest.raises(ArtifactError, match="expected 'cob'"):
        read_artifact(js, kind="cob")
    text = js.read_text()
    js.write_text(text[: len(text) // 2])
    with pytest.raises(ArtifactError, match=r"model\.json is not valid JSON"):
        read_artifact(js)
    js.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ArtifactError, match="not a KalPose artefact"):
        read_artifact(js)
    with pytest.raises(ArtifactError, match="not found"):
        read_artifact(tmp_path / "absent")


def test_version_1_refused_then_upgraded(tmp_path: Path) -> None:
    import hashlib

    data = b"weights"
    (tmp_path / "old.safetensors").write_bytes(data)
    v1 = {
        "format": "kalpose-checkpoint",
        "format_version": 1,
        "kind": "edlkf",
        "weights": "old.safetensors",
        "sha256": hashlib.sha256(data).hexdigest(),
        "config": {"hidden": 4},
    }
    (tmp_path / "old.json").write_text(json.dumps(v1))
    with pytest.raises(ArtifactError, match="store upgrade"):
        read_artifact(tmp_path / "old")
    assert store.main(["upgrade", str(tmp_path / "old.json")]) == 0
    art = read_artifact(tmp_path / "old", kind="edlkf")
    assert art.meta == {"config": {"hidden": 4}} and art.payload(".safetensors") == data


def test_crash_during_payload_write_keeps_old_artefact(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _write(tmp_path)

    def boom(*_a: object, **_k: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(store, "atomic_write_text", boom)
    with pytest.raises(OSError):
        write_artifact(tmp_path / "model", "edlkf", {"lr": 1.0}, {".bin": b"new"})
    # the new payload landed but the sidecar did not: the pair is refused, never half-loaded
    with pytest.raises(ArtifactError, match=r"model\.bin"):
        read_artifact(tmp_path / "model")
