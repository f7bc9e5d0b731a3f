"""What a supervised run directory holds, and shipping its best checkpoints into ``agents/weights/``.

Per role ``ROLE`` (``RUN`` = ``--out``, default ``runs/train/SCENARIO``):

* ``RUN/ROLE.safetensors`` + ``.json`` — the best checkpoint by validation loss (an EDLKF or COB
  checkpoint that the agents load);
* ``RUN/ROLE.log.csv`` — :data:`LOG_FIELDS` per validation, rewritten atomically;
* ``RUN/ROLE.state.*`` — the resumable training state (:func:`save_state` / :func:`load_state`):
  weights, Adam moments and step counts, the iteration, the best so far and the log rows;
* ``RUN/ROLE.rankR.*`` — the final weights of rank ``R`` (only with ``dump_rank_weights``);
* ``RUN/summary.json`` — the run's arguments and per-role results.

All of it is written through :mod:`agents.checkpoint` (safetensors + checksummed JSON, never a
pickle) and :mod:`kalpose_env.atomic`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import torch
from torch import Tensor

from agents.checkpoint import CheckpointError, load_state_into, load_tensors, save_tensors
from agents.deepkalpose import WEIGHTS_DIR, load_cob, save_cob
from agents.edlkf import EDLKF, load_edlkf, save_edlkf
from kalpose_env.atomic import atomic_write_csv
from train.supervised.config import COB_ROLE

LOG_FIELDS: Final[tuple[str, ...]] = ("iteration", "train_loss", "val_loss", "best_val", "seconds")


@dataclass(frozen=True)
class RunDir:
    """The paths of one run directory (checkpoint stems without suffix, as :mod:`agents.checkpoint`
    takes them)."""

    root: Path

    def best(self, role: str) -> Path:
        """Stem of ``role``'s best checkpoint."""
        return self.root / role

    def state(self, role: str) -> Path:
        """Stem of ``role``'s resumable training state."""
        return self.root / f"{role}.state"

    def log(self, role: str) -> Path:
        """``role``'s validation log (CSV)."""
        return self.root / f"{role}.log.csv"

    def rank_weights(self, role: str, rank: int) -> Path:
        """Stem of rank ``rank``'s final weights of ``role``."""
        return self.root / f"{role}.rank{rank}"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    def write_log(self, role: str, rows: list[dict[str, float]]) -> Path:
        """Rewrite ``role``'s log with ``rows`` (atomically)."""
        return atomic_write_csv(self.log(role), LOG_FIELDS, rows)


def save_state(
    path: Path, model: EDLKF, opt: torch.optim.Optimizer, iteration: int, info: dict[str, Any]
) -> None:
    """The resumable training state: weights, Adam moments and step, iteration and log.

    A ``best_val`` of ``inf`` (no validation yet: a state saved, or a run stopped, before the first
    one) is stored as ``null``, since artefacts hold finite numbers only; :func:`load_state` reads
    it back as ``inf``."""
    info = dict(info)
    if "best_val" in info and not math.isfinite(float(info["best_val"])):
        info["best_val"] = None
    tensors: dict[str, Tensor] = {f"model.{k}": v for k, v in model.state_dict().items()}
    params = list(model.parameters())
    for i, p in enumerate(params):
        st = opt.state.get(p, {})
        for key in ("exp_avg", "exp_avg_sq"):
            if key in st:
                tensors[f"opt.{i}.{key}"] = st[key]
        if "step" in st:
            tensors[f"opt.{i}.step"] = torch.as_tensor(st["step"], dtype=torch.float32).reshape(1)
    save_tensors(
        path,
        tensors,
        "train-state",
        {
            "iteration": iteration,
            "config": model.config.to_dict(),
            "normalisation": model.norm.to_dict(),
            **info,
        },
    )


def load_state(path: Path, model: EDLKF, opt: torch.optim.Optimizer) -> dict[str, Any]:
    """Restore what :func:`save_state` wrote into ``model`` and ``opt``; returns the meta."""
    tensors, meta = load_tensors(path, kind="train-state")
    if "best_val" in meta and meta["best_val"] is None:
        meta["best_val"] = math.inf
    if meta.get("config") != model.config.to_dict():
        raise CheckpointError(f"{path}: saved with another EDLKF config; cannot resume")
    load_state_into(model, {k: v for k, v in tensors.items() if k.startswith("model.")}, str(path), "model.")
    for i, p in enumerate(model.parameters()):
        if f"opt.{i}.step" in tensors:
            opt.state[p] = {
                "step": tensors[f"opt.{i}.step"][0].clone(),
                "exp_avg": tensors[f"opt.{i}.exp_avg"].clone(),
                "exp_avg_sq": tensors[f"opt.{i}.exp_avg_sq"].clone(),
            }
    return meta


def ship_weights(
    run_dir: str | Path, scenario: str, roles: Sequence[str], dest: Path = WEIGHTS_DIR
) -> list[Path]:
    """Copy the best checkpoints of ``run_dir`` to ``dest/SCENARIO_ROLE.*`` (re-verified)."""
    run = RunDir(Path(run_dir))
    written = []
    for role in roles:
        if role == COB_ROLE:
            cob, meta = load_cob(run.best(role))
            meta_keep = {k: v for k, v in meta.items() if k in ("iteration", "val_loss", "training")}
            written.append(
                save_cob(dest / f"{scenario}_{role}", cob, role=role, scenario=scenario, **meta_keep)
            )
        else:
            model, meta = load_edlkf(run.best(role))
            meta_keep = {
                k: v for k, v in meta.items() if k in ("iteration", "val_loss", "direction", "training")
            }
            written.append(
                save_edlkf(dest / f"{scenario}_{role}", model, role=role, scenario=scenario, **meta_keep)
            )
    return written
