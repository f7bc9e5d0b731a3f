"""Agents filtering in the world frame (agents.frame): identities, the moved noise, env stepping."""

from __future__ import annotations

import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agents import make_agent
from agents.base import OBS_EGO, OBS_WINDOW_EGO
from agents.frame import WorldFrameAgent, default_frame, world_estimate
from agents.kalman.estimate import estimate_poses
from agents.kalman.models import MONO_NOISE
from agents.kalman.params import default_settings, spec_for
from kalpose_env.ego import identity_poses, poses_to_camera, poses_to_world
from kalpose_env.env import BidirectionalEpisodes, KalPoseEnv
from kalpose_env.geometry import YAW, wrap_angle
from kalpose_env.windows import build_windows

KF_AGENTS = ("kf-cv", "kf-ca", "rts-cv", "kf-cv-tuned", "rts-cv-tuned")


@pytest.fixture(autouse=True)
def _quiet() -> Any:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*normalized.*")
        yield


@pytest.fixture(scope="module")
def kitti(kitti_root: Path) -> Any:
    ds = build_windows("kitti", "mono", split="subval", kitti_root=kitti_root)
    turning = np.abs(ds.T_world_cam[:, -1, 0, 2] - ds.T_world_cam[:, 0, 0, 2]) > 0.05
    assert turning.sum() > 20  # windows where the ego turns by more than ~3°
    return ds.subset(np.flatnonzero(turning)[::7][:24])


def _agree(a: np.ndarray, b: np.ndarray, atol: float) -> None:
    np.testing.assert_allclose(a[..., :YAW], b[..., :YAW], rtol=0, atol=atol)
    np.testing.assert_allclose(wrap_angle(a[..., YAW] - b[..., YAW]), 0.0, atol=atol)


@pytest.mark.parametrize("name", ["raw", "kf-true", "rts-true", "kf-cv", "rts-cv-tuned", "deepkalpose"])
def test_linear_gaussian_world_is_bit_identical(name: str) -> None:
    ds = build_windows("linear-gaussian", split="subval", n_tracks=200)
    cam = make_agent(name, scenario="linear-gaussian", model=ds.model, frame="camera")
    world = make_agent(name, scenario="linear-gaussian", model=ds.model, frame="world")
    assert isinstance(world, WorldFrameAgent) and world.frame == "world" and cam.frame == "camera"
    assert world.name == name
    assert np.array_equal(world.estimate(ds), cam.estimate(ds))


@pytest.mark.parametrize("name", [*KF_AGENTS, "raw", "edlkf-backward", "deepkalpose", "rl-ppo"])
def test_identity_poses_give_the_camera_frame_output(kitti: Any, name: str) -> None:
    """With a still camera the world-frame run is the camera-frame run of the same noise (a tuned
    filter's world-fitted noise), bit for bit; without poses the agent is its camera-frame self."""
    from agents.kalman.agent import KalmanAgent

    still = replace(kitti, T_world_cam=identity_poses(kitti.n_windows, kitti.window))
    cam = make_agent(name, scenario="kitti-mono", frame="camera")
    world = make_agent(name, scenario="kitti-mono", frame="world")
    same_noise = cam
    if isinstance(cam, KalmanAgent) and world.inner.world_spec is not None:
        same_noise = KalmanAgent(world.inner.world_spec, smoother=cam.smoother)
    assert np.array_equal(world.estimate(still), same_noise.estimate(still))
    assert np.array_equal(
        world.estimate_arrays(kitti.meas, kitti.detected), cam.estimate_arrays(kitti.meas, kitti.detected)
    )


@pytest.mark.parametrize("smoother", [False, True])
def test_kf_in_a_turned_frame_is_the_camera_kf_turned(smoother: bool) -> None:
    """A filter whose Q and initial covariance are isotropic in x-z (MONO_NOISE), run in a frame
    turned about the vertical and shifted, with its anisotropic, depth-dependent R moved along
    (``J R(z_cam) Jᵀ``), is exactly the camera-frame filter turned: equivariance. Without moving
    R (or evaluating it at the frame's z instead of the camera depth) it is not."""
    ds = build_windows("synthetic", "mono", split="subval", sequences=[1]).spread(60)
    spec = spec_for(MONO_NOISE, default_settings("synthetic-mono"))
    a, shift = 1.1, np.array([4.0, -0.3, 25.0])
    T = identity_poses(ds.n_windows, ds.window)
    T[..., 0, 0] = T[..., 2, 2] = np.cos(a)
    T[..., 0, 2], T[..., 2, 0] = np.sin(a), -np.sin(a)
    T[..., :3, 3] = shift
    zf = np.where(ds.detected[..., None], poses_to_world(ds.meas, T), 0.0)
    moved = poses_to_camera(estimate_poses(spec, zf, ds.detected, smoother=smoother, T_filter_cam=T), T)
    ref = estimate_poses(spec, ds.meas, ds.detected, smoother=smoother)
    _agree(moved, ref, 1e-8)
    naive = poses_to_camera(estimate_poses(spec, zf, ds.detected, smoother=smoother), T)
    assert np.abs(naive[..., :3] - ref[..., :3]).max() > 0.1


def test_parked_car_from_a_turning_ego_is_exact_in_the_world() -> None:
    """Noise-free detections of a parked car seen from an ego driving a curve: in the world frame
    the measurements are constant, so a CV filter / smoother reproduces them exactly, while in the
    camera frame it lags the curve."""
    t = 20
    psi = np.linspace(0.0, 0.6, t)  # ego turns 34° in 2 s
    ego = np.stack([8.0 * np.sin(psi), np.zeros(t), 8.0 * (1 - np.cos(psi))], 1)
    T = identity_poses(1, t)
    T[0, :, 0, 0] = T[0, :, 2, 2] = np.cos(psi)
    T[0, :, 0, 2], T[0, :, 2, 0] = np.sin(psi), -np.sin(psi)
    T[0, :, :3, 3] = ego
    car_w = np.array([6.0, 1.6, 30.0, -1.2])
    gt = poses_to_camera(np.broadcast_to(car_w, (1, t, 4)), T)
    det = np.ones((1, t), bool)
    for name in ("kf-cv", "rts-cv"):
        world = make_agent(name, scenario="synthetic-mono", frame="world")
        cam = make_agent(name, scenario="synthetic-mono", frame="camera")
        _agree(world.estimate_world(gt, det, T), gt, 1e-9)
        assert np.abs(cam.estimate_arrays(gt, det)[..., :3] - gt[..., :3]).max() > 0.05


def test_backward_branch_runs_reversed_and_deepkalpose_chooses_in_the_camera(kitti: Any) -> None:
    bwd = make_agent("edlkf-backward", scenario="kitti-mono", frame="world")
    rev = world_estimate(bwd, kitti.meas[:, ::-1], kitti.detected[:, ::-1], kitti.T_world_cam[:, ::-1])
    assert np.array_equal(bwd.estimate(kitti), rev[:, ::-1])
    dkp = make_agent("deepkalpose", scenario="kitti-mono", frame="world")
    fwd = make_agent("edlkf-forward", scenario="kitti-mono", frame="world").estimate(kitti)
    z_first, z_last = kitti.meas[:, 0, 2], kitti.meas[:, -1, 2]
    both = kitti.detected[:, 0] & kitti.detected[:, -1]
    expect = np.where((z_last < z_first)[:, None, None], bwd.estimate(kitti), fwd)
    assert np.array_equal(dkp.estimate(kitti)[both], expect[both])


def test_world_frame_helps_on_parked_heavy_kitti_windows(kitti: Any) -> None:
    """On turning windows the world frame lowers the constant-velocity smoother's error."""
    from kalpose_env.metrics import relative_translation_error

    cam = make_agent("rts-cv", scenario="kitti-mono", frame="camera").estimate(kitti)
    world = make_agent("rts-cv", scenario="kitti-mono", frame="world").estimate(kitti)
    d = kitti.detected
    assert (
        relative_translation_error(world, kitti.gt)[d].mean()
        < relative_translation_error(cam, kitti.gt)[d].mean()
    )


def test_env_exposes_the_ego_pose_and_passes_the_checkers(kitti: Any) -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    plain = KalPoseEnv(dataset=kitti)
    assert OBS_EGO not in plain.observation_space.spaces  # the default observation is unchanged
    for kw in ({}, {"context": "causal", "direction": "backward", "sampling": "random"}):
        env = KalPoseEnv(dataset=kitti, ego_pose=True, **kw)
        check_env(env)
    sb3_check_env(KalPoseEnv(dataset=kitti, ego_pose=True))
    env = KalPoseEnv(dataset=kitti, ego_pose=True, context="causal")
    obs, _ = env.reset(options={"index": 3})
    np.testing.assert_allclose(obs[OBS_EGO], kitti.T_world_cam[3, 0], atol=1e-4)
    assert np.array_equal(obs[OBS_WINDOW_EGO][1:], identity_poses(kitti.window - 1).astype(np.float32))
    obs, *_ = env.step(np.zeros(4, np.float32))
    np.testing.assert_allclose(obs[OBS_WINDOW_EGO][:2], kitti.T_world_cam[3, :2], atol=1e-4)
    # without ego poses a world-frame agent steps in the camera frame (and says so)
    obs = plain.reset(options={"index": 2})[0]
    cam_action, _ = make_agent("kf-cv", scenario="kitti-mono", frame="camera").predict(obs)
    with pytest.warns(UserWarning, match="ego_pose=True"):
        action, _ = make_agent("kf-cv", scenario="kitti-mono", frame="world").predict(obs)
    assert np.array_equal(action, cam_action)


def _rollout(env: Any, agent: Any, state: Any) -> tuple[Any, dict[str, Any]]:
    obs, _ = env.reset()
    start, done, info = np.array([True]), False, {}
    while not done:
        a, state = agent.predict(obs, state, start)
        start = np.array([False])
        obs, _, done, _, info = env.step(a)
    return state, info


@pytest.mark.parametrize("name", ["raw", "kf-cv-tuned", "rts-cv-tuned", "edlkf-forward", "rl-ppo"])
def test_stepping_the_env_equals_the_batched_world_estimate(kitti: Any, name: str) -> None:
    agent = make_agent(name, scenario="kitti-mono", frame="world")
    ds = kitti.subset(np.arange(6))
    env = KalPoseEnv(dataset=ds, ego_pose=True)
    batched = agent.estimate(ds)
    state = None
    for i in range(ds.n_windows):
        state, info = _rollout(env, agent, state)
        _agree(info["estimates"], batched[i], 2e-3)


def test_deepkalpose_stepping_equals_batched_in_the_world(kitti: Any) -> None:
    agent = make_agent("deepkalpose", scenario="kitti-mono", frame="world")
    ds = kitti.subset(np.arange(4))
    env = BidirectionalEpisodes(KalPoseEnv(dataset=ds, ego_pose=True), cob=agent.inner.cob)
    batched = agent.estimate(ds)
    state = None
    for i in range(ds.n_windows):
        state, _ = _rollout(env, agent, state)  # forward episode
        state, info = _rollout(env, agent, state)  # backward episode, combined by the COB
        _agree(info["combined"], batched[i], 2e-3)


def test_frame_arguments_and_defaults() -> None:
    with pytest.raises(ValueError, match="unknown frame 'moon'"):
        make_agent("kf-cv", frame="moon")
    for name in ("raw", "kf-ca", "deepkalpose", "edlkf-forward", "rl-ppo"):
        assert default_frame(name) == "camera" and make_agent(name, scenario="kitti-mono").frame == "camera"
    for name in ("kf-cv", "rts-cv", "kf-cv-tuned", "rts-cv-tuned"):
        assert default_frame(name) == "world" and make_agent(name, scenario="kitti-mono").frame == "world"


@pytest.mark.parametrize("name,objective", [("kf-cv-tuned", "paper-kf"), ("rts-cv-tuned", "paper-rts")])
def test_tuned_world_agents_run_with_their_world_fit(kitti: Any, name: str, objective: str) -> None:
    from agents.kalman.estimate import estimate_poses_world
    from agents.kalman.params import fit_cost, load_tuned

    world = make_agent(name, scenario="kitti-mono")
    cam = make_agent(name, scenario="kitti-mono", frame="camera")
    stored = load_tuned("kitti-mono@world", "cv", objective)
    assert stored is not None and world.inner.world_spec is not None
    assert np.array_equal(world.inner.world_spec.Q, spec_for(*stored).Q)
    assert not np.array_equal(world.inner.world_spec.Q, cam.spec.Q)  # fitted apart
    ref = estimate_poses_world(
        spec_for(*stored), kitti.meas, kitti.detected, kitti.T_world_cam, smoother=cam.smoother
    )
    assert np.array_equal(world.estimate(kitti), ref)
    assert world.training_cost() == fit_cost("kitti-mono@world", "cv", objective)
    assert cam.training_cost() == fit_cost("kitti-mono", "cv", objective)


def test_world_fit_objectives_reduce_to_the_camera_ones_without_ego_motion(kitti: Any) -> None:
    """The world-frame fit (agents.kalman.fit with T_world_cam) scores the filter moved back into
    the camera frame: with identity poses its objectives are the camera-frame ones exactly, and
    with the real poses its paper loss is the one of the world-frame agent's estimates."""
    from agents.kalman.agent import KalmanAgent
    from agents.kalman.fit import mean_paper_loss, negative_loglik, world_inputs
    from agents.kalman.params import load_tuned
    from kalpose_env.metrics import paper_loss

    stored = load_tuned("kitti-mono", "cv", "paper-rts")
    assert stored is not None
    noise, settings = stored
    d = kitti.detected
    eye = identity_poses(kitti.n_windows, kitti.window)
    z, T = world_inputs(kitti.meas, d, eye)
    for smoother in (False, True):
        cam = mean_paper_loss(noise, settings, kitti.meas, d, kitti.gt, smoother=smoother)
        assert mean_paper_loss(noise, settings, z, d, kitti.gt, smoother=smoother, T_filter_cam=T) == cam
    assert negative_loglik(noise, settings, z, d, T) == negative_loglik(noise, settings, kitti.meas, d)
    z, T = world_inputs(kitti.meas, d, kitti.T_world_cam)
    world = WorldFrameAgent(KalmanAgent(spec_for(noise, settings), smoother=True)).estimate(kitti)
    expect = paper_loss(world, kitti.gt)[d].mean()
    assert mean_paper_loss(noise, settings, z, d, kitti.gt, smoother=True, T_filter_cam=T) == pytest.approx(
        expect, rel=1e-12
    )
