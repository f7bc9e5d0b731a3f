"""The ``kalpose`` commands defined outside :mod:`train.cli`: where each is built and its one-line help.

:func:`train.cli.build_parser` imports a command's module (``module:adder``, the function that adds
its subparser, as Gymnasium's ``entry_point=`` strings) only for the command that runs, or for
every command when the full parser is asked for (the tests); every other command is a stub that
carries only its help line. So ``kalpose --help`` and ``kalpose smooth --agent rts-cv-tuned`` never
import torch, SB3 or torchrl (the trainers' modules do), and each module reads its help line from
here: declared once.

This module imports nothing of the project; the *_cli.py modules import it.
"""

from __future__ import annotations

from typing import Final

#: ``command → (module:adder, one-line help)``, in the order ``kalpose --help`` lists them. One adder
#: may add several commands (``train`` and ``ship-weights``).
LAZY_COMMANDS: Final[dict[str, tuple[str, str]]] = {
    "train": (
        "train.supervised_cli:add_cli",
        "train the EDLKF branches and the learned COB (DeepKalPose)",
    ),
    "ship-weights": (
        "train.supervised_cli:add_cli",
        "copy a training run's best weights into agents/weights/",
    ),
    "train-hybrid": (
        "train.hybrid_cli:add_hybrid_cli",
        "train hybrid-rts: a learned correction of rts-robust-tuned, on fresh detector noise",
    ),
    "train-hybrid-noise": (
        "train.hybrid_cli:add_hybrid_cli",
        "train hybrid-rts-noise: a learned per-frame error scale for rts-robust-tuned",
    ),
    "train-fused": (
        "train.fused_cli:add_fused_cli",
        "train deepkalpose-fused: a learned forward filter and backward (RTS) smoother, end to end",
    ),
    "tune-rl": ("train.rl_cli:add_tune_cli", "train an RL noise tuner for the Kalman filter"),
    "finetune-rl": ("train.rl_cli:add_finetune_cli", "fine-tune a supervised EDLKF branch with torchrl PPO"),
    "finetune-rl-hybrid": (
        "train.rl_hybrid_cli:add_rl_hybrid_cli",
        "fine-tune hybrid-rts with PPO on a hit-or-miss reward (hybrid-rts-rl-iou3d)",
    ),
    "detect": (
        "train.detect_cli:add_detect_parser",
        "write the simulated mono detector's KITTI tracking result files (for smooth / ap)",
    ),
    "fit": (
        "train.fit_cli:add_fit_parser",
        "fit a smoother's noise to a detector from its result files alone (no labels)",
    ),
    "smooth": (
        "train.smooth_cli:add_smooth_parser",
        "smooth KITTI tracking result files with an agent (no ground truth); same files out",
    ),
    "ap": (
        "train.ap_cli:add_ap_parser",
        "KITTI object-detection AP (Car; 2D/BEV/3D at IoU 0.7 and 0.5; R40 and R11)",
    ),
}


def command_help(name: str) -> str:
    """The one-line help of a command of :data:`LAZY_COMMANDS`."""
    return LAZY_COMMANDS[name][1]
