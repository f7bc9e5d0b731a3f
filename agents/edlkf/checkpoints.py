"""EDLKF checkpoints: write a network with its config and normalisation, read it back in eval mode.

A checkpoint is ``PATH.safetensors`` (the weights) + ``PATH.json`` (kind ``"edlkf"``, the
:class:`~agents.edlkf.config.EDLKFConfig`, the :class:`~agents.edlkf.config.Normalisation` and any
metadata), written atomically by :mod:`agents.checkpoint`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Final

from agents.checkpoint import CheckpointError, load_state_into, load_tensors, save_tensors
from agents.edlkf.config import EDLKFConfig, Normalisation
from agents.edlkf.network import EDLKF

EDLKF_KIND: Final[str] = "edlkf"


def save_edlkf(path: str | Path, model: EDLKF, **meta: Any) -> Path:
    """Write ``model`` as checkpoint ``path`` (``.safetensors`` + ``.json``, atomically)."""
    return save_tensors(
        path,
        dict(model.state_dict()),
        EDLKF_KIND,
        {"config": model.config.to_dict(), "normalisation": model.norm.to_dict(), **meta},
    )


def load_edlkf(path: str | Path) -> tuple[EDLKF, dict[str, Any]]:
    """Read an EDLKF checkpoint: ``(model in eval mode, meta)``; errors are :class:`CheckpointError`."""
    tensors, meta = load_tensors(path, kind=EDLKF_KIND)
    try:
        cfg = EDLKFConfig.from_dict(dict(meta["config"]))
        norm = Normalisation.from_dict(dict(meta["normalisation"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad config or normalisation in the JSON: {exc}") from exc
    model = EDLKF(cfg, norm)
    load_state_into(model, tensors, str(path))
    model.eval()
    return model, meta
