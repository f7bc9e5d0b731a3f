"""``KalPoseResidual-v0`` (kalpose_env.rl_wrappers): the action 0 is ``raw`` exactly, the relative
reward is the env's minus the anchor's, the batched evaluation is what stepping gives, the
observation is finite and O(1), bad input is refused, and SB3 (Monitor, VecNormalize, PPO) runs on it."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import kalpose_env
from agents import make_agent
from kalpose_env.env import KalPoseEnv
from kalpose_env.metrics import paper_loss
from kalpose_env.rl_wrappers import (
    RESIDUAL_SCALE,
    RelativeObservation,
    ResidualAction,
    anchors,
    make_rl_env,
    residual_estimates,
)
from kalpose_env.windows import build_windows


@pytest.fixture(scope="module")
def ds() -> Any:
    return build_windows("synthetic", "mono", split="subval").spread(40)


def _run(
    env: gym.Env[Any, Any], policy: Any, index: int
) -> tuple[np.ndarray, list[dict[str, Any]], list[float]]:
    obs, _ = env.reset(options={"index": index})
    infos, rewards, done = [], [], False
    while not done:
        obs, r, done, _, info = env.step(policy(obs))
        infos.append(info)
        rewards.append(float(r))
    return infos[-1]["estimates"], infos, rewards


def test_action_zero_is_raw_and_relative_reward_is_zero(ds: Any) -> None:
    env = make_rl_env(dataset=ds, relative_reward=True)
    raw = make_agent("raw").estimate(ds)
    for i in range(ds.n_windows):
        est, infos, rewards = _run(env, lambda o: np.zeros(4, np.float32), i)
        np.testing.assert_allclose(est, raw[i], rtol=0, atol=1e-5)  # the float32 of raw
        assert rewards == [0.0] * ds.window
        env_return = sum(info["env_reward"] for info in infos)
        assert env_return == pytest.approx(-paper_loss(est, ds.gt[i]).sum(), rel=1e-9)


def test_relative_reward_keeps_the_env_reward_apart(ds: Any) -> None:
    env = make_rl_env(dataset=ds, relative_reward=True)
    rng = np.random.default_rng(1)
    est, infos, rewards = _run(env, lambda o: rng.uniform(-1, 1, 4).astype(np.float32), 3)
    for r, info in zip(rewards, infos, strict=True):
        assert r == pytest.approx(info["env_reward"] - info["anchor_reward"])
        ref = np.asarray(info["anchor"], np.float32).astype(np.float64)
        assert info["anchor_reward"] == pytest.approx(-float(paper_loss(ref, info["gt"])))
    # Every estimate lies within the residual box around its anchor.
    dev = np.abs(est - np.array([info["anchor"] for info in infos]))
    assert np.all(dev <= np.array(RESIDUAL_SCALE) + 1e-4)


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_batched_estimates_equal_stepping(ds: Any, direction: str) -> None:
    w = np.random.default_rng(0).normal(
        0, 0.05, (RelativeObservation(KalPoseEnv(dataset=ds)).observation_space.shape[0], 4)
    )

    def policy(obs: np.ndarray) -> np.ndarray:
        return np.tanh(obs @ w).astype(np.float32)

    batched = residual_estimates(policy, ds, direction)
    env = make_rl_env(dataset=ds, direction=direction)
    for i in range(0, ds.n_windows, 3):
        est, _, _ = _run(env, policy, i)
        np.testing.assert_array_equal(est, batched[i])


def test_observation_is_anchor_centred_and_bounded(ds: Any) -> None:
    env = make_rl_env(dataset=ds)
    t = ds.window
    for i in (0, 7, 19):
        obs, _ = env.reset(options={"index": i})
        done, k = False, 0
        while not done:
            assert obs.dtype == np.float32 and obs.shape == env.observation_space.shape
            assert np.all(np.isfinite(obs)) and env.observation_space.contains(obs)
            offsets = obs[: (2 * t - 1) * 5].reshape(2 * t - 1, 5)
            # Slot T-1 is offset 0, the current frame: zero relative pose when it is detected.
            if ds.detected[i, k]:
                assert offsets[t - 1, 4] == 1.0 and np.all(offsets[t - 1, :4] == 0.0)
            assert offsets[:, 4].sum() == ds.detected[i].sum()  # every visible frame in one slot
            assert obs[-4] == pytest.approx(k / (t - 1))
            obs, _, done, _, _ = env.step(np.zeros(4, np.float32))
            k += 1


def test_anchor_of_a_missed_frame_is_the_mean_substitution(ds: Any) -> None:
    from kalpose_env.windows import mean_substitute

    det = ds.detected
    w = np.where(det[..., None], ds.meas, 0.0)
    for k in range(ds.window):
        a = anchors(w, det, np.full(ds.n_windows, k), det[:, k])
        np.testing.assert_allclose(a, mean_substitute(w, det)[:, k])


def test_checkers_and_registration(ds: Any) -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(kalpose_env.RESIDUAL_ENV_ID, dataset=ds, relative_reward=True)
    check_env(make_rl_env(dataset=ds), skip_render_check=True)
    sb3_check_env(make_rl_env(dataset=ds, relative_reward=True))
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    with pytest.raises(TypeError, match="spilt"):
        gym.make(kalpose_env.RESIDUAL_ENV_ID, spilt="subval")


def test_bad_input_is_refused(ds: Any) -> None:
    with pytest.raises(ValueError, match="residual_scale"):
        make_rl_env(dataset=ds, residual_scale=(1.0, 0.5, -5.0, 0.1))
    with pytest.raises(ValueError, match="residual_scale"):
        make_rl_env(dataset=ds, residual_scale=(1.0, 0.5))
    with pytest.raises(ValueError, match="obs_scale"):
        make_rl_env(dataset=ds, obs_scale=(1.0, np.nan, 1.0))
    with pytest.raises(ValueError, match="clip"):
        make_rl_env(dataset=ds, clip=0.0)
    with pytest.raises(TypeError, match="KalPose-v0"):
        ResidualAction(gym.make("CartPole-v1"))
    with pytest.raises(TypeError, match="not both"):
        make_rl_env(env=KalPoseEnv(dataset=ds), split="subval")
    env = make_rl_env(dataset=ds)
    with pytest.raises(RuntimeError, match="reset"):
        ResidualAction(KalPoseEnv(dataset=ds)).step(np.zeros(4, np.float32))
    env.reset(seed=0)
    for bad in (np.zeros(3), np.zeros((2, 2)), np.array([0, 0, np.nan, 0]), np.zeros(4, complex)):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)


def test_sb3_ppo_with_monitor_and_vecnormalize(ds: Any) -> None:
    """The README's recipe runs: make_vec_env (Monitor inside), VecNormalize on the reward, PPO."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    n = 2
    venv = make_vec_env(
        kalpose_env.RESIDUAL_ENV_ID,
        n_envs=n,
        seed=0,
        env_kwargs={"dataset": ds, "shards": n, "sampling": "random", "relative_reward": True},
    )
    venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=0.0)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, gamma=0.0, seed=0, device="cpu")
    model.learn(256)
    assert len(model.ep_info_buffer) >= 256 // ds.window - n  # Monitor saw whole episodes
    assert all(e["l"] == ds.window for e in model.ep_info_buffer)
    est = residual_estimates(lambda o: model.predict(o, deterministic=True)[0], ds)
    assert est.shape == ds.gt.shape and np.all(np.isfinite(est))
