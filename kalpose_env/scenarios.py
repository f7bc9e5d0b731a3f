"""The named scenarios and their splits: which source, detector and sequences a name stands for.

``kalpose compare --scenario S``, the trainers and the tuners all name their data this way;
:func:`kalpose_env.windows.scenario_windows` turns a name and a split into the windows dataset.

* :data:`SPLITS` / :func:`split_sequences` — the qd-3dt split of KITTI tracking's 21 training
  sequences (``subval`` = :data:`SUBVAL_SEQUENCES`, ``subtrain`` the rest, ``all``), which the
  synthetic source's 21 scenes mirror.
* :class:`Scenario` / :data:`SCENARIOS` — the scenario table: ``synthetic-mono``,
  ``linear-gaussian``, ``kitti-mono``, ``kitti-file`` and ``kitti-pointrcnn`` (real PointRCNN
  detections with their own ``subtrain`` / ``heldout`` / ``all`` splits).
* :func:`scenario_sequences`, :func:`scenario_detections` — a scenario's sequences and detections
  directory.
* :data:`TEST_SPLIT` — the locked ``test`` split of the simulated scenarios (:func:`locked_test_build`):
  scored by ``kalpose compare --split test`` and nothing else (:func:`refuse_locked`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from kalpose_env.paths import data_path

SPLITS: Final[tuple[str, ...]] = ("subtrain", "subval", "all")
#: Sequences of the qd-3dt ``subval`` split (KITTI tracking training set); also used by
#: the synthetic source, whose 21 scenes mirror KITTI's 21 sequences.
SUBVAL_SEQUENCES: Final[tuple[int, ...]] = (1, 4, 11, 12, 13, 14, 15, 18)
N_SEQUENCES: Final[int] = 21


#: The locked test split: the subval sequences drawn afresh, which no fit, selection or training
#: reads (:func:`refuse_locked`; a test checks that only the evaluation path names it). Design
#: decisions are made on ``subval``; ``test`` is scored once they are made.
TEST_SPLIT: Final[str] = "test"
#: The scene seed of the synthetic test scenes and of the linear-gaussian test tracks (the subval
#: scene indices drawn with it: new scenes), offset by ``--seed``. Used nowhere else.
TEST_SCENE_SEED: Final[int] = 2_718_281
#: The detector-noise seed of every test draw (offset by ``--seed`` and by the draw index of
#: ``--detector-seeds``): on ``kitti-mono`` the subval tracks measured afresh. Used nowhere else.
TEST_DETECTOR_SEED: Final[int] = 3_141_592


def locked_test_build(scenario: str, seed: int = 0, detector_seed: int | None = None) -> tuple[str, int, int]:
    """``(base split, scene seed, detector seed)`` of the locked test split of ``scenario``.

    The test windows are the ``subval`` sequences with scene seed ``TEST_SCENE_SEED + seed`` (the
    synthetic scenes and linear-gaussian tracks are new; KITTI's labelled tracks are the same) and
    detector seed ``TEST_DETECTOR_SEED + (detector_seed if given else seed)`` (a fresh noise draw,
    so ``--detector-seeds K`` on ``test`` draws ``TEST_DETECTOR_SEED + seed + k``).

    Raises:
        ValueError: a scenario whose detector reads result files (one fixed draw: its held-out
            split is its test, e.g. ``kitti-pointrcnn``'s ``heldout``).
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; valid: {', '.join(SCENARIOS)}")
    sc = SCENARIOS[scenario]
    if sc.detector == "file":
        raise ValueError(
            f"split {TEST_SPLIT!r} is a fresh simulated draw, and scenario {scenario!r} reads detection "
            f"files (one draw): score its held-out split ({sc.split!r}) instead"
        )
    draw = seed if detector_seed is None else detector_seed
    return "subval", TEST_SCENE_SEED + seed, TEST_DETECTOR_SEED + draw


def is_locked(ds: object) -> bool:
    """True for a windows dataset of the locked test split (its ``notes["split"]`` is ``test``)."""
    notes = getattr(ds, "notes", None)
    return isinstance(notes, dict) and notes.get("split") == TEST_SPLIT


def refuse_locked(ds: object, who: str) -> None:
    """Refuse the locked test split as the data of a fit, a selection or a training run
    (``ValueError`` naming ``who``); anything else passes."""
    if is_locked(ds):
        raise ValueError(
            f"{who}: the windows are the locked {TEST_SPLIT!r} split, which only evaluation may read "
            "(kalpose compare --split test); fit, select and train on subtrain"
        )


def check_choice(kind: str, value: str, valid: Sequence[str]) -> None:
    """Refuse ``value`` unless it is one of ``valid``, naming both (``ValueError``)."""
    if value not in valid:
        raise ValueError(f"unknown {kind} {value!r}; valid {kind}s: {', '.join(valid)}")


def split_sequences(split: str, n_sequences: int = N_SEQUENCES) -> list[int]:
    """Sequence indices of a split: ``subval`` (qd-3dt), ``subtrain`` (the rest) or ``all``."""
    check_choice("split", split, SPLITS)
    every = list(range(n_sequences))
    if split == "all":
        return every
    if split == "subval":
        return [s for s in every if s in SUBVAL_SEQUENCES]
    return [s for s in every if s not in SUBVAL_SEQUENCES]


@dataclass(frozen=True)
class Scenario:
    """A named (source, detector, default split) triple used by ``kalpose compare``.

    ``detections``: the default detections directory of a ``file``-detector scenario, relative to
    the repository root (``detections=`` / ``--detections`` overrides it; None: it must be given).
    ``splits``: the scenario's own named splits, ``(name, sequences)``; they take precedence over
    the source's (:func:`split_sequences`) and may add names (``heldout``). ``grade``: the depth
    precision of the detector the scenario's fits are for (``"mono"``: an image-based detector,
    about 3 % depth error; ``"lidar"``: LiDAR-grade, below 1.5 %; None: any), which ``kalpose
    smooth`` compares with the files it is given.
    """

    source: str
    detector: str
    split: str
    detections: str | None = None
    splits: tuple[tuple[str, tuple[int, ...]], ...] = ()
    grade: str | None = None

    def split_names(self) -> tuple[str, ...]:
        """Every split this scenario understands: its own, then the source's, then the locked
        :data:`TEST_SPLIT` for a simulated detector."""
        own = tuple(name for name, _ in self.splits)
        test = () if self.detector == "file" else (TEST_SPLIT,)
        return (*own, *(s for s in SPLITS if s not in own), *test)

    def default_detections(self) -> Path | None:
        """The default detections directory inside the data folder (:func:`kalpose_env.paths.data_root`;
        None: none)."""
        if self.detections is None:
            return None
        return data_path(*self.detections.split("/"))


#: Default directory of the ``kitti-pointrcnn`` scenario: real PointRCNN (LiDAR) Car detections of
#: the 13 qd-3dt subtrain sequences (``data/detections/README.md``), relative to the data folder.
POINTRCNN_DETECTIONS: Final[str] = "detections/pointrcnn"
#: The kitti-pointrcnn sequences held out for evaluation (its default split ``heldout``): never
#: trained, fitted or validated on. The other 9 of the 13 files are its ``subtrain`` split.
POINTRCNN_HELDOUT: Final[tuple[int, ...]] = (5, 7, 10, 19)
#: The 13 sequences of the PointRCNN directory (the qd-3dt subtrain sequences).
POINTRCNN_ALL: Final[tuple[int, ...]] = (0, 2, 3, 5, 6, 7, 8, 9, 10, 16, 17, 19, 20)
POINTRCNN_TRAIN: Final[tuple[int, ...]] = tuple(s for s in POINTRCNN_ALL if s not in POINTRCNN_HELDOUT)

SCENARIOS: Final[dict[str, Scenario]] = {
    "synthetic-mono": Scenario("synthetic", "mono", "subval", grade="mono"),
    "linear-gaussian": Scenario("linear-gaussian", "gaussian", "subval"),
    "kitti-mono": Scenario("kitti", "mono", "subval", grade="mono"),
    "kitti-file": Scenario("kitti", "file", "subval"),
    # Real LiDAR detections: train / fit on 9 of the 13 subtrain files, score on the 4 held out;
    # ``subval`` (the qd-3dt one) scores a --detections directory that holds those files.
    "kitti-pointrcnn": Scenario(
        "kitti",
        "file",
        "heldout",
        detections=POINTRCNN_DETECTIONS,
        splits=(("subtrain", POINTRCNN_TRAIN), ("heldout", POINTRCNN_HELDOUT), ("all", POINTRCNN_ALL)),
        grade="lidar",
    ),
}


def scenario_sequences(scenario: str, split: str | None = None) -> list[int] | None:
    """Sequence indices of ``split`` (default: the scenario's evaluation split) of ``scenario``:
    its own split table first, then the source's (:func:`split_sequences`); None for the
    linear-gaussian source (no sequences)."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; valid: {', '.join(SCENARIOS)}")
    sc = SCENARIOS[scenario]
    name = split or sc.split
    own = dict(sc.splits)
    if name in own:
        return list(own[name])
    if name == TEST_SPLIT and name in sc.split_names():
        base, _, _ = locked_test_build(scenario)
        return None if sc.source == "linear-gaussian" else split_sequences(base)
    if name not in SPLITS:
        raise ValueError(
            f"unknown split {name!r} of scenario {scenario!r}; valid splits: {', '.join(sc.split_names())}"
        )
    if sc.source == "linear-gaussian":
        return None
    return split_sequences(name)


def scenario_detections(
    scenario: str, detections: str | os.PathLike[str] | None = None
) -> str | os.PathLike[str] | None:
    """The detections directory a ``file``-detector scenario reads: ``detections`` if given, else
    the scenario's default (:attr:`Scenario.detections`); None for other detectors."""
    sc = SCENARIOS[scenario]
    if sc.detector != "file":
        return None
    if detections is not None:
        return detections
    return sc.default_detections()
