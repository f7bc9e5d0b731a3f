"""What the ``kalpose`` commands import (train/commands.py): ``kalpose --help``, ``kalpose X --help``
and a model-based ``kalpose smooth`` import no torch, SB3 or torchrl (each in a fresh interpreter:
this test process has imported them already); a trainer's command still builds in full."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from kalpose_env.paths import data_path
from train.cli import ALL, build_parser, command_of
from train.commands import LAZY_COMMANDS

HEAVY = ("torch", "stable_baselines3", "torchrl")


def _imports_after(argv: list[str]) -> dict[str, object]:
    """``main(argv)`` in a fresh interpreter: its exit status (``--help``: argparse's) and which of
    :data:`HEAVY` it imported."""
    code = (
        "import contextlib, io, json, sys\n"
        "from train.cli import main\n"
        "try:\n"
        "    with contextlib.redirect_stdout(io.StringIO()):\n"
        f"        rc = main({argv!r})\n"
        "except SystemExit as e:\n"
        "    rc = e.code\n"
        f"print(json.dumps({{'rc': rc, **{{m: m in sys.modules for m in {HEAVY!r}}}}}))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    result: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


#: Commands whose --help imports no torch: all but the trainers (train, ship-weights, train-hybrid,
#: train-hybrid-noise, train-fused, finetune-rl-hybrid), whose parsers read their defaults from config
#: dataclasses in modules that import torch (issue #27 moves those).
TORCH_FREE = (
    "compare",
    "windows",
    "calibrate",
    "debug",
    "fit-kf",
    "demo",
    "tune-rl",
    "finetune-rl",
    "detect",
    "fit",
    "smooth",
    "ap",
)


@pytest.mark.parametrize("argv", [["--help"], *([c, "--help"] for c in TORCH_FREE)], ids=lambda a: a[0])
def test_help_imports_no_torch(argv: list[str]) -> None:
    assert _imports_after(argv) == {"rc": 0, **dict.fromkeys(HEAVY, False)}


def test_a_model_based_smooth_imports_no_torch(tmp_path: Path) -> None:
    argv = [
        "smooth",
        "--detections",
        str(data_path("detections", "pointrcnn")),
        "--sequences",
        "6",
        "--agent",
        "rts-cv-tuned",
        "--scenario",
        "kitti-pointrcnn",
        "--ego-poses",
        str(data_path("kitti_tracking", "ego_poses")),
        "--out",
        str(tmp_path / "out"),
        "-q",
    ]
    got = _imports_after(argv)
    assert got == {"rc": 0, **dict.fromkeys(HEAVY, False)}
    assert (tmp_path / "out" / "0006.txt").is_file()


def test_the_full_parser_and_a_lazy_one_list_the_same_commands() -> None:
    """Stubs carry the help line of the command they stand for; the command that runs is built in
    full (its options parse), and ``build_parser(ALL)`` builds every command."""

    def commands(p: object) -> dict[str, str | None]:
        sub = next(a for a in p._actions if a.dest == "command")  # type: ignore[attr-defined]
        return {c.dest: c.help for c in sub._choices_actions}

    full, lazy = build_parser(ALL), build_parser(None)
    assert commands(full) == commands(lazy)
    assert all(commands(lazy)[n] == h for n, (_, h) in LAZY_COMMANDS.items())
    ns = build_parser("ap").parse_args(["ap", "--detections", "D"])
    assert ns.detections == "D" or str(ns.detections) == "D"
    assert command_of(["-v", "smooth", "--out", "x"]) == "smooth" and command_of(["-h"]) is None
