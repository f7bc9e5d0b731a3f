"""Where KalPose finds the data it carries: one resolver for every default path.

The repository holds its data in a top-level ``data/`` folder (KITTI tracking labels, ego poses and
splits; the real PointRCNN and lifted-RRC detections; the AP reference fixtures; the monocular
detector statistics), each sub-folder with its provenance and licence README. Every default path of
the package resolves through :func:`data_root`, in this order:

1. ``$KALPOSE_DATA`` — a folder laid out like the repository's ``data/`` (a pip-installed,
   non-editable user points it at a checkout's or a download's ``data/``);
2. the ``data/`` folder beside the installed packages (a checkout or an editable install).

The KITTI tracking root has one more level above these: an explicit ``kitti_root=`` /
``--kitti-root``, then ``$KALPOSE_KITTI_ROOT`` (e.g. a user's full KITTI copy), then
``data_root() / "kitti_tracking"`` (:func:`kitti_root`). Nothing here reads outside the repository
unless an argument or an environment variable says so.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Final

#: Environment variable naming a data folder laid out like the repository's ``data/``.
DATA_ENV: Final[str] = "KALPOSE_DATA"
#: Environment variable naming a KITTI tracking root (``label_02/``, ``ego_poses/``, ``splits/``).
KITTI_ROOT_ENV: Final[str] = "KALPOSE_KITTI_ROOT"
#: The repository's data folder (the one beside ``kalpose_env/``).
REPO_DATA: Final[Path] = Path(__file__).resolve().parent.parent / "data"


def data_root() -> Path:
    """The data folder: ``$KALPOSE_DATA`` if set, else the repository's ``data/``.

    Raises:
        FileNotFoundError: when neither exists, naming both and how to point at the data.
    """
    env = os.environ.get(DATA_ENV)
    if env:
        root = Path(env)
        if not root.is_dir():
            raise FileNotFoundError(f"${DATA_ENV}={env} is not a folder (it should hold kitti_tracking/ ...)")
        return root
    if REPO_DATA.is_dir():
        return REPO_DATA
    raise FileNotFoundError(
        f"KalPose's data folder was not found at {REPO_DATA} (a non-editable install carries no data): "
        f"set {DATA_ENV}=<a checkout's data/ folder> or pass the path option (--kitti-root, --detections)"
    )


def data_path(*parts: str) -> Path:
    """A path inside :func:`data_root`, e.g. ``data_path("detections", "pointrcnn")``."""
    return data_root().joinpath(*parts)


def kitti_root(root: str | os.PathLike[str] | None = None) -> Path:
    """The KITTI tracking root: ``root`` if given, else ``$KALPOSE_KITTI_ROOT``, else
    ``data_root() / "kitti_tracking"``."""
    if root is not None:
        return Path(root)
    env = os.environ.get(KITTI_ROOT_ENV)
    if env:
        return Path(env)
    return data_path("kitti_tracking")
