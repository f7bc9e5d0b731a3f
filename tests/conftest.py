"""Test set-up: one torch thread (the machines have two cores), repo root on sys.path."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
os.environ.setdefault("OMP_NUM_THREADS", "1")

try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover - torch is a hard dependency
    pass


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    """The KITTI tracking root the package resolves (the repository's ``data/kitti_tracking`` unless
    ``$KALPOSE_KITTI_ROOT`` / ``$KALPOSE_DATA`` point elsewhere)."""
    from kalpose_env.paths import kitti_root as resolve

    root = resolve()
    if not (root / "label_02").is_dir():
        pytest.fail(f"KITTI labels needed by the tests are missing at {root}")
    return root
