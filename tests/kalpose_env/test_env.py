"""KalPose-v0 against Gymnasium, SB3 and torchrl checkers; determinism; step equals batched."""

from __future__ import annotations

import pickle
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import kalpose_env
from agents import make_agent
from kalpose_env.cob import empirical_cob
from kalpose_env.env import BidirectionalEpisodes, KalPoseEnv
from kalpose_env.windows import build_windows

LG = {"source": "linear-gaussian", "n_tracks": 40}


@pytest.fixture(autouse=True)
def _quiet() -> Any:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        warnings.filterwarnings("ignore", message=".*normalized.*")
        yield


def rollout(
    env: gym.Env[Any, Any], policy: Any, **reset_kw: Any
) -> tuple[np.ndarray, list[float], dict[str, Any]]:
    obs, info = env.reset(**reset_kw)
    acts, rewards = [], []
    state = None
    start = np.array([True])
    done = False
    while not done:
        a, state = policy.predict(obs, state, start)
        start = np.array([False])
        obs, r, term, trunc, info = env.step(a)
        acts.append(a)
        rewards.append(float(r))
        done = term or trunc
    return np.asarray(acts), rewards, info


def test_registered_on_import_twice() -> None:
    import importlib

    importlib.reload(kalpose_env)
    assert kalpose_env.ENV_ID in gym.registry


@pytest.mark.parametrize("kwargs", [LG, {"source": "kitti", "detector": "gaussian", "split": "subval"}])
def test_gymnasium_and_sb3_checkers(kwargs: dict[str, Any]) -> None:
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    check_env(gym.make("KalPose-v0", **kwargs).unwrapped)
    sb3_check_env(KalPoseEnv(**kwargs))
    check_env(KalPoseEnv(context="causal", direction="backward", sampling="random", **kwargs))


def test_torchrl_gymenv_specs() -> None:
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv("KalPose-v0", **LG)
    check_env_specs(env)
    td = env.rollout(25)
    assert td.shape[0] == 20  # one window, T = 20 steps, then done
    assert bool(td["next", "done"][-1])


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec_two_envs(mode: str) -> None:
    env_id = "KalPose-v0" if mode == "sync" else "kalpose_env:KalPose-v0"
    vec = gym.make_vec(env_id, num_envs=2, vectorization_mode=mode, **LG)
    try:
        obs, _ = vec.reset(seed=0)
        assert obs["window"].shape == (2, 20, 4)
        for _ in range(25):  # crosses an autoreset
            obs, r, _term, _trunc, _ = vec.step(obs["measurement"])
            assert r.shape == (2,) and np.all(np.isfinite(r))
    finally:
        vec.close()


def test_pickle_and_spec_json_round_trip() -> None:
    env = gym.make("KalPose-v0", **LG)
    spec = gym.envs.registration.EnvSpec.from_json(env.spec.to_json())
    assert spec == env.spec
    env.reset(seed=1)
    env.step(np.zeros(4, np.float32))
    clone = pickle.loads(pickle.dumps(env))
    a = env.step(np.ones(4, np.float32))
    b = clone.step(np.ones(4, np.float32))
    assert a[1] == b[1] and np.array_equal(a[0]["window"], b[0]["window"])


def test_same_seed_identical_episodes() -> None:
    raw = make_agent("raw")
    e1 = KalPoseEnv(sampling="random", **LG)
    e2 = KalPoseEnv(sampling="random", **LG)
    r1 = [rollout(e1, raw, seed=7)[1] for _ in range(1)] + [rollout(e1, raw)[1] for _ in range(3)]
    r2 = [rollout(e2, raw, seed=7)[1] for _ in range(1)] + [rollout(e2, raw)[1] for _ in range(3)]
    assert r1 == r2
    r3 = [rollout(e2, raw, seed=8)[1]] + [rollout(e2, raw)[1] for _ in range(3)]
    assert r1 != r3


def test_reward_is_minus_paper_loss_and_info() -> None:
    env = KalPoseEnv(**LG)
    ds = env.dataset
    _obs, info = env.reset(options={"index": 3})
    assert info["index"] == 3
    a = np.array([1.0, 2.0, 3.0, 0.5], np.float32)
    _, r, term, trunc, info = env.step(a)
    g = ds.gt[3, 0]
    expected = -(abs(1 - g[0]) + abs(2 - g[1]) + abs(3 - g[2]) + 1 - np.cos(0.5 - g[3]))
    assert r == pytest.approx(expected, rel=1e-6)
    np.testing.assert_array_equal(info["gt"], g)
    assert info["frame"] == 0 and info["direction"] == "forward" and not term and not trunc
    assert info["ids"]["source"] == "linear-gaussian"


def test_backward_streams_reversed_window_and_causal_masks_future() -> None:
    env = KalPoseEnv(direction="backward", context="causal", **LG)
    ds = env.dataset
    obs, _ = env.reset(options={"index": 0})
    np.testing.assert_allclose(obs["measurement"], ds.meas[0, -1].astype(np.float32))
    assert obs["window_mask"].sum() == 1 and obs["window_mask"][0] == 1
    obs, *_, info = env.step(obs["measurement"])
    assert info["frame"] == 19
    assert obs["window_mask"][:2].tolist() == [1.0, 1.0] and obs["window_mask"][2:].sum() == 0
    np.testing.assert_allclose(obs["window"][1], ds.meas[0, -2].astype(np.float32))


@pytest.mark.parametrize("context", ["window", "causal"])
def test_step_equals_batched_raw(context: str) -> None:
    env = KalPoseEnv(context=context, **LG)
    raw = make_agent("raw")
    ds = env.dataset
    for i in range(5):
        acts, _, info = rollout(env, raw, options={"index": i})
        if context == "window":
            np.testing.assert_allclose(acts, raw.estimate(ds.subset([i]))[0], atol=1e-4)
        np.testing.assert_allclose(info["estimates"], acts, atol=1e-6)


def test_missed_detection_is_zero_never_nan() -> None:
    env = KalPoseEnv(source="kitti", detector="gaussian", split="subval")
    ds = build_windows("kitti", "gaussian", split="subval")
    assert ds.detected.all()
    obs, _ = env.reset()
    for v in obs.values():
        assert np.all(np.isfinite(v))


def test_bad_actions_raise_clear_errors() -> None:
    env = KalPoseEnv(**LG)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(4,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.inf, 0, 0, 0]))
    with pytest.raises(ValueError, match="index"):
        env.reset(options={"index": 10**6})
    with pytest.raises(ValueError, match="valid directions: forward, backward"):
        KalPoseEnv(direction="sideways", **LG)
    with pytest.raises(RuntimeError, match="reset"):
        KalPoseEnv(**LG).step(np.zeros(4))


def test_bidirectional_wrapper_applies_cob() -> None:
    env = BidirectionalEpisodes(KalPoseEnv(source="kitti", detector="gaussian", split="subval"))
    raw = make_agent("raw")
    ds = env.base.dataset
    _, _, info_f = rollout(env, raw)
    assert "combined" not in info_f
    _, _, info_b = rollout(env, raw)
    assert info_b["direction"] == "backward" and info_b["index"] == info_f["index"] == 0
    combined, choice = empirical_cob(
        raw.estimate(ds.subset([0]))[None, 0],
        raw.estimate(ds.subset([0]), "backward"),
        ds.meas[:1],
        ds.detected[:1],
    )
    np.testing.assert_allclose(info_b["combined"], combined[0], atol=1e-4)
    assert info_b["cob_choice"] == choice[0]
    assert set(info_b["combined_metrics"]) == {"detected", "all"}
    _, _, info_next = rollout(env, raw)
    assert info_next["direction"] == "forward" and info_next["index"] == 1


def test_empirical_cob_picks_nearer_end() -> None:
    meas = np.zeros((2, 5, 4))
    meas[0, :, 2] = [10, 20, 30, 40, 50]  # forward starts nearer
    meas[1, :, 2] = [50, 40, 30, 20, 10]  # backward starts nearer
    det = np.ones((2, 5), bool)
    det[1, -1] = False  # backward start judged at the nearest detected frame (20 m)
    fwd, bwd = np.zeros((2, 5, 4)), np.ones((2, 5, 4))
    combined, choice = empirical_cob(fwd, bwd, meas, det)
    assert choice.tolist() == [0.0, 1.0]
    assert np.all(combined[0] == 0) and np.all(combined[1] == 1)


def test_render_modes() -> None:
    env = KalPoseEnv(render_mode="ansi", **LG)
    obs, _ = env.reset(seed=0)
    env.step(obs["measurement"])
    row = env.render()
    assert isinstance(row, str) and row.startswith("step   0")
    env = KalPoseEnv(render_mode="rgb_array", **LG)
    obs, _ = env.reset(seed=0)
    env.step(obs["measurement"])
    img = env.render()
    assert isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 3  # something was drawn


# ------------------------------------------------------------------------------------------
# issue #16: vector envs, shards, seeds and bad input
# ------------------------------------------------------------------------------------------


def _lap0_indices(index_rounds: list[list[int]], lap_rounds: list[list[int]]) -> list[int]:
    pairs = zip(index_rounds, lap_rounds, strict=True)
    return [i for row, laps in pairs for i, lap in zip(row, laps, strict=True) if lap == 0]


@pytest.mark.parametrize("seed", [0, 5])
def test_gym_make_vec_shards_cover_each_window_exactly_once(seed: int) -> None:
    n = 3
    vec = gym.make_vec("KalPose-v0", num_envs=n, vectorization_mode="sync", shards=n, **LG)
    try:
        obs, info = vec.reset(seed=seed)
        n_windows = vec.envs[0].unwrapped.dataset.n_windows  # type: ignore[attr-defined]
        rounds = -(-n_windows // n)
        idx, laps = [list(info["index"])], [list(info["lap"])]
        assert len(set(idx[0])) == n  # the sub-envs start on different windows
        for _ in range(rounds - 1):
            for _ in range(20):
                obs, _, term, _, info = vec.step(obs["measurement"])
            assert term.all()
            obs, _, _, _, info = vec.step(obs["measurement"])  # NEXT_STEP autoreset: the reset step
            idx.append(list(info["index"]))
            laps.append(list(info["lap"]))
        assert sorted(_lap0_indices(idx, laps)) == list(range(n_windows))
    finally:
        vec.close()


def test_sb3_make_vec_env_shards_cover_each_window_exactly_once() -> None:
    from stable_baselines3.common.env_util import make_vec_env

    n = 4
    venv = make_vec_env("KalPose-v0", n_envs=n, seed=7, env_kwargs={"shards": n, **LG})
    obs = venv.reset()
    n_windows = venv.envs[0].unwrapped.dataset.n_windows  # type: ignore[attr-defined]
    idx = [[ri["index"] for ri in venv.reset_infos]]
    laps = [[ri["lap"] for ri in venv.reset_infos]]
    for _ in range(-(-n_windows // n) - 1):
        for _ in range(20):
            obs, _, done, _ = venv.step(obs["measurement"])
        assert done.all()
        idx.append([ri["index"] for ri in venv.reset_infos])
        laps.append([ri["lap"] for ri in venv.reset_infos])
    assert sorted(_lap0_indices(idx, laps)) == list(range(n_windows))
    venv.close()


def test_seeded_reset_picks_the_shard_and_unseeded_sharded_reset_refuses() -> None:
    e = KalPoseEnv(shards=2, **LG)
    ds = e.dataset
    obs0, info0 = e.reset(seed=0)
    obs1, info1 = e.reset(seed=1)
    assert (info0["index"], info1["index"]) == (0, 1)
    assert not np.array_equal(obs0["window"], obs1["window"])
    assert [e.reset()[1]["index"] for _ in range(3)] == [3, 5, 7]
    # seed 3: shard 3 % 2 = 1, started at position 3 // 2 = 1 of it, i.e. window 1 + 1 * 2 = 3
    np.testing.assert_allclose(e.reset(seed=3)[0]["window"], ds.meas[3].astype(np.float32))
    with pytest.raises(ValueError, match="first reset must be seeded"):
        KalPoseEnv(shards=2, **LG).reset()
    with pytest.raises(ValueError, match="shards must be >= 1"):
        KalPoseEnv(shards=0, **LG)
    with pytest.raises(ValueError, match="more than the"):
        KalPoseEnv(shards=10**6, **LG)


def test_random_sampling_seeds_give_different_episodes() -> None:
    e = KalPoseEnv(sampling="random", **LG)
    windows = [e.reset(seed=s)[0]["window"] for s in (0, 1)]
    assert not np.array_equal(windows[0], windows[1])
    vec = gym.make_vec("KalPose-v0", num_envs=3, vectorization_mode="sync", sampling="random", shards=3, **LG)
    try:
        _, info = vec.reset(seed=0)
        assert len(set(info["index"].tolist())) == 3
        assert all(i % 3 == j for j, i in enumerate(info["index"]))  # each from its own shard
    finally:
        vec.close()


def test_unknown_env_keyword_raises_type_error() -> None:
    with pytest.raises(TypeError, match="KalPoseEnv\\(\\) got an unexpected keyword argument 'spilt'"):
        gym.make("KalPose-v0", spilt="subval", **LG)


def test_actions_are_not_reshaped_or_cast_and_index_must_be_an_integer() -> None:
    env = KalPoseEnv(**LG)
    env.reset(options={"index": 0})
    with pytest.raises(ValueError, match=r"shape \(4,\).*got \(2, 2\)"):
        env.step(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"shape \(4,\).*got \(1, 4\)"):
        env.step(np.zeros((1, 4)))
    with pytest.raises(ValueError, match=r"real numbers.*complex128"):
        env.step(np.array([1 + 5j, 0, 0, 0]))
    with pytest.raises(ValueError, match=r"real numbers.*bool"):
        env.step(np.ones(4, dtype=bool))
    assert env.step(np.arange(4))[0]["step"][0] == 1.0  # integers are numbers
    with pytest.raises(ValueError, match=r"options\['index'\] must be an integer, got 2.7"):
        env.reset(options={"index": 2.7})
    with pytest.raises(ValueError, match="must be an integer, got True"):
        env.reset(options={"index": True})
    assert env.reset(options={"index": np.int64(2)})[1]["index"] == 2
    with pytest.raises(ValueError, match="unknown reset option 'idx'"):
        env.reset(options={"idx": 2})


def test_observation_carries_the_stream_direction() -> None:
    for direction, value in (("forward", 0.0), ("backward", 1.0)):
        env = KalPoseEnv(direction=direction, **LG)
        obs, _ = env.reset(options={"index": 0})
        assert obs["direction"].tolist() == [value] and env.observation_space.contains(obs)
    obs, _ = KalPoseEnv(**LG).reset(options={"index": 0, "direction": "backward"})
    assert obs["direction"].tolist() == [1.0]


# ------------------------------------------------------------------------------------------
# issue #29 item 5: a seed means something in sequential mode too
# ------------------------------------------------------------------------------------------


def test_sequential_seeds_choose_the_start_window() -> None:
    """Before: ``reset(seed=s)`` started every seed at window 0, so a loop over seeds scored one
    window. Now seed s starts at window s % N (shards=1), the same seed repeats its episodes."""
    e = KalPoseEnv(**LG)
    n = e.dataset.n_windows
    starts = [e.reset(seed=s)[1]["index"] for s in range(5)]
    assert starts == [0, 1, 2, 3, 4]
    assert e.reset(seed=n + 2)[1]["index"] == 2  # wraps
    first = [e.reset(seed=7)[1]["index"]] + [e.reset()[1]["index"] for _ in range(3)]
    again = [e.reset(seed=7)[1]["index"]] + [e.reset()[1]["index"] for _ in range(3)]
    assert first == again == [7, 8, 9, 10]
    # the episodes differ, not just the index
    w0 = e.reset(seed=0)[0]["window"]
    w1 = e.reset(seed=1)[0]["window"]
    assert not np.array_equal(w0, w1)


def test_sequential_seeded_shards_still_cover_each_window_once() -> None:
    """The vector-env rule stays exact whatever the seed: n sub-envs seeded s, s+1, ... cover every
    window exactly once in their lap-0 episodes (the start position only rotates each shard)."""
    n = 3
    for base in (0, 11, 1000):
        envs = [KalPoseEnv(shards=n, **LG) for _ in range(n)]
        n_windows = envs[0].dataset.n_windows
        seen: list[int] = []
        for i, env in enumerate(envs):
            _, info = env.reset(seed=base + i)
            while info["lap"] == 0:
                seen.append(info["index"])
                _, info = env.reset()
        assert sorted(seen) == list(range(n_windows)), base


@pytest.mark.parametrize("seed", [-1, 1.5, True, "3", float("nan")])
def test_bad_reset_seed_names_seed(seed: object) -> None:
    with pytest.raises((TypeError, ValueError), match="seed"):
        KalPoseEnv(**LG).reset(seed=seed)  # type: ignore[arg-type]
