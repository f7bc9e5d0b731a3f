"""What a supervised training run is asked to do: :class:`TrainArgs`, the roles, their configs and seeds.

A *role* is one network of DeepKalPose: an EDLKF trained on windows in one direction with its own
config switches (:data:`ROLE_SPECS`), or the learned COB (:data:`COB_ROLE`) trained on two frozen
EDLKFs. Every role draws its weight init and batch order from its own seed, a pure function of
``--seed`` and the role (:func:`role_seed`), so roles trained in parallel processes get the numbers
they would get one after another.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from agents.edlkf import EDLKFConfig


@dataclass(frozen=True)
class RoleSpec:
    """How a role is trained: the direction of its windows and its EDLKF config overrides."""

    direction: str
    overrides: tuple[tuple[str, Any], ...] = ()


ROLE_SPECS: Final[dict[str, RoleSpec]] = {
    "forward": RoleSpec("forward"),
    "backward": RoleSpec("backward"),
    "online": RoleSpec("forward", (("context", "causal"),)),
    "forward-no-stfem": RoleSpec("forward", (("use_stfem", False),)),
    "backward-no-stfem": RoleSpec("backward", (("use_stfem", False),)),
    # the online network trained with the improved recipe (``--recipe improved``): agent edlkf-online-v2
    "online-v2": RoleSpec("forward", (("context", "causal"),)),
}
COB_ROLE: Final[str] = "cob"
#: The paper's networks: what ``--roles all`` trains (their order fixes :func:`role_seed`).
ALL_ROLES: Final[tuple[str, ...]] = (
    "forward",
    "backward",
    "online",
    "forward-no-stfem",
    "backward-no-stfem",
    COB_ROLE,
)
#: Roles added since the paper (trained when named): after :data:`ALL_ROLES`, so those keep their seeds.
EXTRA_ROLES: Final[tuple[str, ...]] = tuple(r for r in ROLE_SPECS if r not in ALL_ROLES)
#: Every role ``--roles`` accepts.
KNOWN_ROLES: Final[tuple[str, ...]] = (*ALL_ROLES, *EXTRA_ROLES)
DEFAULT_ROLES: Final[tuple[str, ...]] = ("forward", "backward", COB_ROLE)
#: What the training loss averages over (:attr:`TrainArgs.loss_frames`).
LOSS_FRAMES: Final[tuple[str, ...]] = ("all", "detected")
#: Training losses (:attr:`TrainArgs.loss`), learning-rate schedules and model selections.
LOSSES: Final[tuple[str, ...]] = ("paper", "mse", "yaw-l1")
LR_SCHEDULES: Final[tuple[str, ...]] = ("constant", "cosine")
SELECTIONS: Final[tuple[str, ...]] = ("val-loss", "val-mse", "last")
COB_DATA: Final[tuple[str, ...]] = ("train", "fresh")

#: The recipes of ``kalpose train --recipe``: the TrainArgs fields each sets (``edlkf``: EDLKF config
#: overrides, under any ``--set``). ``paper`` is the dataclass defaults; ``improved`` the fixes of
#: issue #11 (benchmarks/edlkf_recipe_ablation.py switches each off alone). Measured there on
#: linear-gaussian subval (online-v2, 1000 iterations, seeds 0-2; gap to kf-true: improved
#: +0.19 dB, paper +0.47): off alone, fresh data costs +0.26, the first-measurement init +0.24, the
#: lr schedule +0.18, the MSE loss/selection +0.05 and the gain bound +0.01, every seed; the diagonal
#: gain did not help there (full bounded gain 0.06 dB better) and is kept for the leak of position
#: innovations into yaw on the mono detectors (issue #11, finding 2), not measured on linear-gaussian.
#: ``cob_data="fresh"`` (the out-of-sample COB) is measured by benchmarks/cob_out_of_fold.py.
RECIPES: Final[dict[str, dict[str, Any]]] = {
    "paper": {},
    "improved": {
        "iterations": 5000,
        "lr": 2e-3,
        "lr_schedule": "cosine",
        "warmup": 200,
        "lr_final": 0.01,
        "fresh_data": 8,
        "select": "val-mse",
        "loss": "mse",
        "cob_data": "fresh",
        "edlkf": (("init", "first"), ("gain", "diagonal"), ("gain_bound", 1.0)),
    },
}


@dataclass(frozen=True)
class TrainArgs:
    """Arguments of ``kalpose train`` (defaults: the paper's recipe)."""

    scenario: str = "kitti-mono"
    """Scenario whose ``subtrain`` windows are used (synthetic-mono, kitti-mono, linear-gaussian…)."""
    roles: tuple[str, ...] = DEFAULT_ROLES
    """Networks to train, in order; ``cob`` needs ``forward`` and ``backward`` (trained or in out)."""
    iterations: int = 4000
    """Optimiser steps per EDLKF (paper: 4000)."""
    batch_size: int = 128
    """Windows per step over all ranks (paper: 128)."""
    lr: float = 1e-3
    """Adam learning rate (paper)."""
    weight_decay: float = 1e-5
    """Adam weight decay (paper)."""
    clip: float = 1.0
    """Gradient-norm clipping threshold."""
    window: int = 20
    """Frames per window T (paper: 20)."""
    val_fraction: float = 0.15
    """Fraction of subtrain tracks held out for validation."""
    val_every: int = 200
    """Validate (and maybe save the best checkpoint) every this many iterations."""
    save_every: int = 500
    """Write the resumable training state every this many iterations."""
    seed: int = 0
    """Seeds weight init, batch order and the validation split."""
    data_seed: int = 0
    """Seed of the windows dataset (scenes, detector noise)."""
    out: str | None = None
    """Run directory (default ``runs/train/SCENARIO``)."""
    resume: bool = False
    """Continue every role from its ``ROLE.state`` checkpoint if present."""
    stop_after: int | None = None
    """Stop after this iteration (after saving the state): simulates an interruption."""
    jobs: int = 1
    """Roles trained in parallel processes (ignored under torchrun)."""
    threads: int = 1
    """Torch threads per process (≤ 2 on these machines)."""
    edlkf: tuple[tuple[str, Any], ...] = ()
    """EDLKF config overrides for every role (``--set init=first`` …)."""
    cob_iterations: int = 2000
    """Optimiser steps of the learned COB."""
    cob_per: str = "frame"
    """Learned COB granularity: ``frame`` or ``window``."""
    cob_data: str = "train"
    """What the learned COB is trained on: ``train`` (paper: the branches' estimates of their own
    training windows, in-sample, so the branches look better there than they will on new data) or
    ``fresh`` (their estimates of a fresh draw of the training windows that no branch was trained
    on: new tracks on linear-gaussian, the same tracks measured afresh by a simulated detector;
    :data:`train.supervised.cob.COB_DRAW`). A file detector has no fresh draw."""
    ship: bool = False
    """Copy the best checkpoints to ``agents/weights/SCENARIO_ROLE.*`` at the end."""
    progress: bool = True
    """Show progress bars (rank 0)."""
    max_windows: int | None = None
    """Use only this many training windows (tests, quick looks)."""
    n_tracks: int | None = None
    """linear-gaussian: tracks per split (default of the source: 2000)."""
    dump_rank_weights: bool = False
    """Every rank writes its final weights to ``ROLE.rankR`` (the DDP test)."""
    detections: str | None = None
    """Directory of KITTI tracking result files (``NNNN.txt``) the ``file`` detector reads:
    required by ``kitti-file``, replaces ``kitti-pointrcnn``'s own directory."""
    sequences: tuple[int, ...] | None = None
    """Training sequences (default: the scenario's ``subtrain`` split)."""
    val_sequences: tuple[int, ...] | None = None
    """Validate on the windows of these sequences, held out of training (default: on
    ``val_fraction`` of the training tracks)."""
    kitti_root: str | None = None
    """KITTI tracking root (labels; default ``$KALPOSE_KITTI_ROOT`` or ``data/kitti_tracking``)."""
    loss_frames: str = "all"
    """Frames the loss averages over: ``all`` (paper: every frame of the window, missed ones
    included) or ``detected`` (the frames the detector saw: what the paper's protocol scores)."""
    recipe: str = "paper"
    """Which recipe the other fields were taken from (:data:`RECIPES`, :meth:`from_recipe`); a label
    recorded in the checkpoints: the fields themselves say what is done."""
    loss: str = "paper"
    """``paper`` (``|Δx| + |Δy| + |Δz| + 1 − cos Δθ``), ``mse`` (squared error of the 4 pose
    components, yaw wrapped: the MSE the linear-gaussian optimality check scores) or ``yaw-l1``
    (``|Δx| + |Δy| + |Δz| + |wrap(Δθ)|``: the paper loss with a yaw term that weighs a 10° error
    as 0.17 m instead of 0.015; the supervised control of the RL ``acc`` fine-tunings)."""
    lr_schedule: str = "constant"
    """``constant`` (paper) or ``cosine``: linear warm-up over ``warmup`` steps, then a cosine decay
    from ``lr`` to ``lr_final · lr`` at the last iteration (:func:`lr_at`)."""
    warmup: int = 0
    """Warm-up iterations of the cosine schedule."""
    lr_final: float = 0.0
    """Final learning rate of the cosine schedule, as a fraction of ``lr``."""
    fresh_data: int = 0
    """0 (paper: one fixed draw of the training windows) or N: a new draw every N epochs —
    linear-gaussian: new tracks (the windows seed); the simulated detectors: the same tracks measured
    afresh (``detector_seed``); validation tracks stay held out of every draw."""
    select: str = "val-loss"
    """Model selection: ``val-loss`` (paper: the lowest training loss on the held-out tracks),
    ``val-mse`` (the lowest MSE of the estimates on them) or ``last`` (the final weights)."""
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.loss_frames not in LOSS_FRAMES:
            raise ValueError(f"unknown loss_frames {self.loss_frames!r}; valid: {', '.join(LOSS_FRAMES)}")
        for name, value, valid in (
            ("recipe", self.recipe, tuple(RECIPES)),
            ("loss", self.loss, LOSSES),
            ("lr_schedule", self.lr_schedule, LR_SCHEDULES),
            ("select", self.select, SELECTIONS),
            ("cob_data", self.cob_data, COB_DATA),
        ):
            if value not in valid:
                raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(valid)}")
        if self.warmup < 0 or self.fresh_data < 0:
            raise ValueError(f"warmup and fresh_data must be >= 0, got {self.warmup}, {self.fresh_data}")
        if not 0.0 <= self.lr_final <= 1.0:
            raise ValueError(f"lr_final is a fraction of lr in [0, 1], got {self.lr_final}")
        if self.val_sequences is not None and self.sequences is not None:
            both = sorted(set(self.val_sequences) & set(self.sequences))
            if both:
                raise ValueError(
                    f"sequence(s) {', '.join(map(str, both))} are both training and validation sequences"
                )

    @classmethod
    def from_recipe(cls, recipe: str = "paper", **fields: Any) -> TrainArgs:
        """The arguments of ``recipe`` (:data:`RECIPES`), then ``fields`` on top (``edlkf``
        overrides are appended to the recipe's, so a later one wins)."""
        if recipe not in RECIPES:
            raise ValueError(f"unknown recipe {recipe!r}; valid: {', '.join(RECIPES)}")
        kw = dict(RECIPES[recipe])
        if "edlkf" in fields:
            fields = {**fields, "edlkf": (*kw.get("edlkf", ()), *fields["edlkf"])}
        kw.update(fields)
        return cls(recipe=recipe, **kw)

    def lr_at(self, it: int) -> float:
        """The learning rate of optimiser step ``it`` (0-based): ``lr`` (constant), or for ``cosine``
        ``lr · (it + 1) / warmup`` during the warm-up, then
        ``lr · (f + (1 − f) · (1 + cos(π · s)) / 2)``, ``s = (it − warmup) / (iterations − 1 − warmup)``
        ∈ [0, 1], ``f = lr_final`` (so the last step runs at ``f · lr``)."""
        if self.lr_schedule == "constant":
            return self.lr
        if it < self.warmup:
            return self.lr * (it + 1) / self.warmup
        span = max(self.iterations - 1 - self.warmup, 1)
        s = min(max((it - self.warmup) / span, 0.0), 1.0)
        return self.lr * (self.lr_final + (1.0 - self.lr_final) * 0.5 * (1.0 + math.cos(math.pi * s)))

    def run_dir(self) -> Path:
        return Path(self.out) if self.out else Path("runs") / "train" / self.scenario


def role_seed(seed: int, role: str) -> int:
    """The seed of ``role``'s weight init and batch order: ``1009·seed + index of the role + 1``."""
    return int(seed) * 1009 + KNOWN_ROLES.index(role) + 1


def edlkf_config(args: TrainArgs, role: str) -> EDLKFConfig:
    """The config of ``role``: defaults ← ``--set`` overrides ← the role's own switches."""
    kw = dict(args.edlkf)
    kw.update(dict(ROLE_SPECS[role].overrides))
    return EDLKFConfig.from_dict({**EDLKFConfig().to_dict(), **kw})
