"""The shared stepping contract of every agent (agents/base.py): episode starts in both Gymnasium
autoreset modes and the checked ``step`` of an observation."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import kalpose_env  # noqa: F401  (registers KalPose-v0)
from agents import make_agent
from agents.base import episode_starts, observation_steps
from kalpose_env.env import KalPoseEnv
from kalpose_env.windows import scenario_windows

SCENARIO = "synthetic-mono"


@pytest.fixture(scope="module")
def windows() -> Any:
    ds = scenario_windows(SCENARIO)
    return ds.subset(np.linspace(0, ds.n_windows - 1, 6).round().astype(np.int64))


def _single_env_return(agent: Any, ds: Any, index: int) -> float:
    env = KalPoseEnv(dataset=ds)
    obs, _ = env.reset(options={"index": index})
    state, start, total = None, np.array([True]), 0.0
    for _ in range(ds.window):
        action, state = agent.predict(obs, state, start, deterministic=True)
        start = np.array([False])
        obs, reward, *_ = env.step(action)
        total += float(reward)
    return total


def _vector_returns(agent: Any, ds: Any, mode: AutoresetMode, n: int = 2) -> dict[int, list[float]]:
    """The obvious vector loop: ``episode_start`` = terminated | truncated of the previous step."""
    vec = gym.make_vec(
        "KalPose-v0",
        num_envs=n,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": mode},
        dataset=ds,
        shards=n,
    )
    try:
        obs, _ = vec.reset(seed=0)
        state, start = None, np.ones(n, dtype=bool)
        current = np.zeros(n)
        returns: dict[int, list[float]] = {i: [] for i in range(n)}
        while min(len(r) for r in returns.values()) < ds.n_windows // n:
            action, state = agent.predict(obs, state, start, deterministic=True)
            obs, reward, terminated, truncated, _ = vec.step(action)
            current += reward
            start = terminated | truncated
            for i in map(int, np.flatnonzero(start)):
                returns[i].append(float(current[i]))
                current[i] = 0.0
        return returns
    finally:
        vec.close()


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize(
    "name", ["kf-cv-tuned", "rl-ppo", "rl-recurrent-ppo", "rl-torchrl-ppo", "edlkf-forward", "raw"]
)
def test_vector_loop_return_equals_single_env_return(windows: Any, name: str, mode: AutoresetMode) -> None:
    """Gymnasium 1.x NEXT_STEP autoreset flags the terminal observation, and step 0 comes one call
    later: an agent that reset only on ``episode_start`` carried the old episode into the new one
    (kf-cv-tuned scored -91.9 instead of -31.3 on the last window of sub-env 0 here)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        agent = make_agent(name, scenario=SCENARIO)
        returns = _vector_returns(agent, windows, mode)
    for i, got in returns.items():
        # shard i of 2: windows i, i + 2, i + 4 (seed 0 gives sub-env i the shard i)
        expected = [_single_env_return(agent, windows, j) for j in range(i, windows.n_windows, 2)]
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-5)


def test_episode_starts_are_step_zero_or_flagged() -> None:
    assert episode_starts(np.array([0, 3, 5]), None, 3).tolist() == [True, False, False]
    assert episode_starts(np.array([0, 3, 5]), np.array([False, False, True]), 3).tolist() == [
        True,
        False,
        True,
    ]
    assert episode_starts(None, None, 2).tolist() == [False, False]


@pytest.mark.parametrize("name", ["kf-cv", "raw", "rts-cv", "rl-ppo", "edlkf-forward"])
def test_step_outside_the_window_is_refused(windows: Any, name: str) -> None:
    agent = make_agent(name, scenario=SCENARIO)
    obs, _ = KalPoseEnv(dataset=windows).reset(options={"index": 0})
    for bad, shown in ((50.0, "50"), (-1.0, "-1"), (2.5, "2.5"), (np.nan, "nan")):
        o = {**obs, "step": np.array([bad], np.float32)}
        with pytest.raises(ValueError, match=rf"step must be an integer in \[0, 19\], got {shown}"):
            agent.predict(o)
    assert agent.predict({**obs, "step": np.array([19.0], np.float32)})[0].shape == (4,)


def test_observation_steps_checks_shape_and_range() -> None:
    obs = {"step": np.array([[0.0], [4.0]], np.float32)}
    steps = observation_steps(obs, 2, 20)
    assert steps is not None and steps.tolist() == [0, 4]
    assert observation_steps({}, 2, 20) is None
    with pytest.raises(ValueError, match="one entry per env"):
        observation_steps(obs, 3, 20)
    assert observation_steps({"step": np.array([50.0])}, 1) is not None  # no window: only >= 0


def test_make_agent_refuses_unknown_keywords() -> None:
    from agents import agent_names
    from agents.base import COMMON_KEYWORDS, agent_keywords

    with pytest.raises(
        TypeError, match="make_agent\\('edlkf-forward'\\) got an unexpected keyword argument 'chekpoint'"
    ):
        make_agent("edlkf-forward", scenario=SCENARIO, chekpoint="runs/x")
    with pytest.raises(TypeError, match=r"'noize'.*kf-cv takes: scenario, train, model, seed"):
        make_agent("kf-cv", scenario=SCENARIO, noize=None)
    with pytest.raises(TypeError, match="'modeldir'"):
        make_agent("rl-ppo", scenario=SCENARIO, modeldir="x")
    with pytest.raises(TypeError, match="'scenaro'"):
        make_agent("raw", scenaro=SCENARIO)
    for name in agent_names():
        assert set(COMMON_KEYWORDS) <= set(agent_keywords(name)), name
    # the common keywords reach every agent (kalpose compare and the demo pass them to all)
    for name in ("raw", "kf-cv", "kf-cv-tuned", "rl-ppo"):
        make_agent(name, scenario=SCENARIO, train=None, model=None, seed=0, train_seed=0, checkpoint=None)
    assert make_agent("kf-cv", scenario=SCENARIO, heading_flip=False).spec is not None
