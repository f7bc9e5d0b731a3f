"""Pose layout and angle helpers shared by every part of KalPose.

A pose is ``r = [x, y, z, yaw]`` in the KITTI rectified camera-2 frame (x right, y down,
z forward, metres) with ``yaw = rotation_y`` in radians. The order is fixed by :data:`POSE_FIELDS`;
index with :data:`X`, :data:`Y`, :data:`Z`, :data:`YAW` and :data:`TRANSLATION`, never with literals.
"""

from __future__ import annotations

from typing import Final, TypeVar

import numpy as np
import numpy.typing as npt

POSE_FIELDS: Final[tuple[str, str, str, str]] = ("x", "y", "z", "yaw")
POSE_DIM: Final[int] = len(POSE_FIELDS)
X: Final[int] = 0
Y: Final[int] = 1
Z: Final[int] = 2
YAW: Final[int] = 3
TRANSLATION: Final[slice] = slice(X, Z + 1)

#: Frame period of KITTI tracking (10 Hz), seconds.
DT: Final[float] = 0.1
#: Focal length of KITTI P2 for the 2011_09_26 drives, pixels.
KITTI_FX: Final[float] = 721.5377
KITTI_CX: Final[float] = 609.5593
KITTI_CY: Final[float] = 172.854
KITTI_IMAGE_W: Final[int] = 1242
KITTI_IMAGE_H: Final[int] = 375

ArrayT = TypeVar("ArrayT", float, npt.NDArray[np.floating])


def wrap_angle(a: ArrayT) -> ArrayT:
    """Wrap angles to ``[-pi, pi)``; works on floats and arrays of any shape."""
    return np.mod(np.asarray(a) + np.pi, 2.0 * np.pi) - np.pi  # type: ignore[return-value]


def angle_diff(a: ArrayT, b: ArrayT) -> ArrayT:
    """Signed difference ``wrap(a - b)`` in ``[-pi, pi)``: the shortest turn from ``b`` to ``a``."""
    return wrap_angle(np.asarray(a) - np.asarray(b))  # type: ignore[return-value]


def heading_flip(yaw: ArrayT) -> ArrayT:
    """The heading flip ``yaw + pi``, wrapped: the same box seen the wrong way round."""
    return wrap_angle(np.asarray(yaw) + np.pi)  # type: ignore[return-value]
