"""``kalpose compare``: score agents on the same windows and print the table.

Every agent is run batched over one :class:`~kalpose_env.windows.WindowsDataset` (the same
arrays the env streams), so all rows of a table see exactly the same windows and frames.

Beside the table, every run reports each agent's 95 % interval from a bootstrap over the split's
tracks and the paired difference to a reference agent (``--reference``, default ``raw``) with its
interval (:mod:`train.intervals`); ``--detector-seeds K`` scores K independent detector-noise
draws of the same tracks and averages them (simulated detectors only).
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
from kalpose_env.scenarios import SCENARIOS, TEST_SPLIT, locked_test_build
from kalpose_env.windows import WindowsDataset
from train.intervals import N_BOOT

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
    reference: str | None = "raw"
    """The agent every other one is paired with in the interval table (``--reference``): the
    difference of each agent's mean to its, on the same resampled tracks (:mod:`train.intervals`).
    None, or the default ``raw`` when raw is not among the agents: no paired column."""
    detector_seeds: int = 1
    """Independent detector-noise draws of the split scored and averaged (``--detector-seeds K``):
    detector seeds ``seed, seed + 1, …, seed + K - 1`` on the same tracks (the first is the
    default draw, so K = 1 is the table as before). Simulated detectors only."""
    n_boot: int = N_BOOT
    """Bootstrap resamples of the interval table."""


def check_compare_args(args: CompareArgs) -> None:
    """Refuse a reference agent that is not scored, and detector draws of a file detector."""
    if args.detector_seeds < 1:
        raise ValueError(f"--detector-seeds must be at least 1, got {args.detector_seeds}")
    if args.detector_seeds > 1 and SCENARIOS[args.scenario].detector == "file":
        raise ValueError(
            f"--detector-seeds {args.detector_seeds}: scenario {args.scenario!r} reads detection files, "
            "which have one draw; drop --detector-seeds"
        )
    if args.reference is not None and args.reference != "raw" and args.reference not in args.agents:
        raise ValueError(
            f"--reference {args.reference!r} is not among --agents ({', '.join(args.agents)}): add it"
        )


def draw_seeds(args: CompareArgs) -> list[int]:
    """The detector seeds of the scored draws (:attr:`CompareArgs.detector_seeds`); on the locked
    test split the seeds its draws use (:func:`kalpose_env.scenarios.locked_test_build`)."""
    seeds = [args.seed + k for k in range(args.detector_seeds)]
    if args.split == TEST_SPLIT:
        return [locked_test_build(args.scenario, args.seed, s)[2] for s in seeds]
    return seeds


def draw_windows(args: CompareArgs) -> list[WindowsDataset]:
    """The scored windows of every detector-noise draw (the first: :func:`scenario_windows`), each
    subsampled the same way (``--windows``)."""
    out = [subsample(scenario_windows(args), args.windows)]
    for det_seed in draw_seeds(args)[1:]:
        out.append(subsample(scenario_windows(args, detector_seed=det_seed), args.windows))
    return out


def interval_tables(
    draws: Sequence[WindowsDataset],
    estimates: Sequence[dict[str, list[Any]]],
    args: CompareArgs,
    protocols: Sequence[str],
) -> dict[str, Any]:
    """Per protocol, :func:`train.intervals.bootstrap_table` of the draws' estimates (one dict of
    agent -> per-seed estimates per draw), with the draws' detector seeds."""
    from train.intervals import Draw, bootstrap_table

    ref = args.reference if args.reference in args.agents else None
    rows = [
        Draw(ds.gt, ds.detected, ds.sequence, ds.track, est) for ds, est in zip(draws, estimates, strict=True)
    ]
    out = {}
    for p in protocols:
        table = bootstrap_table(rows, p, reference=ref, n_boot=args.n_boot)
        table["detector_seeds"] = draw_seeds(args)
        out[p] = table
    return out


def scenario_windows(
    args: CompareArgs, split: str | None = None, detector_seed: int | None = None
) -> WindowsDataset:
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
    if detector_seed is not None:
        options["detector_seed"] = detector_seed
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


def weights_kwargs(run: str | Path | None, scenario: str, agents: Sequence[str] = ()) -> dict[str, Any]:
    """The agent keyword arguments that load learned weights and noise fits from a run directory
    ``run`` (``--weights RUN``): ``checkpoint=RUN`` and, when ``RUN/kf_tuned.json`` exists,
    ``params_path`` to it. Empty when ``run`` is None.

    Raises:
        FileNotFoundError: ``run`` is not a directory, or one of ``agents`` reads KF noise fits and
            ``RUN/kf_tuned.json`` is missing (:func:`train.cli_args.check_run_fits`).
        ValueError: its ``kf_tuned.json`` holds no fit of ``scenario`` (a tuned agent would
            otherwise fit on the fly, or use another scenario's noise, without saying so).
    """
    if run is None:
        return {}
    from agents.kalman.params import read_params

    d = Path(run)
    if not d.is_dir():
        raise FileNotFoundError(f"--weights run directory not found: {d}")
    from train.cli_args import check_run_fits

    check_run_fits(d, agents, scenario)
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
    check_compare_args(args)
    draws = draw_windows(args)
    ds = draws[0]
    if "association" in ds.notes:
        logger.info("%s", ds.notes["association"])
    train_split = "subtrain"
    train_ds: WindowsDataset | None = None
    per_draw: list[dict[str, Any]] = [{} for _ in draws]
    estimates: list[dict[str, list[Any]]] = [{} for _ in draws]
    run_kw = weights_kwargs(args.weights, args.scenario, args.agents)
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
        for k, dk in enumerate(draws):
            est = agent.estimate(dk)
            res = evaluate(est, dk.gt, dk.detected, dk.depth, dk.occlusion, args.protocol, dims=dk.dims)
            res["frame"] = agent.frame
            per_draw[k][name] = res
            estimates[k][name] = [est]
        elapsed = time.perf_counter() - t0
        for k in range(len(draws)):
            per_draw[k][name]["seconds"] = elapsed / len(draws)
    from train.agent_runs import average_draws

    return {
        "scenario": args.scenario,
        "protocol": args.protocol,
        "split": args.split or SCENARIOS[args.scenario].split,
        "n_windows": ds.n_windows,
        "detector_seeds": draw_seeds(args),
        "agents": average_draws(per_draw),
        "intervals": interval_tables(draws, estimates, args, [args.protocol])[args.protocol],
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
    from train import agent_runs, report

    check_compare_args(args)
    draws = draw_windows(args)
    ds = draws[0]
    train_ds = scenario_windows(args, split="subtrain") if any(a != "raw" for a in args.agents) else None
    kwargs = {"scenario": args.scenario, "train": train_ds, "model": ds.model, "seed": args.seed}
    if args.frame is not None:
        kwargs["frame"] = args.frame
    kwargs.update(weights_kwargs(args.weights, args.scenario, args.agents))
    kwargs.update(agent_kwargs or {})
    all_runs = []
    for k, dk in enumerate(draws):
        if len(draws) > 1:
            logger.info("  detector draw %d of %d (detector seed %d)", k + 1, len(draws), draw_seeds(args)[k])
        all_runs.append(
            agent_runs.run_agents(
                args.agents, dk, kwargs, train_seeds, progress=lambda n: logger.info("  running %s …", n)
            )
        )
    runs = all_runs[0]
    scored = [agent_runs.score_runs(r, dk) for r, dk in zip(all_runs, draws, strict=True)]
    out_dir = Path(out)
    result: dict[str, Any] = {
        "scenario": args.scenario,
        "split": args.split or SCENARIOS[args.scenario].split,
        "n_windows": ds.n_windows,
        "window": ds.window,
        "detector_seeds": draw_seeds(args),
        "protocols": {p: agent_runs.average_draws([s[p] for s in scored]) for p in scored[0]},
        "intervals": interval_tables(
            draws, [{r.name: r.estimates for r in rs} for rs in all_runs], args, list(scored[0])
        ),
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
    text = title + "\n\n" + report.table_main(full["protocols"][protocol])
    boot = full.get("intervals", {}).get(protocol)
    if boot:
        text += "\n" + report.table_intervals(boot)
    return text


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
    them, each agent's ARED × the oracle's in a last column), then the interval table
    (:func:`train.report.table_intervals`) when the result has one."""
    from train import report

    oracle = result["agents"].get("rts-oracle")  # knows the detector's hidden states: ARED × it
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
        rows.append(f"| {report.agent_label(name)} | " + " | ".join(cells) + " |")
    title = (
        f"{result['scenario']} · split {result['split']} · protocol {result['protocol']} · "
        f"{result['n_windows']} windows"
    )
    frames = sorted({str(r["frame"]) for r in result["agents"].values() if "frame" in r})
    if frames:
        title += f" · frame {', '.join(frames)}"
    seeds = result.get("detector_seeds") or []
    if len(seeds) > 1:
        title += f" · mean of {len(seeds)} detector draws"
    text = title + "\n\n" + "\n".join(rows) + "\n"
    if any(n in report.SCORE_READERS for n in result["agents"]):
        text += "\n" + report.SCORE_NOTE + "\n"
    if result.get("intervals"):
        text += "\n" + report.table_intervals(result["intervals"])
    return text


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
