"""The RL agents trained on a hit-or-miss reward (issue #18) are shipped for kitti-mono and
synthetic-mono (the tables' tuners, EDLKF branches and hybrid fine-tunings) with training seeds 0, 1, 2:
each loads by ``train_seed``, records the reward it was trained on and its RL cost, and (the EDLKF and
hybrid fine-tunings) started from the supervised weights of the same seed."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents import make_agent

KITTI = "kitti-mono"
SYNTH = "synthetic-mono"
ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    ("scenario", "algo", "reward"),
    [
        (KITTI, "ppo", "iou3d"),
        (KITTI, "ppo", "acc"),
        (KITTI, "recurrent-ppo", "iou3d"),
        (KITTI, "torchrl-ppo", "iou3d"),
        (SYNTH, "ppo", "iou3d"),
        (SYNTH, "ppo", "acc"),
        (SYNTH, "recurrent-ppo", "iou3d"),
        (SYNTH, "torchrl-ppo", "iou3d"),
    ],
)
def test_hit_reward_tuners_three_seeds(scenario: str, algo: str, reward: str) -> None:
    from agents.rl_tuned.agent import seed_model_dir
    from agents.rl_tuned.policies import agent_name, model_stem

    name = agent_name(algo, reward)
    for s in (0, 1, 2):
        meta = json.loads(
            model_stem(algo, scenario, seed_model_dir(s), reward).with_suffix(".json").read_text()
        )
        assert meta["reward"] == reward and meta["args"]["seed"] == s and meta["args"]["reward"] == reward
        agent = make_agent(name, scenario=scenario, train_seed=s)
        assert agent.train_seed == s
        cost = agent.training_cost()
        assert cost is not None and cost["env_steps"] == meta["train"]["env_steps"] > 0


@pytest.mark.parametrize(
    ("scenario", "branch", "reward"),
    [
        (KITTI, "forward", "iou3d"),
        (KITTI, "forward", "acc"),
        (KITTI, "backward", "iou3d"),
        (KITTI, "backward", "acc"),
        (SYNTH, "forward", "iou3d"),
        (SYNTH, "forward", "acc"),
        (SYNTH, "backward", "iou3d"),
    ],
)
def test_hit_reward_edlkf_branches_three_seeds(scenario: str, branch: str, reward: str) -> None:
    from agents.deepkalpose import seed_dir

    m = np.zeros((2, 20, 4))
    m[..., 2] = 20.0
    for s in (0, 1, 2):
        meta = json.loads((seed_dir(s) / f"{scenario}_{branch}-rl-{reward}.json").read_text())
        assert meta["training"] == {
            "kind": "rl-finetune",
            "from": f"{scenario}_{branch}",
            "from_seed": s,
            "reward": reward,
        }
        agent = make_agent(f"edlkf-{branch}-rl-{reward}", scenario=scenario, train_seed=s)
        est = agent.estimate_arrays(m, np.ones((2, 20), bool))
        assert est.shape == (2, 20, 4) and np.isfinite(est).all()


@pytest.mark.parametrize(
    ("scenario", "reward"), [(KITTI, "iou3d"), (KITTI, "acc"), (SYNTH, "iou3d"), (SYNTH, "acc")]
)
def test_hit_reward_hybrids_three_seeds(scenario: str, reward: str) -> None:
    from agents.deepkalpose import seed_dir
    from agents.hybrid import load_hybrid_net

    for s in (0, 1, 2):
        net, meta = load_hybrid_net(seed_dir(s) / f"{scenario}_hybrid-rts-rl-{reward}.json")
        start, start_meta = load_hybrid_net(seed_dir(s) / f"{scenario}_hybrid-rts.json")
        t = meta["training"]
        assert t["reward"] == reward and meta["train_seed"] == s and t["recipe"]["reward"] == reward
        assert t["start"] == str((seed_dir(s) / f"{scenario}_hybrid-rts").relative_to(ROOT))
        assert t["cost"]["env_steps"] > 0 and t["select_hit_pct_best"] >= t["select_hit_pct_start"]
        same = all(
            np.array_equal(a.detach().numpy(), b.detach().numpy())
            for a, b in zip(net.state_dict().values(), start.state_dict().values(), strict=True)
        )
        # best iteration 0 keeps the supervised weights exactly; any other iteration moved them
        assert same == (t["best_iteration"] == 0)
        assert meta["base"] == start_meta["base"]


@pytest.mark.parametrize(("scenario", "reward"), [(KITTI, "iou3d"), (SYNTH, "iou3d"), (KITTI, "acc")])
def test_deepkalpose_rl_hit_pairs_the_shipped_hit_branches(scenario: str, reward: str) -> None:
    """``deepkalpose-rl-REWARD`` (iou3d: kitti-mono, synthetic-mono; acc: kitti-mono) is the
    empirical-COB pair of the same seed's ``edlkf-forward-rl-REWARD`` and ``edlkf-backward-rl-REWARD``
    (the backward one run on reversed windows), for every shipped seed."""
    m = np.zeros((2, 20, 4))
    m[..., 2] = np.linspace(15.0, 25.0, 20)
    det = np.ones((2, 20), bool)
    det[1, 5:8] = False
    for s in (0, 1, 2):
        pair = make_agent(f"deepkalpose-rl-{reward}", scenario=scenario, train_seed=s)
        assert pair.train_seeds == [0, 1, 2]
        fwd, bwd = pair.branches(m, det)  # type: ignore[attr-defined]
        f = make_agent(f"edlkf-forward-rl-{reward}", scenario=scenario, train_seed=s).estimate_arrays(m, det)
        b = make_agent(f"edlkf-backward-rl-{reward}", scenario=scenario, train_seed=s)
        np.testing.assert_allclose(fwd, f, atol=1e-6)
        np.testing.assert_allclose(bwd, b.estimate_arrays(m[:, ::-1], det[:, ::-1])[:, ::-1], atol=1e-6)
