"""``kalpose compare``: score agents on the same windows and print the table.

Every agent is run batched over one :class:`~kalpose_env.windows.WindowsDataset` (the same
arrays the env streams), so all rows of a table see exactly the same windows and frames.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agents import agent_names, make_agent
from kalpose_env import windows
from kalpose_env.atomic import atomic_write_json
from kalpose_env.metrics import PROTOCOLS, evaluate
from kalpose_env.scenarios import SCENARIOS
from kalpose_env.windows import WindowsDataset

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CompareArgs:
    """Arguments of one comparison (see ``kalpose compare --help``)."""

    scenario: str = "synthetic-mono"
    agents: tuple[str, ...] = ("raw",)
    split: str | None = None
    protocol: str = "detected"
    detections: str | None = None
    sequences: tuple[int, ...] | None = None
    windows: int | None = None
    seed: int = 0
    kitti_root: str | None = None
    window: int = 20
    frame: str | None = None
    """``camera`` or ``world`` for every agent (None: each agent's default, :mod:`agents.frame`)."""
    train_sequences: tuple[int, ...] | None = None
    """Sequences of the training windows (``split="subtrain"``) when they must differ from
    ``sequences``, e.g. a held-out subset of a detections folder that holds subtrain files only."""
    weights: str | None = None
    """A training-run directory (``kalpose train --out RUN`` / ``kalpose fit-kf --out RUN``): learned
    agents load their checkpoints from it, tuned KF/RTS agents its ``kf_tuned.json``."""
    train_seed: int | None = None
    """The training seed of the learned agents' shipped weights that :func:`run_compare` scores
    (``--train-seeds S`` without ``--out``); None: seed 0 (each agent's default)."""


def scenario_windows(args: CompareArgs, split: str | None = None) -> WindowsDataset:
    """The windows dataset of a scenario and split (default: the scenario's evaluation split).

    The training windows (``split="subtrain"``) use ``args.train_sequences`` when given (else
    ``args.sequences``). A scenario with its own detections directory (``kitti-pointrcnn``) reads
    its training windows from that directory even when ``--detections`` points the scored
    windows elsewhere: its shipped models and fits were made on those files, and the other
    directory need not hold the training sequences."""
    options: dict[str, Any] = {}
    if args.kitti_root is not None:
        options["kitti_root"] = args.kitti_root
    training = split == "subtrain"
    if training and args.train_sequences:
        options["sequences"] = list(args.train_sequences)
    elif args.sequences:
        options["sequences"] = list(args.sequences)
    detections = args.detections
    if training and SCENARIOS[args.scenario].detections is not None:
        detections = None  # the scenario's own directory
    return windows.scenario_windows(
        args.scenario,
        split or args.split,
        window=args.window,
        seed=args.seed,
        detections=detections,
        **options,
    )


def weights_kwargs(run: str | Path | None, scenario: str) -> dict[str, Any]:
    """The agent keyword arguments that load learned weights and noise fits from a run directory
    ``run`` (``--weights RUN``): ``checkpoint=RUN`` and, when ``RUN/kf_tuned.json`` exists,
    ``params_path`` to it. Empty when ``run`` is None.

    Raises:
        FileNotFoundError: ``run`` is not a directory.
        ValueError: its ``kf_tuned.json`` holds no fit of ``scenario`` (a tuned agent would
            otherwise fit on the fly, or use another scenario's noise, without saying so).
    """
    if run is None:
        return {}
    from agents.kalman.params import read_params

    d = Path(run)
    if not d.is_dir():
        raise FileNotFoundError(f"--weights run directory not found: {d}")
    kw: dict[str, Any] = {"checkpoint": str(d)}
    fits = d / "kf_tuned.json"
    if fits.is_file():
        have = sorted(read_params(fits)["entries"])
        if scenario not in have:
            raise ValueError(
                f"{fits} holds KF fits of {', '.join(have) or 'no scenario'}, not of {scenario!r}: "
                f"run `kalpose fit-kf {scenario} ... --out {d}`, or score the scenario it was fitted on"
            )
        kw["params_path"] = str(fits)
    return kw


def subsample(ds: WindowsDataset, n: int | None) -> WindowsDataset:
    """``n`` windows evenly spread over the dataset (all of them if n is None or too large)."""
    if n is not None and n <= 0:
        raise ValueError(f"--windows must be positive, got {n}")
    return ds.spread(n)


def run_compare(args: CompareArgs) -> dict[str, Any]:
    """Score every agent on the same windows; returns the JSON-ready result dict."""
    if args.protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {args.protocol!r}; valid: {', '.join(PROTOCOLS)}")
    unknown = [a for a in args.agents if a not in agent_names()]
    if unknown:
        raise ValueError(f"unknown agent(s) {', '.join(unknown)}; valid agents: {', '.join(agent_names())}")
    ds = subsample(scenario_windows(args), args.windows)
    if "association" in ds.notes:
        logger.info("%s", ds.notes["association"])
    train_split = "subtrain"
    train_ds: WindowsDataset | None = None
    results: dict[str, Any] = {}
    run_kw = weights_kwargs(args.weights, args.scenario)
    for name in args.agents:
        if train_ds is None and name != "raw":
            train_ds = scenario_windows(args, split=train_split)
        t0 = time.perf_counter()
        agent = make_agent(
            name,
            scenario=args.scenario,
            train=train_ds,
            model=ds.model,
            seed=args.seed,
            frame=args.frame,
            **({} if name == "raw" else run_kw),
            **({} if args.train_seed is None else {"train_seed": args.train_seed}),
        )
        est = agent.estimate(ds)
        elapsed = time.perf_counter() - t0
        res = evaluate(est, ds.gt, ds.detected, ds.depth, ds.occlusion, args.protocol, dims=ds.dims)
        res["seconds"] = elapsed
        res["frame"] = agent.frame
        results[name] = res
    return {
        "scenario": args.scenario,
        "protocol": args.protocol,
        "split": args.split or SCENARIOS[args.scenario].split,
        "n_windows": ds.n_windows,
        "agents": results,
    }


def run_full_report(
    args: CompareArgs,
    out: str | Path,
    train_seeds: Sequence[int] = (0, 1, 2),
    figures: bool = True,
    agent_kwargs: dict[str, Any] | None = None,
    ap: bool = True,
) -> dict[str, Any]:
    """``kalpose compare --out DIR``: both protocols, seeds of learned agents, tables 2–5, figures;
    for KITTI scenarios (unless ``ap`` is False) Table 1, the AP of raw and smoothed detections
    (:mod:`train.ap_table`, ``result["ap"]``)."""
    from train import report

    ds = subsample(scenario_windows(args), args.windows)
    train_ds = scenario_windows(args, split="subtrain") if any(a != "raw" for a in args.agents) else None
    kwargs = {"scenario": args.scenario, "train": train_ds, "model": ds.model, "seed": args.seed}
    if args.frame is not None:
        kwargs["frame"] = args.frame
    kwargs.update(weights_kwargs(args.weights, args.scenario))
    kwargs.update(agent_kwargs or {})
    runs = report.run_agents(
        args.agents, ds, kwargs, train_seeds, progress=lambda n: logger.info("  running %s …", n)
    )
    out_dir = Path(out)
    result: dict[str, Any] = {
        "scenario": args.scenario,
        "split": args.split or SCENARIOS[args.scenario].split,
        "n_windows": ds.n_windows,
        "window": ds.window,
        "protocols": report.score_runs(runs, ds),
    }
    if figures:
        weights = Path(__file__).resolve().parent.parent / "agents" / "weights"
        logs = sorted(  # shipped supervised training logs (RL fine-tuning is plotted apart)
            p for p in weights.glob(f"{args.scenario}_*.log.csv") if not p.name.endswith("-rl.log.csv")
        )
        result["figures"] = report.make_figures(ds, runs, out_dir, logs, kwargs)
        rl_fig = rl_curves(args.scenario, args.agents, out_dir / "fig_rl_curves.png")
        if rl_fig is not None:
            result["figures"].append(str(rl_fig))
    from train import ap_table

    if ap and ap_table.applies(args.scenario):
        result["ap"] = ap_table.ap_results(
            args, kwargs, out_dir, train_seeds, progress=lambda n: logger.info("  %s …", n)
        )
    report.write_report(result, out_dir)
    return result


def report_table(full: dict[str, Any], protocol: str) -> str:
    """The table ``kalpose compare --out`` prints: results.md's Table 2 of ``protocol`` (the same
    numbers: learned agents as mean ± std over their training seeds), under a title line."""
    from train import report

    if protocol not in full["protocols"]:
        raise ValueError(f"unknown protocol {protocol!r}; valid: {', '.join(full['protocols'])}")
    title = (
        f"{full['scenario']} · split {full['split']} · protocol {protocol} · {full['n_windows']} windows"
        " · learned agents: mean ± std over training seeds (as results.md)"
    )
    return title + "\n\n" + report.table_main(full["protocols"][protocol])


def report_result(full: dict[str, Any], protocol: str) -> dict[str, Any]:
    """``kalpose compare --out ... --json PATH``: the run_compare JSON shape (per agent the metric
    keys, ``by_depth``, ``by_occlusion``) holding the report's numbers for ``protocol`` (means over
    training seeds, with ``<key>_std``, ``n_seeds`` and ``train_seeds`` beside them)."""
    return {
        "scenario": full["scenario"],
        "protocol": protocol,
        "split": full["split"],
        "n_windows": full["n_windows"],
        "agents": full["protocols"][protocol],
    }


def rl_curves(scenario: str, agents: Sequence[str], path: Path) -> Path | None:
    """The RL learning-curve figure for the RL agents among ``agents`` (every shipped seed)."""
    from agents.deepkalpose import seed_dir, shipped_seeds
    from agents.rl_tuned.agent import seed_model_dir, shipped_rl_seeds
    from agents.rl_tuned.policies import ALGOS, model_stem
    from train import figures

    tuners = {
        name: [
            model_stem(algo, scenario, seed_model_dir(s)).with_name(f"{algo}-{scenario}-curve.csv")
            for s in shipped_rl_seeds(algo, scenario)
        ]
        for algo, name in ALGOS.items()
        if name in agents
    }
    fine = {
        f"{role} branch": [
            seed_dir(s) / f"{scenario}_{role}-rl.log.csv" for s in shipped_seeds(scenario, [f"{role}-rl"])
        ]
        for role, names in (
            ("forward", ("edlkf-forward-rl", "deepkalpose-rl")),
            ("backward", ("edlkf-backward-rl", "deepkalpose-rl")),
        )
        if any(n in agents for n in names)
    }
    return figures.rl_curves_figure(tuners, fine, path)


HEADLINE = (
    ("ARED %", "ared_pct", "{:.2f}"),
    ("Acc(π/6) %", "acc_pi6_pct", "{:.2f}"),
    ("Acc(π/18) %", "acc_pi18_pct", "{:.2f}"),
    ("Mederr °", "mederr_deg", "{:.2f}"),
    ("MSE dB", "mse_db", "{:.2f}"),
    ("frames", "n_frames", "{:d}"),
)


def format_table(result: dict[str, Any]) -> str:
    """A Markdown table of the headline metrics, one row per agent (with ``rts-oracle`` among
    them, each agent's ARED × the oracle's in a last column)."""
    oracle = result["agents"].get("rts-oracle")  # the mono scenarios' bound: each agent's ARED × it
    head = "| agent | " + " | ".join(h for h, _, _ in HEADLINE) + " |"
    if oracle:
        head += " ARED ×rts-oracle |"
    sep = "|---|" + "---:|" * (len(HEADLINE) + (1 if oracle else 0))
    rows = [head, sep]
    for name, res in result["agents"].items():
        cells = []
        for _, key, fmt in HEADLINE:
            v = res[key]
            cells.append(fmt.format(int(v)) if key == "n_frames" else fmt.format(float(v)))
        if oracle:
            cells.append(f"{float(res['ared_pct']) / float(oracle['ared_pct']):.3f}")
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    title = (
        f"{result['scenario']} · split {result['split']} · protocol {result['protocol']} · "
        f"{result['n_windows']} windows"
    )
    frames = sorted({str(r["frame"]) for r in result["agents"].values() if "frame" in r})
    if frames:
        title += f" · frame {', '.join(frames)}"
    return title + "\n\n" + "\n".join(rows) + "\n"


def write_result(result: dict[str, Any], path: str | Path) -> Path:
    """Write the comparison JSON atomically."""
    return atomic_write_json(path, result)


def parse_agents(text: str) -> tuple[str, ...]:
    names = tuple(a.strip() for a in text.split(",") if a.strip())
    if not names:
        raise ValueError("--agents needs at least one agent name")
    return names


def parse_sequences(items: Sequence[str] | None) -> tuple[int, ...] | None:
    if not items:
        return None
    out: list[int] = []
    for item in items:
        for part in item.split(","):
            if part.strip():
                out.append(int(part))
    return tuple(out)
