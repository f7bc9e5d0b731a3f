"""Hit-or-miss metrics and rewards (issue #18): closed-form IoU thresholds, the ``acc`` thresholds,
KalPose-v0 / KalPoseTuning-v0 ``reward=`` and the checkers for each reward."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

from kalpose_env.env import KalPoseEnv
from kalpose_env.metrics import (
    ACC_TRANSLATION_THRESHOLD,
    REWARDS,
    acc_hit,
    evaluate,
    frame_reward,
    iou3d_hit,
    paper_loss,
    summarize,
)
from kalpose_env.windows import build_windows

DIMS = np.array([1.5, 1.6, 4.0])  # h, w, l
GT = np.array([2.0, 1.6, 20.0, 0.0])  # yaw 0: the length axis is x
DZ1 = np.array([0.0, 0.0, 1.0, 0.0])  # 1 m deeper: 4.95 % of |t| = 20.2 m, 1 m > 0.28 m across the width


def _limit(size: float) -> float:
    """Largest shift along an axis of extent ``size`` with IoU (size − s)/(size + s) > 0.7."""
    return size * 0.3 / 1.7


@pytest.mark.parametrize(
    ("axis", "size"), [(0, 4.0), (2, 1.6), (1, 1.5)], ids=["x along length", "z across width", "y height"]
)
def test_iou3d_hit_threshold_is_closed_form(axis: int, size: float) -> None:
    """A box shifted by s along one of its axes has IoU (d − s)/(d + s): a hit iff s < 0.3 d / 1.7."""
    lim = _limit(size)
    shifts = np.array([0.0, lim - 1e-3, lim + 1e-3, -(lim - 1e-3), 2 * size])
    est = np.tile(GT, (len(shifts), 1))
    est[:, axis] += shifts
    got = iou3d_hit(est, np.tile(GT, (len(shifts), 1)), np.tile(DIMS, (len(shifts), 1)))
    np.testing.assert_array_equal(got, [True, True, False, True, False])


def test_iou3d_hit_yaw_and_shapes() -> None:
    """A quarter turn of a 1.6 × 4 car keeps IoU 1.6² / (2·6.4 − 1.6²) = 0.25: a miss; a half turn
    is the same box (a hit); (N, T, ·) inputs keep their leading shape."""
    turns = np.array([0.0, math.pi / 2, math.pi])
    est = np.tile(GT, (3, 1))
    est[:, 3] += turns
    got = iou3d_hit(est.reshape(1, 3, 4), np.tile(GT, (1, 3, 1)), np.tile(DIMS, (1, 3, 1)))
    assert got.shape == (1, 3)
    np.testing.assert_array_equal(got[0], [True, False, True])
    with pytest.raises(ValueError, match="dims"):
        iou3d_hit(est, est, DIMS[None])


def test_acc_hit_thresholds() -> None:
    """Yaw error < π/18 (wrapped) and relative translation error < 5 %."""
    assert ACC_TRANSLATION_THRESHOLD == 0.05
    norm = float(np.linalg.norm(GT[:3]))
    est = np.tile(GT, (5, 1))
    est[1, 3] += math.pi / 18 - 1e-3
    est[2, 3] += math.pi / 18 + 1e-3
    est[3, 2] += 0.049 * norm  # along z: |Δt| / |t| = 4.9 %
    est[4, 2] += 0.051 * norm
    np.testing.assert_array_equal(acc_hit(est, np.tile(GT, (5, 1))), [True, True, False, True, False])
    wrapped = GT + np.array([0, 0, 0, 2 * math.pi + 0.01])
    assert bool(acc_hit(wrapped[None], GT[None])[0])


def test_frame_reward_kinds() -> None:
    est = np.stack([GT, GT + DZ1])
    gt = np.tile(GT, (2, 1))
    dims = np.tile(DIMS, (2, 1))
    np.testing.assert_array_equal(frame_reward("paper", est, gt), -paper_loss(est, gt))
    np.testing.assert_array_equal(frame_reward("iou3d", est, gt, dims), [1.0, 0.0])
    np.testing.assert_array_equal(frame_reward("acc", est, gt), [1.0, 1.0])  # 1 m at 20.2 m: 4.95 %
    with pytest.raises(ValueError, match="valid: paper, iou3d, acc"):
        frame_reward("ap", est, gt)
    with pytest.raises(ValueError, match="dims"):
        frame_reward("iou3d", est, gt)


def test_summarize_and_evaluate_carry_hit_rates() -> None:
    """Rates in percent over the selected frames; NaN without sizes; the paper metrics unchanged."""
    half_turn = np.array([0.0, 0.0, 0.0, math.pi])  # the same box (an IoU hit), yaw error π (an acc miss)
    est = np.stack([GT, GT + DZ1, GT + half_turn, GT + np.array([0.1, 0.0, 0.0, 0.0])])
    gt = np.tile(GT, (4, 1))
    dims = np.tile(DIMS, (4, 1))
    s = summarize(est, gt, dims=dims)
    assert s["iou3d_hit_pct"] == pytest.approx(75.0)  # the 1 m depth shift is the miss
    assert s["acc_hit_pct"] == pytest.approx(75.0)  # the half turn is the miss
    plain = summarize(est, gt)
    assert math.isnan(plain["iou3d_hit_pct"]) and plain["acc_hit_pct"] == s["acc_hit_pct"]
    assert {k: plain[k] for k in plain if "hit" not in k} == {k: s[k] for k in s if "hit" not in k}
    det = np.array([[True, True, False, False]])
    res = evaluate(
        est[None], gt[None], det, gt[None, :, 2], np.zeros((1, 4), int), "detected", dims=dims[None]
    )
    assert res["iou3d_hit_pct"] == pytest.approx(50.0) and res["acc_hit_pct"] == pytest.approx(100.0)
    assert res["by_depth"]["0-40m"]["iou3d_hit_pct"] == pytest.approx(50.0)  # type: ignore[index]
    assert math.isnan(res["by_depth"]["40m+"]["iou3d_hit_pct"])  # type: ignore[index]


# ------------------------------------------------------------------ the envs


@pytest.fixture(scope="module")
def ds():
    return build_windows("synthetic", "mono", split="subval").spread(30)


@pytest.mark.parametrize("reward", REWARDS)
def test_env_reward_closed_form(ds, reward: str) -> None:
    """Acting the true pose scores the best reward of each kind; a 1.5 m depth error scores the
    metric's value of that error, on every frame (detected or not)."""
    env = KalPoseEnv(dataset=ds, reward=reward)
    DZ15 = 1.5 * DZ1
    i = 3
    env.reset(options={"index": i})
    gt, dims = ds.gt[i].astype(np.float64), ds.dims[i].astype(np.float64)
    rewards = []
    for k in range(ds.window):
        a = gt[k] + (DZ15 if k % 2 else 0.0)
        _, r, term, _, info = env.step(a.astype(np.float32))
        rewards.append(r)
    a_all = np.where(np.arange(ds.window)[:, None] % 2, gt + DZ15, gt).astype(np.float32)
    want = frame_reward(reward, a_all.astype(np.float64), gt, dims)
    np.testing.assert_allclose(rewards, want, rtol=1e-6, atol=1e-6)
    if reward == "iou3d":
        np.testing.assert_array_equal(rewards, np.arange(ds.window) % 2 == 0)  # 1.5 m > 0.7 · w
    assert term and "iou3d_hit_pct" in info["episode_metrics"]["all"]


def test_env_paper_reward_is_the_default_and_unknown_is_refused(ds) -> None:
    env, paper = KalPoseEnv(dataset=ds), KalPoseEnv(dataset=ds, reward="paper")
    assert env.reward == "paper"
    rng = np.random.default_rng(0)
    env.reset(options={"index": 1}), paper.reset(options={"index": 1})
    for _ in range(ds.window):
        a = rng.normal(0, 5, 4).astype(np.float32)
        assert env.step(a)[1] == paper.step(a)[1]
    with pytest.raises(ValueError, match="unknown reward 'iou'"):
        KalPoseEnv(dataset=ds, reward="iou")


@pytest.mark.parametrize("reward", REWARDS)
def test_checkers_pass_for_each_reward(ds, reward: str) -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    import agents.rl_tuned  # noqa: F401  (registers KalPoseTuning-v0)

    check_env(gym.make("KalPose-v0", dataset=ds, reward=reward).unwrapped)
    sb3_check_env(KalPoseEnv(dataset=ds, reward=reward))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tuning = gym.make("KalPoseTuning-v0", scenario="synthetic-mono", dataset=ds, reward=reward)
    check_env(tuning.unwrapped)
    assert tuning.unwrapped.reward == reward


def test_tuning_env_hit_reward_and_relative_reward(ds) -> None:
    """KalPoseTuning-v0 reward=iou3d is the hit of the filter's estimate; relative to the base
    filter it is hit − base hit, and with action 0 (the base filter itself) always 0."""
    from agents.rl_tuned import KalPoseTuningEnv

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = KalPoseTuningEnv(scenario="synthetic-mono", dataset=ds, reward="iou3d")
        rel = KalPoseTuningEnv(scenario="synthetic-mono", dataset=ds, reward="iou3d", relative_reward=True)
    env.reset(options={"index": 5})
    rel.reset(options={"index": 5})
    zero = np.zeros(4, np.float32)
    for _ in range(ds.window):
        _, r, _, _, info = env.step(zero)
        _, rr, _, _, rinfo = rel.step(zero)
        assert r in (0.0, 1.0) and rr == 0.0 and rinfo["base_reward"] == r
    est = info["estimates"]
    np.testing.assert_array_equal(
        info["episode_metrics"]["all"]["iou3d_hit_pct"],
        summarize(est, ds.gt[5], dims=ds.dims[5])["iou3d_hit_pct"],
    )
    with pytest.raises(ValueError, match="reward='acc' but the given KalPose-v0 env has reward='paper'"):
        KalPoseTuningEnv(KalPoseEnv(dataset=ds), scenario="synthetic-mono", reward="acc")
