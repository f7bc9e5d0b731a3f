"""Metrics against hand-computed values (DESIGN.md definitions, wrap first)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kalpose_env.geometry import angle_diff, heading_flip, wrap_angle
from kalpose_env.metrics import evaluate, paper_loss, protocol_mask, summarize


def test_wrap_angle_range_and_values() -> None:
    a = np.array([0.0, math.pi, -math.pi, 3 * math.pi, 7.0, -7.0])
    w = wrap_angle(a)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    np.testing.assert_allclose(w[[0, 1, 2, 3]], [0.0, -math.pi, -math.pi, -math.pi])
    np.testing.assert_allclose(w[4], 7.0 - 2 * math.pi)
    np.testing.assert_allclose(angle_diff(0.1, -0.1), 0.2)
    np.testing.assert_allclose(angle_diff(math.pi - 0.1, -math.pi + 0.1), -0.2, atol=1e-12)
    np.testing.assert_allclose(heading_flip(0.5), 0.5 - math.pi)


def test_summary_hand_computed() -> None:
    gt = np.array([[3.0, 0.0, 4.0, 0.0], [0.0, 0.0, 10.0, 0.0], [0.0, 0.0, 20.0, 1.0]])
    est = np.array([[3.0, 0.0, 5.0, 0.2], [1.0, 0.0, 10.0, math.pi], [0.0, 0.0, 20.0, 1.05]])
    s = summarize(est, gt)
    # ARED: 1/5, 1/10, 0 -> mean 0.1 -> 10 %
    assert s["ared_pct"] == pytest.approx(10.0)
    # yaw errors 0.2, pi, 0.05: < pi/6 -> 2 of 3; < pi/18 (0.1745) -> 1 of 3
    assert s["acc_pi6_pct"] == pytest.approx(200 / 3)
    assert s["acc_pi18_pct"] == pytest.approx(100 / 3)
    assert s["mederr_deg"] == pytest.approx(math.degrees(0.2))
    mse = np.mean([1.0, 0.04, 1.0, math.pi**2, 0.0025] + [0.0] * 7)
    assert s["mse_db"] == pytest.approx(10 * math.log10(mse))
    assert s["n_frames"] == 3


def test_yaw_error_wraps_first_for_large_differences() -> None:
    """|Δyaw| > 2π must not count as a hit: 2π + 3 rad is 3 rad away after wrapping."""
    gt = np.array([[1.0, 0.0, 10.0, 0.0]])
    est = np.array([[1.0, 0.0, 10.0, 2 * math.pi + 3.0]])
    s = summarize(est, gt)
    assert s["acc_pi6_pct"] == 0.0
    assert s["mederr_deg"] == pytest.approx(math.degrees(3.0))
    est2 = np.array([[1.0, 0.0, 10.0, 4 * math.pi + 0.01]])
    assert summarize(est2, gt)["acc_pi18_pct"] == 100.0


def test_paper_loss_and_protocols() -> None:
    gt = np.array([[0.0, 0.0, 10.0, 0.0], [0.0, 0.0, 50.0, 0.0]])
    est = np.array([[1.0, -1.0, 10.5, math.pi], [0.0, 0.0, 50.0, 0.0]])
    np.testing.assert_allclose(paper_loss(est, gt), [2.5 + 2.0, 0.0])
    det = np.array([True, False])
    assert summarize(est, gt, protocol_mask(det, "detected"))["n_frames"] == 1
    with pytest.raises(ValueError, match="valid: detected, all"):
        protocol_mask(det, "some")
    res = evaluate(est[None], gt[None], det[None], gt[None, :, 2], np.array([[0, 2]]), "all")
    assert res["n_frames"] == 2
    assert res["by_depth"]["0-40m"]["n_frames"] == 1  # type: ignore[index]
    assert res["by_depth"]["40m+"]["ared_pct"] == 0.0  # type: ignore[index]
    assert res["by_occlusion"]["2"]["n_frames"] == 1  # type: ignore[index]
    assert math.isnan(res["by_occlusion"]["3"]["ared_pct"])  # type: ignore[index]
