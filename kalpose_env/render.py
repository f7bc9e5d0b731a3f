"""Rendering of KalPose-v0: an ANSI text row per step and an RGB bird's-eye view.

The renderer is handed what it draws, an :class:`EpisodeView` (the env builds one in
``KalPoseEnv.render``); it knows nothing of the env. The bird's-eye view (``rgb_array``,
:data:`IMAGE_SIZE` pixels square) looks down on the camera's x–z plane with **equal scales** on
both axes (metres, x right, z forward): ground truth in green, the detections shown so far as red
crosses, the agent's estimates so far in blue (the current one ringed), axes with tick labels, a
legend below the plot and the step and error in the title. The axis limits are those of the
whole window, so the frames of one episode share them (a video does not jump). It is drawn with
matplotlib's Agg canvas (no pyplot state, no window): about 0.1 s a frame, a debugging and
video tool rather than something to call in a training loop.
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


#: Side of the ``rgb_array`` image in pixels (a multiple of 16, as video encoders want).
IMAGE_SIZE: Final[int] = 480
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


def _rgb(color: tuple[int, int, int]) -> tuple[float, float, float]:
    return (color[0] / 255, color[1] / 255, color[2] / 255)


def birdseye(view: EpisodeView, size: int = IMAGE_SIZE) -> npt.NDArray[np.uint8]:
    """(size, size, 3) uint8 bird's-eye view of the episode so far (module doc)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(size / dpi, size / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_axes((0.15, 0.17, 0.8, 0.75))
    gt, det = view.gt, view.detected
    shown = max(view.steps, 1)
    seen = det.copy()
    seen[shown:] = False
    pts = [gt[:, [X, Z]], view.meas[det][:, [X, Z]].astype(np.float64)]
    allp = np.concatenate([p for p in pts if p.shape[0]], axis=0)
    centre = allp.mean(axis=0)
    half = max(float(np.abs(allp - centre).max()) * 1.15, 3.0)
    ax.plot(gt[:, X], gt[:, Z], "-", color=_rgb(GT_COLOR), lw=2.5, label="ground truth")
    meas = view.meas[seen]
    ax.plot(meas[:, X], meas[:, Z], "x", color=_rgb(DET_COLOR), ms=7, mew=1.6, label="detections")
    est = view.estimates[: view.steps]
    ax.plot(est[:, X], est[:, Z], "o-", color=_rgb(EST_COLOR), ms=4, lw=1.2, label="estimates")
    if view.steps > 0:
        ax.plot(est[-1:, X], est[-1:, Z], "o", ms=11, mfc="none", mec=_rgb(EST_COLOR), mew=1.8)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("z (m, forward)")
    ax.grid(alpha=0.3)
    k = max(view.steps - 1, 0)
    title = f"step {view.steps} of {len(gt)}"
    if view.steps > 0:
        err = float(np.linalg.norm(view.estimates[k, :3] - gt[k, :3]))
        title += f" · error {err:.2f} m"
    ax.set_title(title, fontsize=10)
    fig.legend(loc="lower center", ncol=3, fontsize=8, frameon=False, bbox_to_anchor=(0.55, 0.005))
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img
