"""The agent factories of the EDLKF family: which networks each registered name loads, and from
where (registered on import). The table of names is in :mod:`agents.deepkalpose`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

from agents.base import Agent, Direction, register_agent
from agents.checkpoint import CheckpointError
from agents.deepkalpose.agent import DeepKalPoseAgent, EDLKFAgent, LoggedTraining
from agents.deepkalpose.cob import LearnedCOB, load_cob
from agents.deepkalpose.shipped import role_path, shipped_seeds
from agents.edlkf.checkpoints import load_edlkf
from agents.edlkf.network import EDLKF


def check_role(role: str, model: EDLKF, meta: dict[str, Any], path: Path) -> None:
    """Refuse a checkpoint that is not a network of ``role``: its recorded ``direction``, its
    STFEM switch and its context must be the role's (``online``, ``online-v2``: forward, causal;
    ``*-no-stfem``: without STFEM; the rest: with STFEM, window context). A fine-tuned
    ``forward-rl`` network is a ``forward`` one, so the two may stand in for each other."""
    want = {
        "direction": "backward" if role.startswith("backward") else "forward",
        "use_stfem": not role.endswith("-no-stfem"),
        "context": "causal" if role.startswith("online") else "window",
    }
    have = {
        "direction": meta.get("direction", want["direction"]),
        "use_stfem": model.config.use_stfem,
        "context": model.config.context,
    }
    wrong = [f"{k}={have[k]!r} (a {role!r} network has {want[k]!r})" for k in want if have[k] != want[k]]
    if wrong:
        recorded = f" (recorded role {meta['role']!r})" if "role" in meta else ""
        raise CheckpointError(f"{path}{recorded} is not a {role!r} EDLKF: {'; '.join(wrong)}")


def check_scenario(meta: dict[str, Any], scenario: str | None, path: Path) -> None:
    """Refuse a checkpoint whose recorded ``scenario`` is not the one it is loaded for (a network
    trained on another detector's noise, with its normalisation, would score without a word)."""
    have = meta.get("scenario")
    if scenario is not None and have is not None and have != scenario:
        raise CheckpointError(
            f"{path} was trained on scenario {have!r}, but is loaded for {scenario!r}: load it with "
            f"scenario={have!r} (--scenario {have}), or train one for {scenario!r} (kalpose train "
            f"--scenario {scenario})"
        )


#: The window T every shipped EDLKF network was trained on (the paper's; ``kalpose train``'s default,
#: docs/training.md), for shipped checkpoints written before ``training.window`` was recorded.
SHIPPED_WINDOW = 20


def _load(role: str, scenario: str | None, checkpoint: str | Path | None, train_seed: int = 0) -> EDLKF:
    path = role_path(role, scenario, checkpoint, train_seed)
    model, meta = load_edlkf(path)
    check_role(role, model, meta, path)
    check_scenario(meta, scenario, path)
    window = (meta.get("training") or {}).get("window")
    # the window T it was trained on (its checkpoint's training.window), read by _with_seeds
    setattr(model, "trained_window", int(window) if isinstance(window, int) else None)  # noqa: B010
    return model


def _with_seeds(
    agent: LoggedTraining,
    scenario: str | None,
    checkpoint: Any,
    roles: Sequence[str],
    seed: int,
    models: Sequence[EDLKF] = (),
) -> Agent:
    """Record which training seed this is, which seeds are shipped (for mean ± std tables) and
    which checkpoints' logs tell what training cost (:func:`~agents.deepkalpose.shipped.training_cost`)."""
    agent.train_seed = seed
    agent.train_seeds = [] if checkpoint is not None else shipped_seeds(scenario, roles)
    # the window T the networks were trained on: kalpose smooth / compare refuse another --window
    window = next((w for w in (getattr(m, "trained_window", None) for m in models) if w), None)
    if window is None and checkpoint is None and models:  # shipped weights older than the record
        window = SHIPPED_WINDOW
    setattr(agent, "trained_window", window)  # noqa: B010
    agent.cost_paths = [role_path(r, scenario, checkpoint, seed) for r in roles]
    return agent


def _single(role: str, branch: Direction) -> Any:
    def factory(
        scenario: str | None = None, checkpoint: str | Path | None = None, train_seed: int = 0, **_: Any
    ) -> Agent:  # train=, model=, seed= are accepted and unused: the weights are trained offline
        path = role_path(role, scenario, checkpoint, train_seed)
        model = _load(role, scenario, checkpoint, train_seed)
        return _with_seeds(
            EDLKFAgent(model, branch, source=str(path)), scenario, checkpoint, [role], train_seed, [model]
        )

    return factory


def _pair(suffix: str, learned: bool) -> Any:
    def factory(
        scenario: str | None = None, checkpoint: str | Path | None = None, train_seed: int = 0, **_: Any
    ) -> Agent:
        roles = ["forward" + suffix, "backward" + suffix] + (["cob" + suffix] if learned else [])
        fwd = _load(roles[0], scenario, checkpoint, train_seed)
        bwd = _load(roles[1], scenario, checkpoint, train_seed)
        cob: LearnedCOB | None = None
        if learned:
            cob_path = role_path(roles[2], scenario, checkpoint, train_seed)
            cob, cob_meta = load_cob(cob_path)
            check_scenario(cob_meta, scenario, cob_path)
        return _with_seeds(
            DeepKalPoseAgent(fwd, bwd, cob), scenario, checkpoint, roles, train_seed, [fwd, bwd]
        )

    return factory


AGENTS: Final[dict[str, Any]] = {
    "edlkf-forward": _single("forward", "forward"),
    "edlkf-backward": _single("backward", "backward"),
    "edlkf-online": _single("online", "forward"),
    # the online network trained with the improved recipe (kalpose train --recipe improved)
    "edlkf-online-v2": _single("online-v2", "forward"),
    "edlkf-forward-no-stfem": _single("forward-no-stfem", "forward"),
    "edlkf-backward-no-stfem": _single("backward-no-stfem", "backward"),
    "deepkalpose": _pair("", learned=False),
    "deepkalpose-learned-cob": _pair("", learned=True),
    "deepkalpose-no-stfem": _pair("-no-stfem", learned=False),
    # supervised weights fine-tuned with torchrl PPO (train/rl_finetune.py), empirical COB
    "edlkf-forward-rl": _single("forward-rl", "forward"),
    "edlkf-backward-rl": _single("backward-rl", "backward"),
    "deepkalpose-rl": _pair("-rl", learned=False),
    # the same fine-tuning on a hit-or-miss reward (kalpose finetune-rl --reward iou3d|acc)
    **{
        name: factory
        for reward in ("iou3d", "acc")
        for name, factory in (
            (f"edlkf-forward-rl-{reward}", _single(f"forward-rl-{reward}", "forward")),
            (f"edlkf-backward-rl-{reward}", _single(f"backward-rl-{reward}", "backward")),
            (f"deepkalpose-rl-{reward}", _pair(f"-rl-{reward}", learned=False)),
        )
    },
}
for _name, _factory in AGENTS.items():
    register_agent(_name, _factory)
