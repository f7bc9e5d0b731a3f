"""DeepKalPose agents: batched equals stepping KalPose-v0, the COB wrapper, SB3 evaluate_policy."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from agents import make_agent
from agents.checkpoint import CheckpointError
from agents.deepkalpose import WEIGHTS_DIR, CobConfig, DeepKalPoseAgent, EDLKFAgent, LearnedCOB, save_cob
from agents.edlkf import EDLKF, EDLKFConfig, Normalisation, save_edlkf
from kalpose_env.env import BidirectionalEpisodes, KalPoseEnv
from kalpose_env.metrics import paper_loss
from kalpose_env.windows import build_windows

TINY = {"hidden": 8, "sfem_hidden": 8, "stfem_channels": 8, "stfem_dilations": (1, 2), "sem_hidden": 4}


@pytest.fixture(scope="module")
def ds() -> Any:
    """Linear-gaussian windows with some detections dropped (missed frames on the env too)."""
    base = build_windows("linear-gaussian", split="subval", n_tracks=12)
    rng = np.random.default_rng(1)
    det = rng.random(base.detected.shape) > 0.25
    from dataclasses import replace

    return replace(base, detected=det, meas=np.where(det[..., None], base.meas, 0.0))


def model(ds: Any, seed: int, **kw: Any) -> EDLKF:
    m = EDLKF(EDLKFConfig(**{**TINY, **kw}), Normalisation.fit(ds.meas, ds.detected))
    m.reset_parameters(torch.Generator().manual_seed(seed))
    return m.eval()


def cob(ds: Any) -> LearnedCOB:
    c = LearnedCOB(CobConfig(channels=4), Normalisation.fit(ds.meas, ds.detected))
    c.reset_parameters(torch.Generator().manual_seed(9))
    return c.eval()


def rollout(env: Any, agent: Any, state: Any = None) -> tuple[np.ndarray, Any, dict[str, Any]]:
    obs, _ = env.reset()
    start = np.array([True])
    acts, done, info = [], False, {}
    while not done:
        a, state = agent.predict(obs, state, start, deterministic=True)
        start = np.array([False])
        obs, _, term, trunc, info = env.step(a)
        acts.append(a)
        done = term or trunc
    return np.asarray(acts), state, info


@pytest.mark.parametrize(
    ("direction", "context"), [("forward", "window"), ("backward", "window"), ("forward", "causal")]
)
def test_edlkf_agent_steps_like_batched(ds: Any, direction: str, context: str) -> None:
    agent = EDLKFAgent(model(ds, 1, context=context), branch=direction)  # type: ignore[arg-type]
    env = KalPoseEnv(dataset=ds, direction=direction, context=context)
    batched = agent.estimate(ds, direction)  # type: ignore[arg-type]
    state = None
    for i in range(3):
        _, state, info = rollout(env, agent, state)
        np.testing.assert_allclose(info["estimates"], batched[i], atol=1e-4)


@pytest.mark.parametrize("learned", [False, True])
def test_deepkalpose_on_bidirectional_episodes(ds: Any, learned: bool) -> None:
    agent = DeepKalPoseAgent(model(ds, 1), model(ds, 2), cob(ds) if learned else None)
    env = BidirectionalEpisodes(KalPoseEnv(dataset=ds), cob=agent.cob)
    batched = agent.estimate_arrays(ds.meas, ds.detected)
    fwd, bwd = agent.branches(ds.meas, ds.detected)
    state = None
    for i in range(2):
        _, state, info_f = rollout(env, agent, state)
        np.testing.assert_allclose(info_f["estimates"], fwd[i], atol=1e-4)
        _, state, info = rollout(env, agent, state)
        np.testing.assert_allclose(info["backward"], bwd[i], atol=1e-4)
        np.testing.assert_allclose(info["combined"], batched[i], atol=1e-4)


def test_sb3_evaluate_policy_unchanged(ds: Any) -> None:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    agent = DeepKalPoseAgent(model(ds, 1), model(ds, 2))
    env = Monitor(BidirectionalEpisodes(KalPoseEnv(dataset=ds)))
    rewards, _ = evaluate_policy(
        agent, env, n_eval_episodes=4, deterministic=True, return_episode_rewards=True
    )
    fwd, bwd = agent.branches(ds.meas, ds.detected)
    expected = []
    for i in range(2):
        expected += [-paper_loss(fwd[i], ds.gt[i]).sum(), -paper_loss(bwd[i], ds.gt[i]).sum()]
    np.testing.assert_allclose(rewards, expected, rtol=1e-4, atol=1e-3)


def test_learned_cob_blends_between_branches(ds: Any) -> None:
    c = cob(ds)
    f = torch.tensor(ds.gt, dtype=torch.float32)
    b = f + 1.0
    comb, w = c(f, b, torch.tensor(ds.meas, dtype=torch.float32), torch.tensor(ds.detected))
    assert w.shape == f.shape[:2] and ((w > 0) & (w < 1)).all()
    torch.testing.assert_close(comb[..., :3], f[..., :3] + w.unsqueeze(-1))
    per_window = LearnedCOB(CobConfig(channels=4, per="window"), c.norm)
    _, ww = per_window(f, b, torch.tensor(ds.meas, dtype=torch.float32), torch.tensor(ds.detected))
    torch.testing.assert_close(ww, ww[:, :1].expand_as(ww))


def test_factories_load_a_run_directory(ds: Any, tmp_path: Path) -> None:
    for role, seed in (("forward", 1), ("backward", 2), ("online", 3)):
        save_edlkf(tmp_path / role, model(ds, seed, context="causal" if role == "online" else "window"))
    save_cob(tmp_path / "cob", cob(ds))
    pair = make_agent("deepkalpose", checkpoint=tmp_path)
    learned = make_agent("deepkalpose-learned-cob", checkpoint=tmp_path)
    online = make_agent("edlkf-online", checkpoint=tmp_path)
    back = make_agent("edlkf-backward", checkpoint=tmp_path / "backward.json")
    assert isinstance(online, EDLKFAgent) and online.model.causal
    est = {a.name: a.estimate(ds) for a in (pair, learned, online, back)}
    assert all(e.shape == ds.gt.shape and np.isfinite(e).all() for e in est.values())
    expected = DeepKalPoseAgent(model(ds, 1), model(ds, 2)).estimate_arrays(ds.meas, ds.detected)
    np.testing.assert_allclose(est["deepkalpose"], expected, atol=1e-6)
    with pytest.raises(CheckpointError, match="no checkpoint for 'forward-no-stfem'"):
        make_agent("deepkalpose-no-stfem", checkpoint=tmp_path)


def test_missing_shipped_weights_say_how_to_make_them() -> None:
    with pytest.raises(CheckpointError, match="kalpose train --scenario kitti-file"):
        make_agent("deepkalpose", scenario="kitti-file")


@pytest.mark.parametrize("scenario", ["kitti-mono", "synthetic-mono"])
def test_shipped_weights_load(scenario: str) -> None:
    """Every learned agent is shipped for both mono scenarios (3 training seeds where the README
    reports mean ± std) and records its training cost."""
    from agents.deepkalpose import shipped_seeds

    seeds = {
        "edlkf-forward": ["forward"],
        "edlkf-backward": ["backward"],
        "deepkalpose": ["forward", "backward"],
        "deepkalpose-learned-cob": ["forward", "backward", "cob"],
        "edlkf-forward-rl": ["forward-rl"],
        "edlkf-backward-rl": ["backward-rl"],
        "deepkalpose-rl": ["forward-rl", "backward-rl"],
    }
    m = np.zeros((2, 20, 4))
    m[..., 2] = 20.0
    for name, roles in seeds.items():
        assert shipped_seeds(scenario, roles) == [0, 1, 2], name
        for s in (0, 1, 2):
            agent = make_agent(name, scenario=scenario, train_seed=s)
            assert agent.estimate_arrays(m, np.ones((2, 20), bool)).shape == (2, 20, 4)
            cost = agent.training_cost()
            assert cost["frames"] > 0 and cost["wall_s"] > 0
            assert (cost["env_steps"] > 0) == name.endswith("-rl")
            if name.endswith("-rl"):  # the supervised start is part of the cost
                assert any(p.endswith("-rl") for p in cost["parts"]) and len(cost["parts"]) == 2 * len(roles)
    for name in ("edlkf-online", "edlkf-forward-no-stfem", "deepkalpose-no-stfem"):
        assert make_agent(name, scenario=scenario).train_seeds == [0], name


def test_shipped_weights_are_small() -> None:
    """A clone stays small: every shipped network together under 27 MiB (about 26.2 MiB now: the
    EDLKF and COB sets and their RL fine-tunings, the hit-reward ones of issue #18 at about 0.19 MB a
    branch and seed, 3 seeds of hybrid-rts, hybrid-rts-noise and the hybrid's RL fine-tunings at
    about 0.5 MB each, deepkalpose-fused on three scenarios, v2). Raised from 24 MiB for the hit-reward
    ``acc`` branches (kitti-mono forward and backward, synthetic-mono forward: 0.56 MB a set of 3 seeds)
    and synthetic-mono's deepkalpose-fused (0.59 MB), which issue #11 asks to ship; the next large
    set needs a new home or a smaller format."""
    files = [p for p in WEIGHTS_DIR.rglob("*") if p.suffix in (".json", ".safetensors", ".csv")]
    assert sum(p.stat().st_size for p in files) < 27 * 1024 * 1024


def test_training_seeds_are_found_and_loaded(tmp_path, monkeypatch) -> None:
    """Seed 0 lives in weights/, seed k in weights/seedK/; agents report the seeds shipped for them."""
    import shutil

    import agents.deepkalpose.shipped as dk
    from agents import make_agent

    for name in ("kitti-mono_forward.json", "kitti-mono_forward.safetensors"):
        shutil.copy(dk.WEIGHTS_DIR / name, tmp_path / name)
    (tmp_path / "seed2").mkdir()
    for name in ("kitti-mono_forward.json", "kitti-mono_forward.safetensors"):
        shutil.copy(dk.WEIGHTS_DIR / name, tmp_path / "seed2" / name)
    monkeypatch.setattr(dk, "WEIGHTS_DIR", tmp_path)
    a = make_agent("edlkf-forward", scenario="kitti-mono")
    assert a.train_seed == 0 and a.train_seeds == [0, 2]
    b = make_agent("edlkf-forward", scenario="kitti-mono", train_seed=2)
    assert b.train_seed == 2
    import pytest

    with pytest.raises(Exception, match="training seed 1"):
        make_agent("edlkf-forward", scenario="kitti-mono", train_seed=1)


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_deepkalpose_on_a_one_direction_env_runs_that_branch_every_episode(ds: Any, direction: str) -> None:
    """Before, each new episode switched branch: on a forward env, episodes 2, 4, ... ran the
    backward network on forward streams. Now the branch is the observation's direction."""
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor

    agent = DeepKalPoseAgent(model(ds, 1), model(ds, 2))
    fwd, bwd = agent.branches(ds.meas, ds.detected)
    branch = fwd if direction == "forward" else bwd
    env = KalPoseEnv(dataset=ds, direction=direction)
    state = None
    for i in range(4):
        _, state, info = rollout(env, agent, state)
        np.testing.assert_allclose(info["estimates"], branch[i], atol=1e-4)
    rewards, _ = evaluate_policy(
        agent,
        Monitor(KalPoseEnv(dataset=ds, direction=direction)),
        n_eval_episodes=4,
        return_episode_rewards=True,
    )
    expected = [-paper_loss(branch[i], ds.gt[i]).sum() for i in range(4)]
    np.testing.assert_allclose(rewards, expected, rtol=1e-4, atol=1e-3)
    with pytest.raises(ValueError, match="needs the stream direction"):
        obs, _ = env.reset()
        agent.predict({k: v for k, v in obs.items() if k != "direction"})


def test_one_branch_agent_refuses_the_other_direction(ds: Any) -> None:
    from stable_baselines3.common.evaluation import evaluate_policy

    back = EDLKFAgent(model(ds, 2), branch="backward")
    back.name = "edlkf-backward"
    with pytest.raises(
        ValueError, match="edlkf-backward is the backward EDLKF branch but the env streams forward"
    ):
        evaluate_policy(back, KalPoseEnv(dataset=ds), n_eval_episodes=1)
    fwd = EDLKFAgent(model(ds, 1))
    with pytest.raises(ValueError, match="forward EDLKF branch but the env streams backward"):
        rollout(KalPoseEnv(dataset=ds, direction="backward"), fwd)
    _, _, info = rollout(BidirectionalEpisodes(KalPoseEnv(dataset=ds)), fwd)  # its forward episode is fine
    np.testing.assert_allclose(info["estimates"], fwd.estimate(ds)[0], atol=1e-4)


def test_a_checkpoint_of_another_role_is_refused(ds: Any, tmp_path: Path) -> None:
    shipped = WEIGHTS_DIR / "synthetic-mono_forward-no-stfem.json"
    with pytest.raises(CheckpointError, match=r"recorded role 'forward-no-stfem'.*use_stfem=False"):
        make_agent("edlkf-forward", checkpoint=shipped)
    with pytest.raises(CheckpointError, match=r"direction='forward' \(a 'backward' network has 'backward'\)"):
        make_agent("edlkf-backward", checkpoint=WEIGHTS_DIR / "synthetic-mono_forward.json")
    with pytest.raises(CheckpointError, match="use_stfem=True"):
        make_agent("edlkf-backward-no-stfem", checkpoint=WEIGHTS_DIR / "synthetic-mono_backward.json")
    save_edlkf(tmp_path / "online", model(ds, 3, context="causal"))
    with pytest.raises(CheckpointError, match="context='causal'"):
        make_agent("edlkf-forward", checkpoint=tmp_path / "online.json")
    # a fine-tuned forward network is a forward network; the run directory's own roles still load
    assert (
        make_agent("edlkf-forward", checkpoint=WEIGHTS_DIR / "synthetic-mono_forward-rl.json").model.stfem
        is not None
    )
    assert make_agent("edlkf-online", checkpoint=tmp_path / "online.json").model.causal
