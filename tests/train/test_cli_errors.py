"""The ``kalpose`` command line answers every bad input with one clean line and exit status 2.

Option values are refused while parsing, naming the option, before any dataset is built or file
written (the handlers are replaced by tripwires to prove it); every library error type a command
may raise is one ``error: …`` line on stderr, never a traceback and never hard-wrapped; ``--help``
shows the choices and the default of every option and a description listing every command.
"""

from __future__ import annotations

import argparse
import os
import stat
from pathlib import Path
from typing import Any

import pytest

import train.evaluate
from train import cli
from train.cli import build_parser, main


def _tripwire(*_: Any, **__: Any) -> Any:
    raise AssertionError("the command started work although an option was bad")


@pytest.fixture
def no_work(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any start of work of ``compare`` (building windows, scoring) fails the test."""
    monkeypatch.setattr(train.evaluate, "run_compare", _tripwire)
    monkeypatch.setattr(train.evaluate, "scenario_windows", _tripwire)
    monkeypatch.setattr(train.evaluate, "run_full_report", _tripwire)


def _err_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    return err.splitlines()[-1] if err else ""


@pytest.mark.parametrize(
    ("argv", "option", "value"),
    [
        (["compare", "--sequences", "abc"], "--sequences", "abc"),
        (["compare", "--sequences", "1", "-4"], "--sequences", "-4"),
        (["compare", "--seed", "-1"], "--seed", "-1"),
        (["compare", "--seed", "1.5"], "--seed", "1.5"),
        (["compare", "--train-seeds", "x"], "--train-seeds", "x"),
        (["compare", "--train-seeds", "0,1,-2"], "--train-seeds", "-2"),
        (["compare", "--windows", "0"], "--windows", "0"),
        (["compare", "--window", "1"], "--window", "1"),
        (["compare", "--agents", "raw,kf-nope"], "--agents", "kf-nope"),
        (["compare", "--scenario", "synthetic"], "--scenario", "synthetic"),
        (["compare", "--protocol", "some"], "--protocol", "some"),
        (["compare", "--frame", "ego"], "--frame", "ego"),
        (["debug", "--window", "-3"], "--window", "-3"),
        (["debug", "--agent", "edlkf"], "--agent", "edlkf"),
        (["windows", "--source", "kitty"], "--source", "kitty"),
        (["windows", "--stride", "0"], "--stride", "0"),
        (["train", "--roles", "forward,sideways"], "--roles", "sideways"),
        (["train", "--lr", "-0.1"], "--lr", "-0.1"),
        (["train", "--lr", "nan"], "--lr", "nan"),
        (["train", "--val-fraction", "1.5"], "--val-fraction", "1.5"),
        (["train", "--jobs", "0"], "--jobs", "0"),
        (["train", "--threads", "8"], "--threads", "8"),
        (["train", "--set", "init"], "--set", "init"),
        (["train", "--cob-per", "track"], "--cob-per", "track"),
        (["demo", "--windows", "-5"], "--windows", "-5"),
        (["smooth", "--detections", "d", "--agent", "raw", "--out", "o", "--window", "1"], "--window", "1"),
        (["detect", "--out", "o", "--sequences", "x"], "--sequences", "x"),
        (["ap", "--detections", "d", "--sequences", "-1"], "--sequences", "-1"),
        # issue #29: a typo'd scenario smoothed with generic noise; T = 1 crashing in torch late;
        # debug's frame a checked choice
        (
            ["smooth", "--detections", "d", "--agent", "raw", "--out", "o", "--scenario", "kitti-pointrcn"],
            "--scenario",
            "kitti-pointrcn",
        ),
        (["train", "--window", "1"], "--window", "1"),
        (["debug", "--frame", "moon"], "--frame", "moon"),
    ],
)
def test_bad_option_values_refused_before_work(
    argv: list[str], option: str, value: str, no_work: None, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err  # one line: no usage block before it (issue #29)
    line = err.strip()
    assert line.startswith(f"kalpose: error: {option}: ") and value in line, line
    assert "--help')" in line, line  # the hint names the command's --help


def test_output_paths_checked_before_work(
    tmp_path: Path, no_work: None, capsys: pytest.CaptureFixture[str]
) -> None:
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    cases = [
        (["compare", "--json", str(a_file / "r.json")], "--json", "is a file"),  # parent is a file
        (["compare", "--json", str(a_file / "deeper" / "r.json")], "--json", "is a file"),
        (["compare", "--json", str(tmp_path)], "--json", "is a folder"),  # a folder given as a file
        (["compare", "--out", str(a_file)], "--out", "is a file"),
        (["compare", "--out", str(a_file / "sub")], "--out", "is a file"),
        (["compare", "--json", ""], "--json", "empty"),
        (["train", "--out", str(a_file)], "--out", "is a file"),
        (["debug", "--plot", str(a_file / "w.png")], "--plot", "is a file"),
        (["ap", "--detections", "d", "--json", str(a_file / "ap.json")], "--json", "is a file"),
        (["detect", "--out", str(a_file)], "--out", "is a file"),
    ]
    for argv, option, what in cases:
        assert main(argv) == 2, argv
        line = _err_line(capsys)
        assert f"error: {option}: " in line and what in line, (argv, line)
    assert a_file.read_text() == "x"  # nothing written over it


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root may write anywhere")
def test_read_only_output_folder_refused(
    tmp_path: Path, no_work: None, capsys: pytest.CaptureFixture[str]
) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        assert main(["compare", "--json", str(ro / "new" / "r.json")]) == 2
        assert "not writable" in _err_line(capsys)
    finally:
        ro.chmod(stat.S_IRWXU)


def test_good_output_paths_accepted(tmp_path: Path) -> None:
    """A missing parent that can be made is fine: the writer creates it (no folder made while parsing)."""
    target = tmp_path / "new" / "deeper" / "r.json"
    ns = build_parser().parse_args(["compare", "--json", str(target), "--out", str(tmp_path / "o")])
    assert ns.json == target and not target.parent.exists()
    # --train-seeds: None = the default of the mode (0, 1, 2 with --out; seed 0 without)
    assert ns.sequences is None and ns.train_seeds is None and ns.agents == ("raw",)
    ns = build_parser().parse_args(["compare", "--sequences", "1,4", "11", "--train-seeds", "3, 4"])
    from train.cli_args import flatten

    assert flatten(ns.sequences) == (1, 4, 11) and ns.train_seeds == (3, 4)


LONG = (
    "a message that names a long path " + "/very/long/folder" * 12 + "/file.json and goes on past 80 columns"
)


@pytest.mark.parametrize(
    "exc",
    [
        ValueError(LONG),
        FileNotFoundError(LONG),
        TypeError("make_agent() got an unexpected keyword argument 'chekpoint' " + LONG),
        PermissionError(13, "Permission denied", LONG),
        IsADirectoryError(21, "Is a directory", LONG),
        FloatingPointError("forward: non-finite training loss at iteration 7 " + LONG),
    ],
    ids=lambda e: type(e).__name__,
)
def test_every_library_error_is_one_clean_line(
    exc: BaseException, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def handler(ns: argparse.Namespace) -> int:
        raise exc

    monkeypatch.setattr(cli, "_windows", handler)
    assert main(["windows"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: "), err  # one line, not wrapped at 80
    assert "/very/long/folder" * 12 in err and "Traceback" not in err


def test_artifact_error_of_a_corrupt_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``ship-weights`` from a run whose checkpoint was truncated: ArtifactError naming the file."""
    import shutil

    from agents.deepkalpose import WEIGHTS_DIR

    run = tmp_path / "run"
    run.mkdir()
    for suffix in (".json", ".safetensors"):
        shutil.copy(WEIGHTS_DIR / f"synthetic-mono_forward{suffix}", run / f"forward{suffix}")
    data = (run / "forward.safetensors").read_bytes()
    (run / "forward.safetensors").write_bytes(data[: len(data) // 2])
    rc = main(["ship-weights", "--run", str(run), "--scenario", "synthetic-mono", "--roles", "forward"])
    assert rc == 2  # refused on loading, before anything is written to agents/weights/
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "forward.safetensors" in err and "truncated" in err, err


def test_kitti_format_error_names_file_and_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    det = tmp_path / "det"
    det.mkdir()
    (det / "0001.txt").write_text("0 -1 Car 0 0 -1.5 10 10 50 50 1.5 1.6 3.9 1.0 1.5 not-a-number 0.1 0.9\n")
    assert main(["ap", "--detections", str(det), "--sequences", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "0001.txt:1" in err, err


def test_missing_input_and_unknown_split_are_clean(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    assert main(["ship-weights", "--run", str(tmp_path / "nope"), "--scenario", "kitti-mono"]) == 2
    line = _err_line(capsys)
    assert "error: --run: " in line and "does not exist" in line, line
    assert main(["compare", "--scenario", "linear-gaussian", "--split", "train", "--windows", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and "train" in err


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_help_shows_choices_and_defaults_of_every_option(capsys: pytest.CaptureFixture[str]) -> None:
    parser = build_parser()
    for name, sub in _subparsers(parser).items():
        if name == "fit-kf":  # its options belong to agents.kalman.fit (passed through)
            continue
        assert main([name, "--help"]) == 0
        text = " ".join(capsys.readouterr().out.split())
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction) or action.dest in ("verbose", "quiet"):
                continue
            assert action.help, f"{name} {action.option_strings}: no help"
            flag = isinstance(action, argparse._StoreTrueAction)
            if action.option_strings and not flag and not action.required:
                helped = sub._get_formatter()._get_help_string(action) or ""
                assert "default" in helped.lower(), f"{name} {action.option_strings}: no default shown"
            if action.choices is not None:
                assert "{" + ",".join(map(str, action.choices)) + "}" in text.replace(" ", ""), (
                    name,
                    action.dest,
                )


def test_top_level_help_lists_every_command(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    description = out.split("positional arguments")[0]
    for name in _subparsers(build_parser()):
        assert f" {name} " in description, f"the description does not list {name}"


def test_verbose_and_quiet_set_the_log_level(tmp_path: Path) -> None:
    import logging

    assert main(["windows", "--source", "linear-gaussian", "-q"]) == 0
    assert logging.getLogger("train").level == logging.WARNING
    assert main(["-v", "windows", "--source", "linear-gaussian"]) == 0
    assert logging.getLogger("train").level == logging.DEBUG
    assert main(["windows", "--source", "linear-gaussian"]) == 0
    assert logging.getLogger("kalpose_env").level == logging.INFO
