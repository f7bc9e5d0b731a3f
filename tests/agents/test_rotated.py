"""The exact world-frame filter for a turning camera (agents.kalman.rotated) against the dense path.

With a camera that turns, the detector noise moved into the filter's frame, ``R_f = J R(z_cam) Jᵀ``,
couples x, y and z; :func:`~agents.kalman.estimate.estimate_poses` then runs the translation and
yaw groups of :func:`~agents.kalman.rotated.rotated_estimate` instead of the dense (d, d) filter.
These tests hold that path to the dense one (``engine="dense"``, :func:`~agents.kalman.filter.kf_filter`
with a measurement frame and :func:`~agents.kalman.smoother.rts_smooth`) to 1e-10 on the poses of
the filter and of the smoother, for every spec family the world-frame agents build (CV / CA, every
yaw order, fixed and depth-dependent R, both heading-flip modes, no yaw wrapping, an exact prior),
with missed frames, NaN frames, windows without any detection and heading flips, and on every
model-based world-frame agent.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from agents import make_agent
from agents.kalman import KFSpec, MotionModel, make_spec, rotated
from agents.kalman import estimate as est
from agents.kalman.estimate import estimate_poses, estimate_poses_world, spec_blocks
from agents.kalman.models import FIXED_NOISE, MONO_NOISE, spec_from_linear_gaussian
from kalpose_env.linear_gaussian import LinearGaussianModel

TOL = 1e-10


def _windows(n: int, t: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame windows at 5–60 m depth with random yaws, heading flips (15 % of frames turned
    by π), 30 % missed frames, a few NaN frames and five windows without any detection."""
    rng = np.random.default_rng(seed)
    z = np.cumsum(rng.normal(scale=0.4, size=(n, t, 4)), axis=1)
    z[..., 2] += rng.uniform(5.0, 60.0, size=(n, 1))
    z[..., 3] = rng.uniform(-np.pi, np.pi, size=(n, 1)) + np.cumsum(rng.normal(scale=0.1, size=(n, t)), 1)
    z[..., 3] += np.where(rng.random((n, t)) < 0.15, np.pi, 0.0)
    det = rng.random((n, t)) > 0.3
    z[rng.random((n, t)) < 0.03, 1] = np.nan
    det[:5] = False
    return z, det


def _turning_poses(n: int, t: int, seed: int, rate: float = 0.08) -> np.ndarray:
    """Ego poses T_world_cam (N, T, 4, 4) of a car that drives and turns about the camera's y axis
    (up to ``rate`` rad a frame), with a small pitch so that R_f mixes all three position axes."""
    rng = np.random.default_rng(seed)
    heading = np.cumsum(rng.uniform(-rate, rate, size=(n, t)), axis=1)
    pitch = rng.normal(scale=0.02, size=(n, t))
    ch, sh, cp, sp = np.cos(heading), np.sin(heading), np.cos(pitch), np.sin(pitch)
    Ry = np.zeros((n, t, 3, 3))
    Ry[..., 0, 0], Ry[..., 0, 2], Ry[..., 1, 1], Ry[..., 2, 0], Ry[..., 2, 2] = ch, sh, 1.0, -sh, ch
    Rx = np.zeros((n, t, 3, 3))
    Rx[..., 0, 0], Rx[..., 1, 1], Rx[..., 1, 2], Rx[..., 2, 1], Rx[..., 2, 2] = 1.0, cp, -sp, sp, cp
    T = np.tile(np.eye(4), (n, t, 1, 1))
    T[..., :3, :3] = Ry @ Rx
    T[..., :3, 3] = np.cumsum(rng.normal(scale=0.8, size=(n, t, 3)), axis=1)
    return T


def _dense_world(spec: KFSpec, z: np.ndarray, det: np.ndarray, T: np.ndarray, smoother: bool) -> np.ndarray:
    """The dense reference of :func:`estimate_poses_world`: the same frame moves around the dense
    (d, d) filter / smoother with the measurement frame of ``T``."""
    valid = det & np.all(np.isfinite(z), -1)
    T_ref = est.relative_to_first(T)
    zw = np.where(valid[..., None], est.poses_to_world(np.nan_to_num(z), T_ref), 0.0)
    out = est.poses_to_camera(
        estimate_poses(spec, zw, valid, smoother=smoother, T_filter_cam=T_ref, engine="dense"), T_ref
    )
    out[~valid.any(axis=1)] = est.pose_fallback(spec)
    return out


def _yaw_aware_diff(a: np.ndarray, b: np.ndarray) -> float:
    d = np.abs(a - b)
    d[..., 3] = np.abs(np.mod(a[..., 3] - b[..., 3] + np.pi, 2 * np.pi) - np.pi)
    return float(np.max(d))


@pytest.fixture
def rotated_calls(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts the calls of rotated_estimate made by estimate_poses (so a test knows the turning-
    camera path ran, not the dense or the translation-only per-axis one)."""
    calls: list[int] = []
    real = rotated.rotated_estimate

    def counted(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(est, "rotated_estimate", counted)
    return calls


SPECS: dict[str, KFSpec] = {
    f"{model}-yaw{yo}-{'mono' if noise is MONO_NOISE else 'fixed'}-{mode}": make_spec(
        MotionModel.named(model, yo), noise, flip_mode=mode
    )
    for model in ("cv", "ca")
    for yo in (0, 1, 2)
    for noise in (MONO_NOISE, FIXED_NOISE)
    for mode in ("prediction", "measurement")
}
SPECS["cv-no-angles"] = make_spec(MotionModel(1), MONO_NOISE, wrap_yaw=False, heading_flip=False)
_TRUE = spec_from_linear_gaussian(LinearGaussianModel())
SPECS["prior-depth-R"] = KFSpec(
    F=_TRUE.F,
    H=_TRUE.H,
    Q=_TRUE.Q,
    R=np.diag([0.04, 0.01, 0.09, 0.01]),
    r_depth=np.array([0.01, 0.002, 0.05, 0.0]),
    m0=np.r_[0.0, 0.0, 20.0, 0.0, 0.0, 0.0, 0.0],
    P0=np.diag([4.0, 1.0, 25.0, 1.0, 4.0, 1.0, 4.0]),
    wrap_yaw=True,
    heading_flip=True,
)


@pytest.mark.parametrize("name", sorted(SPECS))
@pytest.mark.parametrize("smoother", [False, True], ids=["filter", "smoother"])
def test_turning_camera_equals_the_dense_path(name: str, smoother: bool, rotated_calls: list[int]) -> None:
    spec = SPECS[name]
    assert spec_blocks(spec) is not None
    z, det = _windows(n=90, t=12, seed=1)
    T = _turning_poses(90, 12, seed=2)
    fast = estimate_poses_world(spec, z, det, T, smoother=smoother)
    assert rotated_calls, "a turning camera runs the translation / yaw groups"
    dense = _dense_world(spec, z, det, T, smoother)
    assert np.array_equal(np.isnan(fast), np.isnan(dense)) and not np.isnan(fast).any()
    assert _yaw_aware_diff(fast, dense) < TOL


def test_the_turn_couples_the_axes_and_the_flips_happen() -> None:
    """The case above is not a trivial one: R_f has large cross terms between x and z, and the
    heading-flip rule turns the yaw prior on a good share of the updates (dense filter internals)."""
    from agents.kalman.filter import MeasurementFrame, kf_filter

    spec = SPECS["cv-yaw0-mono-prediction"]
    z, det = _windows(n=90, t=12, seed=1)
    T_ref = est.relative_to_first(_turning_poses(90, 12, seed=2))
    frames = MeasurementFrame.from_poses(T_ref)
    A = frames.J[..., :3, :3]
    assert np.max(np.abs(A[..., 0, 2])) > 0.2  # x and z mix by more than 20 % somewhere
    valid = det & np.all(np.isfinite(z), -1)
    zw = np.where(valid[..., None], est.poses_to_world(np.nan_to_num(z), T_ref), 0.0)
    r = kf_filter(zw, valid, spec, T_filter_cam=T_ref)
    assert r.flipped.sum() > 0.05 * r.updated.sum()


@pytest.mark.parametrize("smoother", [False, True], ids=["filter", "smoother"])
def test_long_windows_and_a_fast_turn(smoother: bool) -> None:
    """T = 40 frames of a camera turning up to 0.3 rad a frame (a U-turn in a few frames): the
    rounding of the two paths still agrees to 1e-10 after many steps."""
    spec = SPECS["ca-yaw2-mono-measurement"]
    z, det = _windows(n=40, t=40, seed=5)
    T = _turning_poses(40, 40, seed=6, rate=0.3)
    fast = estimate_poses_world(spec, z, det, T, smoother=smoother)
    assert _yaw_aware_diff(fast, _dense_world(spec, z, det, T, smoother)) < TOL


def test_every_window_missed_after_its_start_and_single_frame_windows() -> None:
    """Edge cases of the recursion: a track seen once (then only predictions), T = 1 windows."""
    spec = SPECS["cv-yaw1-mono-prediction"]
    z, det = _windows(n=30, t=9, seed=8)
    det[:, 1:] = False
    det[:, 0] = True
    z[:, 0] = np.nan_to_num(z[:, 0])
    T = _turning_poses(30, 9, seed=9)
    for smoother in (False, True):
        fast = estimate_poses_world(spec, z, det, T, smoother=smoother)
        assert _yaw_aware_diff(fast, _dense_world(spec, z, det, T, smoother)) < TOL
        one = estimate_poses_world(spec, z[:, :1], det[:, :1], T[:, :1], smoother=smoother)
        assert _yaw_aware_diff(one, _dense_world(spec, z[:, :1], det[:, :1], T[:, :1], smoother)) < TOL


WORLD_AGENTS = [
    ("kf-cv", "kitti-mono"),
    ("rts-cv", "kitti-mono"),
    ("kf-cv-tuned", "kitti-mono"),
    ("rts-cv-tuned", "kitti-mono"),
    ("rts-cv-tuned", "kitti-pointrcnn"),
    ("kf-cv-tuned", "synthetic-mono"),
]


@pytest.mark.parametrize(("name", "scenario"), WORLD_AGENTS, ids=lambda v: str(v))
def test_every_world_frame_kalman_agent_equals_its_dense_path(
    name: str, scenario: str, rotated_calls: list[int]
) -> None:
    """The agents whose default frame is the world (agents.frame.DEFAULT_FRAMES) and that run a
    KF / RTS spec: their estimate_world with a turning camera is the dense world-frame filter of
    their (world-fitted) spec."""
    agent = make_agent(name, scenario=scenario)
    assert agent.frame == "world"
    inner = agent.inner
    spec = inner.world_spec if inner.world_spec is not None else inner.spec
    z, det = _windows(n=60, t=10, seed=12)
    T = _turning_poses(60, 10, seed=13)
    got = agent.estimate_world(z, det, T)
    assert rotated_calls
    assert _yaw_aware_diff(got, _dense_world(spec, z, det, T, inner.smoother)) < TOL
