"""Where the shipped EDLKF / COB weights live, which training seeds are shipped, and what
training them cost (read from the logs beside the checkpoints).

Layout: training seed 0 in ``agents/weights/SCENARIO_ROLE.{json,safetensors,log.csv}``, seed k in
``agents/weights/seedK/``; a training-run directory (``kalpose train --out DIR``) holds
``ROLE.json`` or ``SCENARIO_ROLE.json``. :func:`role_path` resolves either.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

from agents.checkpoint import CheckpointError, exists, load_tensors

WEIGHTS_DIR: Final[Path] = Path(__file__).resolve().parent.parent / "weights"
#: Roles of the networks a scenario's weight set can hold.
ROLES: Final[tuple[str, ...]] = (
    "forward",
    "backward",
    "online",
    "online-v2",
    "forward-no-stfem",
    "backward-no-stfem",
    "cob",
)


def seed_dir(train_seed: int) -> Path:
    """Shipped weights of training seed 0 live in ``agents/weights/``, seed k in ``weights/seedK/``."""
    return WEIGHTS_DIR if train_seed == 0 else WEIGHTS_DIR / f"seed{train_seed}"


def shipped_seeds(scenario: str | None, roles: Sequence[str]) -> list[int]:
    """Training seeds with shipped weights for every one of ``roles`` of ``scenario``."""
    if scenario is None:
        return []
    seeds = [0, *sorted(int(p.name[4:]) for p in WEIGHTS_DIR.glob("seed*") if p.name[4:].isdigit())]
    return [s for s in seeds if all(exists(seed_dir(s) / f"{scenario}_{r}") for r in roles)]


def role_path(role: str, scenario: str | None, checkpoint: str | Path | None, train_seed: int = 0) -> Path:
    """Where the checkpoint of ``role`` lives.

    ``checkpoint`` may be a training-run directory (``DIR/ROLE.json`` or ``DIR/SCENARIO_ROLE.json``)
    or, for a single network, that checkpoint itself; otherwise the shipped
    ``agents/weights/SCENARIO_ROLE.json`` (training seed 0) or ``agents/weights/seedK/...``.
    """
    if checkpoint is not None:
        c = Path(checkpoint)
        if c.is_dir():
            for cand in (c / role, c / f"{scenario}_{role}"):
                if exists(cand):
                    return cand
            raise CheckpointError(
                f"no checkpoint for {role!r} in {c} (expected {role}.json/.safetensors); train it with "
                f"`kalpose train --scenario {scenario or 'SCENARIO'} --roles {role} --out {c}`"
            )
        return c
    if scenario is None:
        raise CheckpointError(
            "EDLKF agents need scenario=... (shipped weights) or a training run: checkpoint=RUN "
            "(make_agent), --weights RUN (kalpose compare / debug / smooth)"
        )
    p = seed_dir(train_seed) / f"{scenario}_{role}"
    if not exists(p):
        raise CheckpointError(
            f"no shipped {role!r} weights for scenario {scenario!r}, training seed {train_seed} "
            f"({p}.json); make them with "
            f"`kalpose train --scenario {scenario} --roles {role} --ship`, or load a training run: "
            "`--weights RUN` (kalpose compare / debug / smooth), checkpoint=RUN (make_agent)"
        )
    return p


#: Batch size and window length of the paper recipe, which the shipped weights were trained with
#: (checkpoints written since record their own under ``meta["training"]``).
RECIPE_BATCH: Final[int] = 128
RECIPE_WINDOW: Final[int] = 20


def training_cost(paths: Sequence[Path]) -> dict[str, Any]:
    """Training wall time, supervised frames and RL environment steps of the networks of
    ``paths`` (checkpoint stems).

    Read from each checkpoint's ``.log.csv`` beside it (``SCENARIO_ROLE.log.csv`` shipped,
    ``ROLE.log.csv`` in a run directory): its last row's ``iteration`` and ``seconds``.
    ``frames`` = iterations × batch × T (every iteration runs a batch of T-frame windows);
    ``env_steps`` = the environment steps of RL fine-tuning (whose supervised start is included
    as a part of its own). Sums over the networks; ``wall_s`` is None when a log lacks
    ``seconds``; ``parts`` gives each network's own figures.
    """
    parts: dict[str, dict[str, Any]] = {}
    for p in paths:
        log = p.parent / f"{p.name}.log.csv"
        if not log.is_file():
            parts[p.name] = {"iterations": None, "frames": None, "env_steps": 0, "wall_s": None}
            continue
        with log.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
        last = rows[-1] if rows else {}
        _, meta = load_tensors(p)
        train = meta.get("training", {}) if isinstance(meta.get("training"), dict) else {}
        its = int(float(last.get("iteration") or 0))
        secs = last.get("seconds")
        wall = float(secs) if secs else None
        if train.get("kind") == "rl-finetune":
            # RL fine-tuning logs environment steps in the iteration column; the supervised
            # network it started from is part of its cost.
            src = seed_dir(int(train.get("from_seed", 0))) / str(train["from"])
            base = training_cost([src])
            parts.update(base["parts"])
            parts[p.name] = {"iterations": None, "frames": 0, "env_steps": its, "wall_s": wall}
            continue
        frames = its * int(train.get("batch_size", RECIPE_BATCH)) * int(train.get("window", RECIPE_WINDOW))
        parts[p.name] = {"iterations": its, "frames": frames, "env_steps": 0, "wall_s": wall}

    def total(key: str) -> Any:
        vals = [v[key] for v in parts.values()]
        return None if any(x is None for x in vals) else sum(vals)

    wall_total = total("wall_s")
    return {
        "wall_s": None if wall_total is None else float(wall_total),
        "frames": total("frames"),
        "env_steps": total("env_steps"),
        "parts": parts,
    }


def shipped_scenarios() -> list[str]:
    """Scenarios with shipped forward weights."""
    return sorted(p.name.removesuffix("_forward.json") for p in WEIGHTS_DIR.glob("*_forward.json"))
