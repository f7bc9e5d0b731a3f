"""benchmarks/rl_hit_rewards.py: the paired per-seed Δ table against hand-computed differences, which
references each RL agent is paired with, and the learning-curve figure drawn from the shipped curves."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def _module() -> Any:  # benchmarks/ is not a package
    spec = importlib.util.spec_from_file_location("rl_hit_rewards", ROOT / "benchmarks" / "rl_hit_rewards.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(**per_seed: list[float]) -> dict[str, Any]:
    out: dict[str, Any] = {k: float(np.mean(v)) for k, v in per_seed.items()}
    out["per_seed"] = per_seed
    out["n_seeds"] = len(next(iter(per_seed.values())))
    return out


KEYS = ("iou3d_hit_pct", "acc_hit_pct", "ared_pct", "mederr_deg")


def _rows() -> dict[str, dict[str, Any]]:
    start = _row(
        iou3d_hit_pct=[40.0, 41.0, 42.0],
        acc_hit_pct=[80.0, 80.0, 80.0],
        ared_pct=[2.5] * 3,
        mederr_deg=[0.8] * 3,
    )
    rl_acc = _row(
        iou3d_hit_pct=[40.5, 41.0, 42.0],
        acc_hit_pct=[80.1, 80.4, 79.9],
        ared_pct=[2.4, 2.5, 2.5],
        mederr_deg=[0.7, 0.8, 0.8],
    )
    tuner = _row(
        iou3d_hit_pct=[22.0, 22.5], acc_hit_pct=[70.0, 70.0], ared_pct=[4.0] * 2, mederr_deg=[1.4] * 2
    )
    base = _row(
        iou3d_hit_pct=[21.9, 22.0], acc_hit_pct=[70.0, 70.0], ared_pct=[4.0] * 2, mederr_deg=[1.4] * 2
    )
    paper = _row(
        iou3d_hit_pct=[22.2, 22.2], acc_hit_pct=[70.0, 70.0], ared_pct=[4.0] * 2, mederr_deg=[1.4] * 2
    )
    return {
        "hybrid-rts": start,
        "hybrid-rts-rl-acc": rl_acc,
        "rl-recurrent-ppo-iou3d": tuner,
        "rl-recurrent-ppo-iou3d@0": base,
        "rl-recurrent-ppo": paper,
    }


def test_paired_deltas_are_seed_by_seed_differences() -> None:
    mod = _module()
    rows = _rows()
    d = mod.paired_deltas(rows["hybrid-rts-rl-acc"], rows["hybrid-rts"], "acc_hit_pct")
    np.testing.assert_allclose(d, [0.1, 0.4, -0.1], atol=1e-12)
    # a single-run reference (no per_seed) is repeated for every seed
    d1 = mod.paired_deltas(rows["hybrid-rts-rl-acc"], {"acc_hit_pct": 80.0}, "acc_hit_pct")
    np.testing.assert_allclose(d1, [0.1, 0.4, -0.1], atol=1e-12)


def test_references_and_targets() -> None:
    mod = _module()
    rows = _rows()
    assert mod.references("hybrid-rts-rl-acc", rows) == ["hybrid-rts"]
    assert mod.references("rl-recurrent-ppo-iou3d", rows) == ["rl-recurrent-ppo-iou3d@0", "rl-recurrent-ppo"]
    assert mod.target_key("hybrid-rts-rl-acc") == "acc_hit_pct"
    assert mod.target_key("rl-recurrent-ppo-iou3d") == "iou3d_hit_pct"


def test_pair_table_numbers() -> None:
    mod = _module()
    lines = mod.pair_table(_rows()).splitlines()
    acc = next(line for line in lines if line.startswith("| hybrid-rts-rl-acc | hybrid-rts |"))
    cells = [c.strip() for c in acc.strip("|").split("|")]
    # Δacc per seed +0.1, +0.4, −0.1: mean 0.133…, sample std 0.2517
    assert cells[2] == "acc %" and cells[3] == "+0.10, +0.40, -0.10" and cells[4] == "+0.13 ± 0.25"
    # Δ3D-IoU (+0.5, 0, 0) / 3, ΔARED and ΔMederr (−0.1, 0, 0) / 3
    assert cells[5] == "+0.17" and cells[6] == "+0.13" and cells[7] == "-0.033" and cells[8] == "-0.033"
    vs_paper = next(line for line in lines if "| rl-recurrent-ppo-iou3d | rl-recurrent-ppo |" in line)
    cells = [c.strip() for c in vs_paper.strip("|").split("|")]
    assert cells[3] == "-0.20, +0.30" and cells[4] == "+0.05 ± 0.35"
    vs_base = next(line for line in lines if "| rl-recurrent-ppo-iou3d | rl-recurrent-ppo-iou3d@0 |" in line)
    assert "+0.10, +0.50" in vs_base


@pytest.mark.parametrize("scenario", ["kitti-mono", "synthetic-mono"])
def test_curves_figure_draws_every_shipped_family(
    tmp_path: Path, scenario: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mod = _module()
    captured: list[Any] = []
    real_close = plt.close
    monkeypatch.setattr(plt, "close", captured.append)
    path = mod.curves_figure(scenario, tmp_path / "curves.png")
    assert path is not None and path.is_file() and path.stat().st_size > 10_000
    fig = captured[-1]
    labels = [set(ax.get_legend_handles_labels()[1]) for ax in fig.axes]
    assert {"rl-ppo-iou3d", "rl-ppo-acc", "rl-recurrent-ppo-iou3d", "rl-torchrl-ppo-iou3d"} <= labels[0]
    assert {"edlkf-forward-rl-iou3d", "edlkf-backward-rl-iou3d", "edlkf-forward-rl-acc"} <= labels[1]
    if scenario == "kitti-mono":
        assert "edlkf-backward-rl-acc" in labels[1]
    assert {"hybrid-rts-rl-iou3d", "hybrid-rts-rl-acc"} <= labels[2]
    # every hybrid line starts at 0 (iteration 0 is the supervised start itself)
    for line in fig.axes[2].get_lines():
        assert line.get_ydata()[0] == 0.0
    real_close(fig)


def test_detector_yaw_control_takes_the_measured_yaw_on_detected_frames_only() -> None:
    """The no-learning control of issue #25: a supervised EDLKF run with the detector's yaw where
    detected (positions and missed frames unchanged), paired with the RL agents that started there."""
    from types import SimpleNamespace

    from train.agent_runs import AgentRun

    mod = _module()
    rng = np.random.default_rng(0)
    meas = rng.normal(size=(5, 6, 4))
    det = rng.random((5, 6)) < 0.7
    ests = [rng.normal(size=(5, 6, 4)) for _ in range(2)]
    runs = [AgentRun("edlkf-forward", ests, [0, 1], 1.0), AgentRun("raw", [meas], [], 0.0)]
    (ctrl,) = mod.detector_yaw_runs(runs, SimpleNamespace(meas=meas, detected=det))
    assert ctrl.name == "edlkf-forward+detector-yaw" and ctrl.seeds == [0, 1]
    for c, e in zip(ctrl.estimates, ests, strict=True):
        np.testing.assert_array_equal(c[..., :3], e[..., :3])
        np.testing.assert_array_equal(c[..., 3][det], meas[..., 3][det])
        np.testing.assert_array_equal(c[..., 3][~det], e[..., 3][~det])
    rows = {"edlkf-forward": {}, "edlkf-forward+detector-yaw": {}, "edlkf-forward-rl-acc": {}}
    assert mod.references("edlkf-forward-rl-acc", rows) == ["edlkf-forward", "edlkf-forward+detector-yaw"]
