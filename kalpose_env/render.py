"""Rendering of KalPose-v0: an ANSI text row per step and an RGB bird's-eye view.

The renderer is handed what it draws, an :class:`EpisodeView` (the env builds one in
``KalPoseEnv.render``); it knows nothing of the env. The bird's-eye view looks down on the
camera's x–z plane (x right, z forward/up in the image): ground truth in green, detections in red,
the agent's estimates so far in blue. It is drawn with numpy only (no plotting library), so
``rgb_array`` is cheap enough for video recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from kalpose_env.geometry import YAW, X, Z, angle_diff


@dataclass(frozen=True)
class EpisodeView:
    """One episode as far as it has run, in stream order (``T`` frames; reversed for a backward
    episode).

    Attributes:
        gt: (T, 4) ground-truth poses [x, y, z, yaw].
        meas: (T, 4) measurements, 0 where the detector missed the car.
        detected: (T,) bool, the detector saw the car.
        estimates: (T, 4) the agent's estimates; rows from ``steps`` on are not yet estimated.
        steps: number of frames estimated so far, 0 … T.
    """

    gt: npt.NDArray[np.float64]
    meas: npt.NDArray[np.floating]
    detected: npt.NDArray[np.bool_]
    estimates: npt.NDArray[np.float64]
    steps: int


IMAGE_SIZE: Final[int] = 256
GT_COLOR: Final[tuple[int, int, int]] = (40, 170, 60)
DET_COLOR: Final[tuple[int, int, int]] = (220, 50, 50)
EST_COLOR: Final[tuple[int, int, int]] = (40, 80, 230)


def _fmt(v: npt.NDArray[np.floating]) -> str:
    return "[" + ", ".join(f"{float(x):7.2f}" for x in v) + "]"


def ansi_row(view: EpisodeView) -> str:
    """The row of the last estimated step: step, measurement, estimate, ground truth, error."""
    k = max(view.steps - 1, 0)
    est = view.estimates[k]
    gt = view.gt[k]
    det = "det " if view.detected[k] else "miss"
    meas = _fmt(view.meas[k]) if view.detected[k] else "[" + " " * 34 + "]"
    err_t = float(np.linalg.norm(est[:3] - gt[:3]))
    err_yaw = float(np.degrees(abs(angle_diff(est[YAW], gt[YAW]))))
    return (
        f"step {k:3d} {det} meas {meas} est {_fmt(est)} gt {_fmt(gt)} err {err_t:6.2f} m {err_yaw:6.1f} deg\n"
    )


def _draw(
    img: npt.NDArray[np.uint8],
    px: npt.NDArray[np.int64],
    py: npt.NDArray[np.int64],
    color: tuple[int, int, int],
    radius: int,
) -> None:
    h, w, _ = img.shape
    for dx in range(-radius, radius + 1):
        for dy in range(-radius, radius + 1):
            if dx * dx + dy * dy > radius * radius:
                continue
            x, y = px + dx, py + dy
            ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            img[y[ok], x[ok]] = color


def birdseye(view: EpisodeView, size: int = IMAGE_SIZE) -> npt.NDArray[np.uint8]:
    """(size, size, 3) uint8 bird's-eye view of the episode so far."""
    img = np.full((size, size, 3), 250, dtype=np.uint8)
    gt = view.gt
    det = view.detected
    shown = max(view.steps, 1)
    pts: list[npt.NDArray[np.float64]] = [gt[:, [X, Z]], view.meas[det][:, [X, Z]].astype(np.float64)]
    allp = np.concatenate([p for p in pts if p.shape[0]], axis=0)
    centre = allp.mean(axis=0)
    half = max(float(np.abs(allp - centre).max()) * 1.2, 5.0)

    def to_px(p: npt.NDArray[np.floating]) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
        u = ((p[:, 0] - centre[0]) / half * 0.5 + 0.5) * (size - 1)
        v = (0.5 - (p[:, 1] - centre[1]) / half * 0.5) * (size - 1)
        return u.round().astype(np.int64), v.round().astype(np.int64)

    # grid lines every 5 m
    for g in np.arange(np.floor((centre[0] - half) / 5) * 5, centre[0] + half, 5.0):
        u = round(float(((g - centre[0]) / half * 0.5 + 0.5) * (size - 1)))
        if 0 <= u < size:
            img[:, u] = 225
    for g in np.arange(np.floor((centre[1] - half) / 5) * 5, centre[1] + half, 5.0):
        v = round(float((0.5 - (g - centre[1]) / half * 0.5) * (size - 1)))
        if 0 <= v < size:
            img[v, :] = 225
    _draw(img, *to_px(gt[:, [X, Z]]), GT_COLOR, 2)
    seen = det.copy()
    seen[shown:] = False
    if seen.any():
        _draw(img, *to_px(view.meas[seen][:, [X, Z]]), DET_COLOR, 2)
    if view.steps > 0:
        _draw(img, *to_px(view.estimates[: view.steps][:, [X, Z]]), EST_COLOR, 1)
    return img
