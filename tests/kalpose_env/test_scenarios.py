"""The scenario table and its splits (kalpose_env.scenarios): the qd-3dt split, the PointRCNN
scenario's own splits, and the errors that name what is valid."""

from __future__ import annotations

from pathlib import Path

import pytest

from kalpose_env.scenarios import (
    POINTRCNN_ALL,
    POINTRCNN_HELDOUT,
    SCENARIOS,
    scenario_detections,
    scenario_sequences,
    split_sequences,
)


def test_split_sequences_qd3dt() -> None:
    assert split_sequences("subval") == [1, 4, 11, 12, 13, 14, 15, 18]
    assert len(split_sequences("subtrain")) == 13
    assert split_sequences("all") == list(range(21))
    with pytest.raises(ValueError, match="valid splits: subtrain, subval, all"):
        split_sequences("test")


def test_pointrcnn_splits_are_its_own_and_disjoint() -> None:
    held = scenario_sequences("kitti-pointrcnn")  # its default split
    train = scenario_sequences("kitti-pointrcnn", "subtrain")
    assert held == list(POINTRCNN_HELDOUT) == [5, 7, 10, 19]
    assert train is not None and not set(train) & set(held) and sorted(train + held) == list(POINTRCNN_ALL)
    # its own table first, the source's names after: subval is still the qd-3dt one
    assert scenario_sequences("kitti-pointrcnn", "subval") == split_sequences("subval")
    assert SCENARIOS["kitti-pointrcnn"].split_names() == ("subtrain", "heldout", "all", "subval")


def test_sequences_and_detections_of_the_other_scenarios() -> None:
    assert scenario_sequences("kitti-mono") == split_sequences("subval")
    assert scenario_sequences("linear-gaussian", "subtrain") is None  # no sequences there
    assert scenario_detections("kitti-mono", "ignored") is None  # not a file detector
    assert scenario_detections("kitti-file", "DIR") == "DIR"
    default = scenario_detections("kitti-pointrcnn")
    assert isinstance(default, Path) and default.parts[-3:] == ("data", "detections", "pointrcnn")
    with pytest.raises(ValueError, match="unknown scenario 'nope'"):
        scenario_sequences("nope")
    with pytest.raises(ValueError, match="valid splits: subtrain, heldout, all, subval"):
        scenario_sequences("kitti-pointrcnn", "test")
