"""Every stored artefact kind keeps the same promise (kalpose_env.store): a flipped byte, a truncated
file or an edited sidecar is refused with an error naming the file; a pair renamed together loads."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from agents.deepkalpose.cob import load_cob
from agents.deepkalpose.shipped import WEIGHTS_DIR
from agents.edlkf.checkpoints import load_edlkf
from agents.kalman.params import PARAMS_PATH, read_params
from agents.rl_tuned.agent import load_rl_agent
from agents.rl_tuned.policies import MODELS_DIR
from kalpose_env.store import ArtifactError


def _copy(src_json: Path, dest: Path, name: str, suffixes: tuple[str, ...]) -> Path:
    stem = src_json.with_suffix("")
    for s in (".json", *suffixes):
        shutil.copy(stem.with_name(stem.name + s), dest / f"{name}{s}")
    return dest / f"{name}.json"


def _rl(algo: str) -> Callable[[Path], Any]:
    def load(js: Path) -> Any:
        scenario = js.stem.removeprefix(f"{algo}-")
        return load_rl_agent(algo, scenario, model_dir=js.parent)

    return load


# (source sidecar, payload suffixes, loader, name the copy must have for its loader)
KINDS: dict[str, tuple[Path, tuple[str, ...], Callable[[Path], Any], str]] = {
    "edlkf": (WEIGHTS_DIR / "synthetic-mono_forward.json", (".safetensors",), load_edlkf, "net"),
    "cob": (WEIGHTS_DIR / "synthetic-mono_cob.json", (".safetensors",), load_cob, "cob"),
    # an RL model's name records its algorithm and scenario (a renamed one is refused): copied as is
    "sb3": (MODELS_DIR / "ppo-synthetic-mono.json", (".zip",), _rl("ppo"), "ppo-synthetic-mono"),
    "torchrl": (
        MODELS_DIR / "torchrl-ppo-synthetic-mono.json",
        (".safetensors",),
        _rl("torchrl-ppo"),
        "torchrl-ppo-synthetic-mono",
    ),
    "kf-fits": (PARAMS_PATH, (), read_params, "fits"),
}


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_renamed_copy_loads(kind: str, tmp_path: Path) -> None:
    src, suffixes, load, name = KINDS[kind]
    load(_copy(src, tmp_path, name, suffixes))


@pytest.mark.parametrize("kind", sorted(KINDS))
@pytest.mark.parametrize("damage", ["flip", "truncate", "edit-json", "truncate-json"])
def test_damage_is_refused_naming_the_file(kind: str, damage: str, tmp_path: Path) -> None:
    src, suffixes, load, name = KINDS[kind]
    js = _copy(src, tmp_path, name, suffixes)
    if damage in ("flip", "truncate"):
        if not suffixes:
            pytest.skip("a KF fits file has no payload")
        p = tmp_path / f"{name}{suffixes[0]}"
        data = bytearray(p.read_bytes())
        if damage == "flip":
            data[len(data) // 2] ^= 0x10
        else:
            data = data[: len(data) - 100]
        p.write_bytes(bytes(data))
        where = p.name
    elif damage == "edit-json":
        doc = json.loads(js.read_text())
        key = next(k for k in doc if k not in ("format", "format_version", "kind", "files", "meta_sha256"))
        doc[key] = "edited"
        js.write_text(json.dumps(doc))
        where = js.name
    else:
        js.write_text(js.read_text()[:50])
        where = js.name
    with pytest.raises(ArtifactError, match=where.replace(".", r"\.")):
        load(js)
