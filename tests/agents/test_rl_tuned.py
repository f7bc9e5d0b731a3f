"""Tests of the RL-tuned Kalman filters: the tuning env, the agents and the trainers (short runs)."""

from __future__ import annotations

import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

from agents import make_agent
from agents.kalman.agent import make_model_based
from agents.rl_tuned import (
    ALGOS,
    OBS_DIM,
    TUNING_ENV_ID,
    KalPoseTuningEnv,
    RLTunedAgent,
    TunerConfig,
    load_rl_agent,
    model_stem,
    tuned_base_spec,
    zero_agent,
)
from agents.rl_tuned.policies import ActorConfig, RecurrentActor, TorchPolicy
from agents.rl_tuned.tuner import spec_from_dict, spec_to_dict
from kalpose_env.env import KalPoseEnv
from kalpose_env.windows import build_windows
from train.rl_common import ALGO_NAMES, Args
from train.rl_tune import run

torch.set_num_threads(1)
SCENARIO = "synthetic-mono"
SHIPPED = ("synthetic-mono", "kitti-mono")


@pytest.fixture(scope="module")
def val():
    ds = build_windows("synthetic", "mono", split="subval")
    return ds.subset(np.arange(0, ds.n_windows, 97))  # ~80 windows, some with misses and flips


@pytest.fixture(scope="module")
def spec():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return tuned_base_spec(SCENARIO)


def _tuning_env(spec, ds, **kw):
    return KalPoseTuningEnv(KalPoseEnv(dataset=ds), scenario=SCENARIO, base_spec=spec, **kw)


# ------------------------------------------------------------------ the env


def test_registered_and_checkers_pass(spec, val):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    import agents.rl_tuned  # noqa: F401  (a second import is harmless)

    assert TUNING_ENV_ID in gym.registry
    env = gym.make(TUNING_ENV_ID, scenario=SCENARIO, base_spec=spec, dataset=val, render_mode="ansi")
    assert isinstance(env.unwrapped, KalPoseTuningEnv)
    check_env(env.unwrapped)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    assert isinstance(env.render(), str)
    sb3_check_env(_tuning_env(spec, val, flip_gate=True), warn=True)
    assert env.observation_space.shape == (OBS_DIM,)
    assert env.action_space.shape == (4,)


def test_entry_point_importable_and_registration_repeat_safe():
    import importlib

    from agents.rl_tuned import TUNING_ENTRY_POINT, make_tuning_env

    mod, name = TUNING_ENTRY_POINT.split(":")
    assert getattr(importlib.import_module(mod), name) is make_tuning_env
    importlib.reload(importlib.import_module("agents.rl_tuned"))
    assert gym.spec(TUNING_ENV_ID).entry_point == TUNING_ENTRY_POINT


def test_all_zero_policy_is_kf_cv_tuned_exactly(spec, val):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tuned = make_agent("kf-cv-tuned", scenario=SCENARIO, frame="camera")  # the tuner's base
    ref = tuned.estimate(val)
    for cfg in (TunerConfig(), TunerConfig(flip_gate=True)):
        assert np.array_equal(zero_agent(tuned.spec, cfg).estimate(val), ref)
    # ... and through the env, step by step, with action 0: exactly kf-cv-tuned stepped on
    # KalPose-v0 (whose float32 observations round the measurements), close to the batched one
    env = _tuning_env(spec, val)
    plain = KalPoseEnv(dataset=val)
    for i in range(0, val.n_windows, 9):
        env.reset(options={"index": i})
        o, _ = plain.reset(options={"index": i})
        done, state = False, None
        while not done:
            _, _, done, _, info = env.step(np.zeros(4, np.float32))
            a, state = tuned.predict(o, state)
            o, _, _, _, kf_info = plain.step(a)
        assert np.array_equal(info["estimates"], kf_info["estimates"])
        np.testing.assert_allclose(info["estimates"], ref[i], rtol=1e-5, atol=1e-4)


def test_noise_actions_change_the_filter_sensibly(spec, val):
    n = val.n_windows
    cfg = TunerConfig()
    base = zero_agent(spec, cfg).estimate(val)

    class Const:
        def __init__(self, a):
            self.a = np.asarray(a, np.float32)

        def act(self, obs, state, start):
            return np.tile(self.a, (len(obs), 1)), state

    trust_model = RLTunedAgent(spec, Const([-1, -1, 1, 1]), cfg).estimate(val)  # small Q, large R
    trust_meas = RLTunedAgent(spec, Const([1, 1, -1, -1]), cfg).estimate(val)
    d = val.detected
    gap = lambda e: np.abs(e - val.meas)[d].mean()  # noqa: E731
    assert gap(trust_meas) < gap(base) < gap(trust_model)
    assert n > 0 and np.all(np.isfinite(trust_model))


def test_observation_has_no_ground_truth(spec, val):
    """Same measurements, different ground truth → identical observations."""
    from dataclasses import replace

    other = replace(val, gt=val.gt + 5.0)
    a, b = _tuning_env(spec, val), _tuning_env(spec, other)
    oa, _ = a.reset(options={"index": 3})
    ob, _ = b.reset(options={"index": 3})
    for _ in range(val.window):
        assert np.array_equal(oa, ob)
        act = np.full(4, 0.3, np.float32)
        oa, ra, done, _, _ = a.step(act)
        ob, rb, _, _, _ = b.step(act)
        assert ra != rb
        if done:
            break


def test_spec_json_roundtrip(spec):
    back = spec_from_dict(spec_to_dict(spec))
    for k in ("F", "H", "Q", "R", "r_depth", "init_std"):
        assert np.array_equal(getattr(back, k), getattr(spec, k))


# ------------------------------------------------------------------ agents


def _random_actor(rnn: str, seed: int = 0) -> RecurrentActor:
    torch.manual_seed(seed)
    return RecurrentActor(ActorConfig(OBS_DIM, 4, 16, rnn))


@pytest.mark.parametrize("rnn", ["gru", "lstm"])
def test_step_by_step_equals_batched_torch_policy(spec, val, rnn):
    agent = RLTunedAgent(spec, TorchPolicy(_random_actor(rnn)))
    _check_step_equals_batched(agent, val)


def _check_step_equals_batched(agent, ds, n_envs: int = 4):
    """Vectorised KalPose-v0 stepping with predict == batched estimate_arrays on the same windows."""
    ref = agent.estimate(ds)
    envs = [KalPoseEnv(dataset=ds) for _ in range(n_envs)]
    idx = np.arange(n_envs) * 7
    obs = [e.reset(options={"index": int(i)})[0] for e, i in zip(envs, idx, strict=True)]
    state, start = None, np.ones(n_envs, bool)
    for _ in range(ds.window):
        batch = {k: np.stack([o[k] for o in obs]) for k in obs[0]}
        act, state = agent.predict(batch, state, start)
        start = np.zeros(n_envs, bool)
        out = [e.step(a) for e, a in zip(envs, act, strict=True)]
        obs = [o[0] for o in out]
    est = np.stack([o[4]["estimates"] for o in out])
    np.testing.assert_allclose(est, ref[idx], rtol=1e-5, atol=1e-4)
    # a single env (unbatched observation) too
    env = KalPoseEnv(dataset=ds)
    o, _ = env.reset(options={"index": 5})
    state = None
    for k in range(ds.window):
        a, state = agent.predict(o, state, np.array([k == 0]))
        o, _, _done, _, info = env.step(a)
    np.testing.assert_allclose(info["estimates"], ref[5], rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("algo", list(ALGOS))
@pytest.mark.parametrize("scenario", SHIPPED)
def test_shipped_models_load_and_step_equals_batched(algo, scenario, val):
    stem = model_stem(algo, scenario)
    assert stem.with_suffix(".json").exists(), f"{stem}.json is not shipped"
    agent = make_agent(ALGOS[algo], scenario=scenario)
    assert agent.name == ALGOS[algo]
    _check_step_equals_batched(agent, val.subset(np.arange(40)))


@pytest.mark.parametrize("algo", list(ALGOS))
@pytest.mark.parametrize("scenario", SHIPPED)
def test_three_shipped_training_seeds_per_rl_agent(algo, scenario, val):
    """Seeds 0, 1, 2 are shipped, load by ``train_seed``, record their seed and are different
    policies (each a valid filter: finite, and step by step equal to batched)."""
    from agents.rl_tuned.agent import seed_model_dir, shipped_rl_seeds

    assert shipped_rl_seeds(algo, scenario)[:3] == [0, 1, 2]
    sub = val.subset(np.arange(40))
    actions = []
    for s in (0, 1, 2):
        agent = make_agent(ALGOS[algo], scenario=scenario, train_seed=s)
        assert agent.train_seed == s and agent.train_seeds[:3] == [0, 1, 2]
        meta = json.loads(model_stem(algo, scenario, seed_model_dir(s)).with_suffix(".json").read_text())
        assert meta["args"]["seed"] == s and meta["train"]["env_steps"] > 0
        cost = agent.training_cost()
        assert cost["env_steps"] == meta["train"]["env_steps"] and cost["wall_s"] > 0
        est, act = agent.run(sub.meas, sub.detected)
        assert np.isfinite(est).all()
        actions.append(act)
        if s > 0:
            _check_step_equals_batched(agent, sub)
    assert not np.allclose(actions[0], actions[1]) and not np.allclose(actions[1], actions[2])
    with pytest.raises(FileNotFoundError, match="tune-rl"):
        make_agent(ALGOS[algo], scenario=scenario, train_seed=99)


def test_shipped_models_are_small():
    from agents.rl_tuned.policies import MODELS_DIR

    total = sum(p.stat().st_size for p in MODELS_DIR.rglob("*") if p.is_file())
    # 3 algorithms × 2 scenarios × 3 seeds on the paper reward (~2.4 MB) plus the hit-reward tuners
    # (issue #18: rl-ppo-iou3d / rl-ppo-acc ~0.17 MB a seed with its curve; rl-recurrent-ppo-iou3d
    # ~0.24 MB, 63 % of it the optimiser state SB3 saves; rl-torchrl-ppo-iou3d ~0.04 MB), on kitti-mono
    # and synthetic-mono: 6.3 MB now
    assert total < 7_000_000


def test_agent_factory_errors():
    with pytest.raises(ValueError, match="scenario"):
        make_agent("rl-ppo")
    with pytest.raises(FileNotFoundError, match="model_dir='/nonexistent' does not exist"):
        make_agent("rl-ppo", scenario="synthetic-mono", model_dir="/nonexistent")
    assert set(ALGO_NAMES) == set(ALGOS)
    with pytest.raises(ValueError, match="algo"):
        run(Args(algo="dqn"))


# ------------------------------------------------------------------ training (short)


def _short_args(algo: str, out, **kw) -> Args:
    return Args(
        algo=algo,
        scenario=SCENARIO,
        steps=256,
        n_envs=2,
        n_steps=64,
        batch_size=64,
        n_epochs=1,
        eval_windows=16,
        eval_every=10_000,
        out=str(out),
        progress=False,
        **kw,
    )


def _obs_batches(spec, val, n: int = 3):
    """Tuning observations of n windows, frame by frame: (T, n, OBS_DIM)."""
    cfg = TunerConfig()
    agent = zero_agent(spec, cfg)
    t = val.window
    kf = agent.tuner.reset(n)
    out = []
    for k in range(t):
        probe = agent.tuner.probe(kf, val.meas[:n, k], val.detected[:n, k])
        out.append(agent.tuner.features(kf, probe, k, t))
        agent.tuner.step(kf, probe, np.full((n, 4), 0.2))
    return np.stack(out)


@pytest.mark.parametrize("algo", ["ppo", "recurrent-ppo"])
def test_sb3_learn_save_reload_same_actions(algo, tmp_path, spec, val):
    from agents.rl_tuned.policies import SB3Policy, load_sb3

    summary = run(_short_args(algo, tmp_path))
    assert summary["env_steps"] >= 256
    curve = (tmp_path / f"{algo}-{SCENARIO}-curve.csv").read_text().splitlines()
    assert curve[0].startswith("env_steps,") and len(curve) >= 2
    agent = load_rl_agent(algo, SCENARIO, tmp_path)
    obs = _obs_batches(agent.spec, val)
    model = agent.policy.model  # type: ignore[attr-defined]
    again = SB3Policy(load_sb3(algo, model_stem(algo, SCENARIO, tmp_path).with_suffix(".zip")))
    s1 = s2 = None
    for k, o in enumerate(obs):
        start = np.full(len(o), k == 0)
        a1, s1 = agent.policy.act(o, s1, start)
        a2, s2 = again.act(o, s2, start)
        np.testing.assert_array_equal(a1, a2)
    assert model is not again.model
    _check_step_equals_batched(agent, val.subset(np.arange(40)))


def test_torchrl_learn_save_reload_same_actions(tmp_path, spec, val):
    """torchrl PPO runs; the saved plain-torch actor reproduces the torchrl actor's actions."""
    from agents.rl_tuned.policies import load_torch_actor
    from train.rl_common import env_kwargs
    from train.rl_torchrl import deterministic_rollout

    args = _short_args("torchrl-ppo", tmp_path, rnn="gru")
    summary = run(args)
    assert summary["env_steps"] >= 256
    stem = model_stem("torchrl-ppo", SCENARIO, tmp_path)
    agent = load_rl_agent("torchrl-ppo", SCENARIO, tmp_path)
    net = load_torch_actor(stem, agent.policy.actor.config)  # type: ignore[attr-defined]
    kw = env_kwargs(args, agent.spec, val)
    kw["sampling"] = "sequential"
    td = deterministic_rollout(net, args, kw, 2 * val.window)
    obs = td["observation"].numpy()  # (n_envs, frames, D)
    act = td["action"].numpy()
    is_init = td["is_init"].numpy()[..., 0]
    state = None
    for k in range(obs.shape[1]):
        a, state = agent.policy.act(obs[:, k], state, is_init[:, k])
        np.testing.assert_allclose(a, act[:, k], rtol=1e-5, atol=1e-6)


def test_baseline_kf_cv_differs_from_tuned(val):
    """Sanity: the fixed-noise kf-cv is a different filter (the comparison is not vacuous)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = make_model_based("cv", scenario=SCENARIO).estimate(val)
        b = make_agent("kf-cv-tuned", scenario=SCENARIO, frame="camera").estimate(val)
    assert not np.allclose(a, b)


@pytest.mark.parametrize("algo", ["ppo", "torchrl-ppo"])
def test_tuner_on_a_hit_reward_is_named_by_its_reward(algo, tmp_path, val):
    """``--reward iou3d``: the model is ``<algo>-<scenario>-iou3d`` (the paper-reward one untouched),
    the agent ``rl-<algo>-iou3d``; the curve's eval loss is the miss rate of the eval windows
    (1 − 3D-IoU>0.7 rate over detected frames: the base filter's is recomputed here)."""
    import csv

    from agents.base import agent_names
    from agents.rl_tuned.agent import load_rl_agent, zero_agent
    from kalpose_env.metrics import iou3d_hit
    from train.rl_common import train_windows

    summary = run(_short_args(algo, tmp_path, reward="iou3d"))
    assert not model_stem(algo, SCENARIO, tmp_path).with_suffix(".json").exists()
    stem = model_stem(algo, SCENARIO, tmp_path, "iou3d")
    assert stem.name == f"{algo}-{SCENARIO}-iou3d" and stem.with_suffix(".json").exists()
    meta = json.loads(stem.with_suffix(".json").read_text())
    assert meta["reward"] == "iou3d" and meta["args"]["reward"] == "iou3d"
    agent = load_rl_agent(algo, SCENARIO, tmp_path, reward="iou3d")
    assert agent.name == f"{ALGOS[algo]}-iou3d" and agent.name in agent_names()
    ev = train_windows(SCENARIO).spread(16)
    base = zero_agent(agent.spec, agent.tuner.config).estimate_arrays(ev.meas, ev.detected)
    miss = 1.0 - iou3d_hit(base, ev.gt, ev.dims)[ev.detected].mean()
    assert summary["base_eval_loss"] == pytest.approx(miss, abs=1e-12)
    rows = list(csv.DictReader((tmp_path / f"{stem.name}-curve.csv").open()))
    assert all(0.0 <= float(r["eval_loss"]) <= 1.0 for r in rows if r["eval_loss"] != "nan")
    with pytest.raises(ValueError, match="unknown reward"):
        run(_short_args(algo, tmp_path, reward="iou"))
