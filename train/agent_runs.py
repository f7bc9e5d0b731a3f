"""Running and scoring the agents of a report: every agent (every training seed of the learned
ones) batched on the same windows (:func:`run_agents`), the metrics per protocol with the mean ± std
over seeds (:func:`score_runs`), the average over detector-noise draws (:func:`average_draws`), and
the check that a network runs on the window length it was trained on. :mod:`train.report` turns
what these return into the tables of ``results.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from agents import agent_names, make_agent
from kalpose_env.metrics import HIT_KEYS, PROTOCOLS, evaluate
from kalpose_env.windows import WindowsDataset
from train.seeds import pick_train_seeds

FloatArray = npt.NDArray[np.float64]

#: The headline metrics of every table, in their column order.
HEADLINE_KEYS = ("ared_pct", "acc_pi6_pct", "acc_pi18_pct", "mederr_deg", "mse_db")


@dataclass
class AgentRun:
    """Estimates of one agent: one array per training seed (one for non-learned agents)."""

    name: str
    estimates: list[FloatArray]
    seeds: list[int]
    seconds: float
    extra: dict[str, Any] = field(default_factory=dict)


def check_trained_window(agent: Any, window: int, option: str = "--window") -> None:
    """Refuse to run a network on windows of another length than it was trained on
    (``agent.trained_window``, read from its checkpoint; None: not recorded, not checked).

    Raises:
        ValueError: ``window`` differs from the trained T, naming both and the fix.
    """
    trained = getattr(agent, "trained_window", None)
    if trained is not None and int(trained) != int(window):
        raise ValueError(
            f"{getattr(agent, 'name', 'the agent')} was trained on windows of T = {trained} frames, but "
            f"{option} is {window}: pass {option} {trained}, or train it for T = {window} "
            f"(kalpose train --window {window})"
        )


def run_agents(
    names: Sequence[str],
    ds: WindowsDataset,
    make_kwargs: Mapping[str, Any],
    train_seeds: Sequence[int] = (0, 1, 2),
    progress: Callable[[str], None] | None = None,
) -> list[AgentRun]:
    """Run every agent (every training seed of learned ones) batched on the same windows."""
    import time

    unknown = [a for a in names if a not in agent_names()]
    if unknown:
        raise ValueError(f"unknown agent(s) {', '.join(unknown)}; valid agents: {', '.join(agent_names())}")
    runs = []
    for name in names:
        if progress:
            progress(name)
        t0 = time.perf_counter()
        agent = make_agent(name, **make_kwargs)
        check_trained_window(agent, ds.window)
        available = list(agent.train_seeds)
        if available:
            seeds = pick_train_seeds(name, train_seeds, available)
            ests, costs = [], []
            for s in seeds:
                a = agent if s == agent.train_seed else make_agent(name, **make_kwargs, train_seed=s)
                ests.append(a.estimate(ds))
                costs.append(a.training_cost())
        else:
            seeds, ests, costs = [], [agent.estimate(ds)], [agent.training_cost()]
        extra = {"training": costs} if all(c is not None for c in costs) else {}
        runs.append(AgentRun(name, ests, seeds, time.perf_counter() - t0, extra))
    return runs


def summarise_training(costs: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean / std over seeds of training wall time and frames (env steps); None where unknown."""
    out: dict[str, Any] = {"n_seeds": len(costs), "per_seed": [dict(c) for c in costs]}
    for key in ("wall_s", "frames", "env_steps"):
        vals = [c.get(key, 0) for c in costs]
        known = np.array([float(v) for v in vals if v is not None])
        out[key] = float(known.mean()) if len(known) == len(vals) and len(known) else None
        out[key + "_std"] = float(known.std(ddof=1)) if len(known) == len(vals) and len(known) > 1 else None
    return out


def _mean_std(values: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean of each metric over seeds, with ``<key>_std`` beside it; breakdowns recursively."""
    out: dict[str, Any] = {}
    for key, v0 in values[0].items():
        if isinstance(v0, dict):
            out[key] = _mean_std([v[key] for v in values])
        elif isinstance(v0, int | float):
            arr = np.array([float(v[key]) for v in values])
            out[key] = float(arr.mean()) if key != "n_frames" else int(v0)
            if key in HEADLINE_KEYS or key in HIT_KEYS:
                out[key + "_std"] = float(arr.std(ddof=1)) if len(arr) > 1 else 0.0
        else:
            out[key] = v0
    return out


def score_runs(
    runs: Sequence[AgentRun], ds: WindowsDataset, protocols: Sequence[str] = PROTOCOLS
) -> dict[str, Any]:
    """Metrics per protocol and agent (mean ± std over seeds)."""
    result: dict[str, Any] = {}
    for p in protocols:
        agents: dict[str, Any] = {}
        for run in runs:
            per_seed = [
                evaluate(e, ds.gt, ds.detected, ds.depth, ds.occlusion, p, dims=ds.dims)
                for e in run.estimates
            ]
            m = _mean_std(per_seed)
            if len(per_seed) > 1:
                keys = (*HEADLINE_KEYS[:4], *HIT_KEYS)
                m["per_seed"] = {k: [float(r[k]) for r in per_seed] for k in keys}  # type: ignore[arg-type]
            m["n_seeds"] = len(run.estimates)
            m["train_seeds"] = run.seeds
            m["seconds"] = run.seconds
            if "training" in run.extra:
                m["training"] = summarise_training(run.extra["training"])
            agents[run.name] = m
        result[p] = agents
    return result


def average_draws(per_draw: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One protocol's rows averaged over detector-noise draws (:func:`score_runs` of each draw).

    Every metric is the mean over draws; an agent with several training seeds keeps ``per_seed``
    (each seed's value averaged over draws) and its ``<key>_std`` is the std over seeds of those
    averages; in the breakdowns (``by_depth``, ``by_occlusion``) ``<key>_std`` is the mean over
    draws of each draw's std over seeds. ``n_frames`` is the mean over draws (rounded)."""
    if len(per_draw) == 1:
        return dict(per_draw[0])

    def avg(values: Sequence[Any]) -> Any:
        v0 = values[0]
        if isinstance(v0, Mapping):
            return {k: avg([v[k] for v in values]) for k in v0}
        if isinstance(v0, bool) or not isinstance(v0, int | float):
            return v0
        mean = float(np.mean([float(v) for v in values]))
        return round(mean) if isinstance(v0, int) else mean

    out: dict[str, Any] = {}
    for name in per_draw[0]:
        rows = [d[name] for d in per_draw]
        r = {
            k: avg([x[k] for x in rows]) for k in rows[0] if k not in ("per_seed", "train_seeds", "training")
        }
        for k in ("train_seeds", "training"):
            if k in rows[0]:
                r[k] = rows[0][k]
        r["seconds"] = float(sum(float(x["seconds"]) for x in rows))
        if "per_seed" in rows[0]:
            ps = {k: np.mean([x["per_seed"][k] for x in rows], axis=0) for k in rows[0]["per_seed"]}
            r["per_seed"] = {k: [float(v) for v in vals] for k, vals in ps.items()}
            for k, vals in ps.items():
                r[k + "_std"] = float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0
        out[name] = r
    return out
