"""The ``rgb_array`` bird's-eye view: a useful size, equal scales, axes with labels and a legend."""

from __future__ import annotations

import numpy as np

from kalpose_env.render import DET_COLOR, EST_COLOR, GT_COLOR, IMAGE_SIZE, EpisodeView, birdseye


def _view(steps: int) -> EpisodeView:
    t = 20
    s = np.linspace(0.0, 10.0, t)
    gt = np.stack([s, np.full(t, 1.5), 20.0 + s, np.zeros(t)], axis=1)  # a 45° line in x–z
    meas = gt + np.array([0.3, 0.0, -0.4, 0.0])
    est = np.zeros_like(gt)
    est[:steps] = gt[:steps] + 0.1
    return EpisodeView(gt=gt, meas=meas, detected=np.ones(t, bool), estimates=est, steps=steps)


def _near(img: np.ndarray, color: tuple[int, int, int], tol: float = 25.0) -> np.ndarray:
    return np.linalg.norm(img.astype(float) - np.array(color, float), axis=-1) < tol


def test_size_colours_and_equal_scales() -> None:
    img = birdseye(_view(12))
    assert img.shape == (IMAGE_SIZE, IMAGE_SIZE, 3) and img.dtype == np.uint8 and IMAGE_SIZE >= 400
    assert IMAGE_SIZE % 16 == 0  # what video encoders want
    for color in (GT_COLOR, DET_COLOR, EST_COLOR):
        assert _near(img, color).sum() > 20, color
    # The ground truth runs at 45° in metres: equal scales keep it at 45° in pixels.
    plot = _near(img, GT_COLOR, 20.0)
    plot[int(0.85 * IMAGE_SIZE) :] = False  # leave out the legend's sample line below the axes
    ys, xs = np.nonzero(plot)
    slope = np.polyfit(xs.astype(float), ys.astype(float), 1)[0]
    assert abs(slope + 1.0) < 0.05, slope


def test_axes_labels_and_legend_are_drawn() -> None:
    img = birdseye(_view(5)).astype(int)
    dark = img.sum(axis=-1) < 450  # text (antialiased) and axis lines; the background is white
    h = img.shape[0]
    assert dark[int(0.9 * h) :, :].sum() > 400  # x tick labels, x label and the legend below
    assert dark[:, : int(0.12 * h)].sum() > 150  # y tick labels and y label on the left
    assert dark[: int(0.06 * h), :].sum() > 100  # the title (step and error)
    # Frames of one episode share the axes: the grid and ticks do not move between steps.
    a, b = birdseye(_view(3)), birdseye(_view(15))
    left = slice(0, int(0.12 * h))
    assert np.array_equal(a[:, left], b[:, left])
