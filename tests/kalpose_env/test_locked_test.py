"""The locked test split (issue #25 item 4): fresh scene and detector seeds of the subval sequences,
scored by ``kalpose compare --split test`` and readable by no fit, selection or training code."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from agents import make_agent
from kalpose_env.scenarios import (
    SCENARIOS,
    TEST_DETECTOR_SEED,
    TEST_SCENE_SEED,
    TEST_SPLIT,
    is_locked,
    locked_test_build,
    refuse_locked,
    scenario_sequences,
)
from kalpose_env.windows import scenario_windows
from train.evaluate import CompareArgs, draw_seeds, run_compare

ROOT = Path(__file__).resolve().parents[2]
#: The evaluation path (compare, its report and its Table 1): the only code under agents/ and train/ that may
#: name the test split.
EVALUATION = {"train/evaluate.py", "train/report.py", "train/cli.py", "train/ap_table.py"}


def test_kitti_test_is_a_fresh_noise_draw_of_the_subval_tracks() -> None:
    val = scenario_windows("kitti-mono")
    test = scenario_windows("kitti-mono", TEST_SPLIT)
    assert is_locked(test) and not is_locked(val)
    assert np.array_equal(test.gt, val.gt) and np.array_equal(test.track, val.track)
    det = test.detected & val.detected
    assert not np.allclose(test.meas[det], val.meas[det])
    assert test.config.options == (("detector_seed", TEST_DETECTOR_SEED),)
    again = scenario_windows("kitti-mono", TEST_SPLIT)
    assert np.array_equal(again.meas, test.meas)


def test_simulated_test_scenes_are_new_and_seeded_apart_from_development() -> None:
    val = scenario_windows("linear-gaussian")
    test = scenario_windows("linear-gaussian", TEST_SPLIT)
    assert is_locked(test) and test.config.seed == TEST_SCENE_SEED
    assert test.gt.shape == val.gt.shape and not np.allclose(test.gt, val.gt)
    assert locked_test_build("synthetic-mono", seed=2, detector_seed=5) == (
        "subval",
        TEST_SCENE_SEED + 2,
        TEST_DETECTOR_SEED + 5,
    )
    assert scenario_sequences("synthetic-mono", TEST_SPLIT) == scenario_sequences("synthetic-mono", "subval")
    assert TEST_SPLIT in SCENARIOS["kitti-mono"].split_names()
    assert TEST_SPLIT not in SCENARIOS["kitti-pointrcnn"].split_names()


def test_file_detectors_have_no_test_draw() -> None:
    with pytest.raises(ValueError, match="score its held-out split \\('heldout'\\)"):
        scenario_windows("kitti-pointrcnn", TEST_SPLIT)


def test_no_fit_reads_the_test_split() -> None:
    test = scenario_windows("linear-gaussian", TEST_SPLIT)
    with pytest.raises(
        ValueError, match=r"make_agent\('kf-cv-tuned', train=...\): the windows are the locked"
    ):
        make_agent("kf-cv-tuned", scenario="linear-gaussian", train=test)
    with pytest.raises(ValueError, match="trainer: the windows are the locked 'test' split"):
        refuse_locked(test, "trainer")
    refuse_locked(scenario_windows("linear-gaussian", "subtrain"), "trainer")  # development data pass


def test_compare_scores_the_test_split_and_fits_on_subtrain() -> None:
    args = CompareArgs(
        scenario="linear-gaussian", agents=("raw", "kf-cv-tuned"), split=TEST_SPLIT, windows=50
    )
    out = run_compare(args)
    assert out["split"] == TEST_SPLIT and out["n_windows"] == 50
    assert out["agents"]["kf-cv-tuned"]["ared_pct"] < out["agents"]["raw"]["ared_pct"]
    assert draw_seeds(CompareArgs(split=TEST_SPLIT, detector_seeds=2)) == [
        TEST_DETECTOR_SEED,
        TEST_DETECTOR_SEED + 1,
    ]


def _python_files(*dirs: str) -> list[Path]:
    return [p for d in dirs for p in sorted((ROOT / d).rglob("*.py"))]


def test_only_the_evaluation_path_names_the_test_split() -> None:
    """Static check: no module under agents/ or train/ but the evaluation path names the test split
    (the string ``"test"``, ``TEST_SPLIT``, ``locked_test_build``), and the locked seeds' values appear in
    no Python file but kalpose_env/scenarios.py."""
    name = re.compile(r"""["']test["']|\bTEST_SPLIT\b|\blocked_test_build\b|\bTEST_(SCENE|DETECTOR)_SEED\b""")
    offenders = [
        str(p.relative_to(ROOT))
        for p in _python_files("agents", "train")
        if str(p.relative_to(ROOT)) not in EVALUATION and name.search(p.read_text(encoding="utf-8"))
    ]
    assert not offenders, f"only {sorted(EVALUATION)} may name the test split: {offenders}"
    seeds = re.compile(
        rf"\b({TEST_SCENE_SEED}|{TEST_DETECTOR_SEED}|{TEST_SCENE_SEED:_}|{TEST_DETECTOR_SEED:_})\b"
    )
    where = [
        str(p.relative_to(ROOT))
        for p in _python_files("agents", "train", "kalpose_env", "benchmarks")
        if seeds.search(p.read_text(encoding="utf-8"))
    ]
    assert where == ["kalpose_env/scenarios.py"], where
