"""RL on hit-or-miss rewards against supervised training (issue #18): the table and the learning curves.

For one mono scenario, every agent is scored on the scenario's evaluation windows (``subval``,
detected frames: the paper's protocol) by the paper metrics (ARED, Acc(π/6), Acc(π/18), Mederr) and
by the hit metrics of :mod:`kalpose_env.metrics` (3D-IoU>0.7 rate: the estimated pose with the true
box size; ``acc`` rate: yaw error < π/18 and translation error < 5 %), mean ± std over the shipped
training seeds, with the training cost (RL env steps, wall time). RL agents are also compared with
their starting point *per seed* (Δ = RL − start on the same windows; the fine-tuned branch of seed s
started from the supervised branch of seed s, ``hybrid-rts-rl-iou3d`` of seed s from ``hybrid-rts`` of
seed s, the tuners from ``kf-cv-tuned``, their action 0).

The learning curves (``--figure``) read the shipped files only: the tuners' ``*-curve.csv`` (eval
miss rate on fixed subtrain windows, and the base filter's; SB3 PPO, RecurrentPPO, torchrl PPO), the
fine-tuned EDLKF branches' ``*_ROLE-rl-REWARD.log.csv`` (held-out miss rate; step 0 is the supervised
start) and the fine-tuned hybrid's ``*_hybrid-rts-rl-REWARD.log.csv`` (held-out hit rate; iteration 0
is ``hybrid-rts``).

The paired table gives, for every RL agent and each of its references (its start; for a fine-tuned
EDLKF also its start's no-learning control; for a hit-reward tuner also the same algorithm on the
paper reward), the Δ of the hit metric it targets per seed, mean ± std over seeds, and the mean Δ of
both hit rates, ARED and Mederr.

**The no-learning control** (issue #25): ``NAME+detector-yaw`` is the supervised agent ``NAME``
(``edlkf-forward``, ``edlkf-backward``, ``deepkalpose``) with its yaw replaced by the detector's own
measured yaw on every detected frame (positions unchanged, no training): the share of an RL gain on
``acc`` that needs nothing but the measurement's yaw. ``--run LABEL=AGENT:DIR,DIR,...`` (or
``PREFIX{0,1,2}``) adds a supervised control trained elsewhere (one training-run directory per
seed, in seed order, loaded as ``make_agent(AGENT, checkpoint=DIR)``), paired with the RL agents
that started from ``AGENT``:

    kalpose train --scenario kitti-mono --roles forward --loss yaw-l1 --seed S \\
        --out runs/yawl1/kitti-mono/seedS            # S = 0, 1, 2
    python benchmarks/rl_hit_rewards.py --scenario kitti-mono --out runs/rl-hit/kitti-mono \\
        --run 'edlkf-forward-yaw-l1=edlkf-forward:runs/yawl1/kitti-mono/seed{0,1,2}'

    python benchmarks/rl_hit_rewards.py --scenario kitti-mono --out runs/rl-hit/kitti-mono \\
        --figure docs/fig_rl_hit_curves.png
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents import agent_names  # noqa: E402
from kalpose_env.atomic import atomic_write_json, atomic_write_text  # noqa: E402
from kalpose_env.metrics import REWARDS  # noqa: E402
from train import agent_runs, report  # noqa: E402
from train.evaluate import CompareArgs, scenario_windows  # noqa: E402

SUPERVISED = ("raw", "kf-cv-tuned", "rts-cv-tuned", "edlkf-forward", "edlkf-backward", "deepkalpose")
RL_BASES = (
    "rl-ppo",
    "rl-recurrent-ppo",
    "rl-torchrl-ppo",
    "edlkf-forward-rl",
    "edlkf-backward-rl",
    "deepkalpose-rl",
    "hybrid-rts-rl",
)
KEYS = ("ared_pct", "acc_pi6_pct", "acc_pi18_pct", "mederr_deg", "iou3d_hit_pct", "acc_hit_pct")
TITLES = ("ARED %", "Acc(π/6) %", "Acc(π/18) %", "Mederr °", "3D-IoU>0.7 %", "acc %")


def shipped_agents(scenario: str) -> list[str]:
    """The supervised agents and every RL agent (each reward) with a shipped model for ``scenario``."""
    from agents import make_agent

    names = list(SUPERVISED)
    for base in RL_BASES:
        for reward in REWARDS:
            name = base if reward == "paper" else f"{base}-{reward}"
            if name not in agent_names():
                continue
            try:
                make_agent(name, scenario=scenario)
            except (FileNotFoundError, OSError, ValueError, RuntimeError):
                continue
            names.append(name)
            start = report.start_of(name)
            if start is not None and start not in names:
                names.append(start)  # the paired Δ needs the start (hybrid-rts for hybrid-rts-rl-iou3d)
    return names


def base_filter_runs(runs: list[agent_runs.AgentRun], ds: Any, scenario: str) -> list[agent_runs.AgentRun]:
    """``NAME@0`` for every RL tuner ``NAME``: the base filter of each seed's model (its action 0, the
    KF with the noise the model was trained around), the tuner's own starting point."""
    from agents import make_agent
    from agents.rl_tuned.agent import zero_agent

    out = []
    for run in runs:
        if not run.name.startswith("rl-"):
            continue
        ests = []
        for s in run.seeds or [0]:
            a = make_agent(run.name, scenario=scenario, train_seed=s)
            ests.append(zero_agent(a.spec, a.tuner.config).estimate(ds))  # type: ignore[attr-defined]
        out.append(agent_runs.AgentRun(f"{run.name}@0", ests, list(run.seeds), 0.0))
    return out


#: The supervised agents that get a no-learning control (module docstring).
CONTROLLED = ("edlkf-forward", "edlkf-backward", "deepkalpose")
#: The suffix of a control's name.
CONTROL = "+detector-yaw"


def detector_yaw_runs(runs: list[agent_runs.AgentRun], ds: Any) -> list[agent_runs.AgentRun]:
    """``NAME+detector-yaw`` for every run of :data:`CONTROLLED`: each seed's estimates with the
    detector's measured yaw on the detected frames (module docstring)."""
    det = np.asarray(ds.detected, dtype=bool)
    yaw = np.asarray(ds.meas, dtype=np.float64)[..., 3]
    out = []
    for run in runs:
        if run.name not in CONTROLLED:
            continue
        ests = []
        for e in run.estimates:
            c = np.array(e, dtype=np.float64, copy=True)
            c[..., 3] = np.where(det, yaw, c[..., 3])
            ests.append(c)
        out.append(agent_runs.AgentRun(run.name + CONTROL, ests, list(run.seeds), 0.0))
    return out


def _fmt(m: dict[str, Any], key: str) -> str:
    v = float(m[key])
    if m.get("n_seeds", 1) > 1:
        return f"{v:.2f} ± {float(m[key + '_std']):.2f}"
    return f"{v:.2f}"


def tables(rows: dict[str, Any], controls: dict[str, str] | None = None) -> str:
    """The scored table, the training cost and the paired per-seed Δ of each RL agent."""
    head = ["agent", "seeds", *TITLES, "RL env steps", "training wall s"]
    out = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name, r in rows.items():
        t = r.get("training") or {}
        steps = t.get("env_steps")
        wall = t.get("wall_s")
        cells = [str(r.get("n_seeds", 1)), *[_fmt(r, k) for k in KEYS]]
        cells.append("–" if not steps else f"{steps:,.0f}")
        if wall is None:
            cells.append("–")
        else:
            std = t.get("wall_s_std")
            cells.append(f"{wall:.0f}" + (f" ± {std:.0f}" if std is not None else ""))
        out.append(f"| {name} | " + " | ".join(cells) + " |")
    lines = ["\n".join(out), "", pair_table(rows, controls), ""]
    return "\n".join(lines)


def target_key(name: str) -> str:
    """The hit metric an RL agent was trained for: ``acc_hit_pct`` for ``*-acc``, else ``iou3d_hit_pct``
    (the paper-reward agents are read on the issue's headline metric, 3D-IoU>0.7)."""
    return "acc_hit_pct" if name.endswith("-acc") else "iou3d_hit_pct"


def trained_runs(
    specs: list[str], ds: Any, kwargs: dict[str, Any]
) -> tuple[list[agent_runs.AgentRun], dict[str, str]]:
    """The ``--run LABEL=AGENT:DIR,...`` controls (module docstring): their runs and label → agent."""
    from agents import make_agent

    runs, bases = [], {}
    for spec in specs:
        label, _, rest = spec.partition("=")
        agent, _, dirs = rest.partition(":")
        if not (label and agent and dirs):
            raise SystemExit(f"--run {spec!r}: expected LABEL=AGENT:DIR[,DIR...]")
        t0 = time.perf_counter()
        head, brace, tail = dirs.partition("{")
        if brace:  # PREFIX{a,b}SUFFIX
            items, _, suffix = tail.partition("}")
            paths = [head + item + suffix for item in items.split(",")]
        else:
            paths = dirs.split(",")
        ests = [make_agent(agent, **kwargs, checkpoint=d).estimate(ds) for d in paths]
        runs.append(agent_runs.AgentRun(label, ests, list(range(len(paths))), time.perf_counter() - t0))
        bases[label] = agent
    return runs, bases


def references(name: str, rows: dict[str, Any], controls: dict[str, str] | None = None) -> list[str]:
    """What an RL agent is paired with: its start (``NAME@0`` for a tuner: the base filter of each seed's
    model; the supervised start for a fine-tuning) and, for a hit-reward tuner, the same algorithm on
    the paper reward (``rl-recurrent-ppo`` for ``rl-recurrent-ppo-iou3d``)."""
    start = f"{name}@0" if f"{name}@0" in rows else report.start_of(name)
    refs = [start] if start is not None and start in rows else []
    if start is not None and start + CONTROL in rows:
        refs.append(start + CONTROL)
    refs += [label for label, base in (controls or {}).items() if base == start and label in rows]
    for reward in REWARDS:
        if reward != "paper" and name.startswith("rl-") and name.endswith(f"-{reward}"):
            paper = name[: -len(reward) - 1]
            if paper in rows:
                refs.append(paper)
    return refs


def paired_deltas(mine: dict[str, Any], ref: dict[str, Any], key: str) -> np.ndarray:
    """Per-seed ``mine − ref`` of ``key`` (seed s against seed s; a single-run reference is repeated)."""
    a = np.asarray(mine.get("per_seed", {}).get(key, [mine[key]]), dtype=float)
    b = np.asarray(ref.get("per_seed", {}).get(key, [ref[key]]), dtype=float)
    if len(b) == 1:
        b = np.repeat(b, len(a))
    n = min(len(a), len(b))
    return np.asarray(a[:n] - b[:n])


def pair_table(rows: dict[str, Any], controls: dict[str, str] | None = None) -> str:
    """Each RL agent minus its references, paired by seed: the targeted hit metric per seed and
    mean ± std (sample std over seeds), and the means of the other metrics' Δ."""
    head = [
        "RL agent",
        "paired with",
        "target",
        "Δtarget per seed (pts)",
        "mean ± std",
        "Δ3D-IoU>0.7",
        "Δacc",
        "ΔARED",
        "ΔMederr °",
    ]
    out = ["| " + " | ".join(head) + " |", "|---|---|---|" + "---:|" * (len(head) - 3)]
    for name, r in rows.items():
        for ref in references(name, rows, controls):
            key = target_key(name)
            d = paired_deltas(r, rows[ref], key)
            spread = f" ± {d.std(ddof=1):.2f}" if len(d) > 1 else ""
            means = [paired_deltas(r, rows[ref], k).mean() for k in ("iou3d_hit_pct", "acc_hit_pct")]
            out.append(
                f"| {name} | {ref} | {TITLES[KEYS.index(key)]} | {', '.join(f'{v:+.2f}' for v in d)} | "
                f"{d.mean():+.2f}{spread} | {means[0]:+.2f} | {means[1]:+.2f} | "
                f"{paired_deltas(r, rows[ref], 'ared_pct').mean():+.3f} | "
                f"{paired_deltas(r, rows[ref], 'mederr_deg').mean():+.3f} |"
            )
    return "\n".join(out)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


TUNER_STYLES = {"ppo": "-", "recurrent-ppo": "--", "torchrl-ppo": ":"}
BRANCH_STYLES = {"forward": "-o", "backward": "--s"}
REWARD_COLORS = {"iou3d": "tab:red", "acc": "tab:blue", "paper": "tab:gray"}


def _tuner_curves(ax: Any, scenario: str) -> bool:
    """Every shipped hit-reward tuner: eval hit rate − its base filter's on fixed subtrain windows."""
    from agents.rl_tuned.agent import seed_model_dir
    from agents.rl_tuned.policies import model_stem

    drawn = False
    for algo, style in TUNER_STYLES.items():
        for reward in REWARDS:
            if reward == "paper":
                continue
            first = True
            for s in (0, 1, 2):
                stem = model_stem(algo, scenario, seed_model_dir(s), reward)
                f = stem.with_name(f"{stem.name}-curve.csv")
                if not f.is_file():
                    continue
                pts = [r for r in _rows(f) if r["eval_loss"] not in ("", "nan")]
                xs = [float(r["env_steps"]) for r in pts]
                ys = [100.0 * (float(r["base_eval_loss"]) - float(r["eval_loss"])) for r in pts]
                label = f"rl-{algo}-{reward}" if first else None
                ax.plot(xs, ys, style, color=REWARD_COLORS[reward], alpha=0.8, label=label)
                first, drawn = False, True
    return drawn


def _edlkf_curves(ax: Any, scenario: str, variants: dict[str, Path]) -> bool:
    """Every shipped hit-reward EDLKF fine-tuning (``SCENARIO_ROLE-rl-REWARD.log.csv``: held-out miss
    rate per env step, step 0 the supervised start) and the unshipped ``variants``, dashed."""
    from agents.deepkalpose import seed_dir

    drawn = False
    for role, style in BRANCH_STYLES.items():
        for reward in REWARDS:
            if reward == "paper":
                continue
            first = True
            for s in (0, 1, 2):
                g = seed_dir(s) / f"{scenario}_{role}-rl-{reward}.log.csv"
                if not g.is_file():
                    continue
                pts = [r for r in _rows(g) if r["val_loss"] not in ("", "nan")]
                base = float(pts[0]["val_loss"])
                xs = [float(r["iteration"]) for r in pts]
                ys = [100.0 * (base - float(r["val_loss"])) for r in pts]
                label = f"edlkf-{role}-rl-{reward}" if first else None
                ax.plot(xs, ys, style, ms=3, color=REWARD_COLORS[reward], alpha=0.8, label=label)
                first, drawn = False, True
    for (label, f), c in zip(variants.items(), ("tab:green", "tab:purple", "tab:orange"), strict=False):
        pts = [r for r in _rows(f) if r["val_loss"] not in ("", "nan")]
        base = float(pts[0]["val_loss"])
        xs = [float(r["env_steps"]) for r in pts]
        ax.plot(xs, [100.0 * (base - float(r["val_loss"])) for r in pts], ":^", ms=3, color=c, label=label)
        drawn = True
    return drawn


def _hybrid_curves(ax: Any, scenario: str) -> bool:
    """Every shipped ``hybrid-rts-rl-REWARD`` fine-tuning (``SCENARIO_hybrid-rts-rl-REWARD.log.csv``):
    held-out deterministic hit rate on the trained reward − the supervised start's (iteration 0)."""
    from agents.deepkalpose import seed_dir

    drawn = False
    for reward in REWARDS:
        if reward == "paper":
            continue
        first = True
        for s in (0, 1, 2):
            g = seed_dir(s) / f"{scenario}_hybrid-rts-rl-{reward}.log.csv"
            if not g.is_file():
                continue
            pts = _rows(g)
            base = float(pts[0]["val_hit_pct"])
            xs = [float(r["env_steps"]) / 1e6 for r in pts]
            ys = [float(r["val_hit_pct"]) - base for r in pts]
            label = f"hybrid-rts-rl-{reward}" if first else None
            ax.plot(xs, ys, "-o", ms=3, color=REWARD_COLORS[reward], alpha=0.8, label=label)
            first, drawn = False, True
    return drawn


def curves_figure(scenario: str, path: Path, variants: dict[str, Path] | None = None) -> Path | None:
    """Held-out / eval hit rate on the trained reward against env steps, minus the start's, one line per
    seed, colour by reward, line style by algorithm or branch: the RL noise tuners (SB3 PPO, RecurrentPPO,
    torchrl PPO), the EDLKF branches' fine-tuning (``variants``: label → a ``kalpose finetune-rl --out``
    curve ``ROLE-rl-REWARD.log.csv`` of a run that was not shipped) and the hybrid-rts fine-tuning.
    Returns None when no curve is shipped."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(17.0, 4.8))
    drawn = [
        _tuner_curves(axes[0], scenario),
        _edlkf_curves(axes[1], scenario, variants or {}),
        _hybrid_curves(axes[2], scenario),
    ]
    if not any(drawn):
        plt.close(fig)
        return None
    for ax, title, xlab, ylab in (
        (
            axes[0],
            "RL noise tuners (one line per seed)",
            "environment steps",
            "hit rate − base filter's (action 0), points\n(1024 subtrain windows)",
        ),
        (
            axes[1],
            "EDLKF RL fine-tuning (per seed)",
            "environment steps",
            "hit rate − supervised start's, points\n(held-out tracks)",
        ),
        (
            axes[2],
            "hybrid-rts RL fine-tuning (per seed)",
            "rewarded frames (millions)",
            "hit rate − supervised start's, points\n(held-out sequences)",
        ),
    ):
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel(xlab)
        ax.set_ylabel(ylab)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(
        f"{scenario}: learning curves on the hit-or-miss reward each agent is trained on (higher is better)"
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="kitti-mono")
    ap.add_argument(
        "--agents", default=None, help="comma-separated (default: supervised + every shipped RL agent)"
    )
    ap.add_argument("--out", default=None, help="directory for results.json and table.md")
    ap.add_argument("--figure", default=None, help="PNG of the learning curves")
    ap.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="LABEL=CSV",
        help="an unshipped fine-tuning curve to draw",
    )
    ap.add_argument("--figure-only", action="store_true", help="draw the figure, score nothing")
    ap.add_argument(
        "--run",
        action="append",
        default=[],
        metavar="LABEL=AGENT:DIR,...",
        help="a supervised control trained elsewhere, one run directory per seed (module docstring)",
    )
    ns = ap.parse_args()
    t0 = time.perf_counter()
    variants = {v.split("=", 1)[0]: Path(v.split("=", 1)[1]) for v in ns.variant}
    if ns.figure_only:
        print(f"figure: {curves_figure(ns.scenario, Path(ns.figure), variants)}")
        return 0
    names = ns.agents.split(",") if ns.agents else shipped_agents(ns.scenario)
    args = CompareArgs(scenario=ns.scenario, agents=tuple(names))
    ds = scenario_windows(args)
    train = scenario_windows(args, split="subtrain")
    kwargs = {"scenario": ns.scenario, "train": train, "model": ds.model, "seed": 0}
    runs = agent_runs.run_agents(names, ds, kwargs, (0, 1, 2), progress=lambda n: print(f"  running {n} …"))
    runs += base_filter_runs(runs, ds, ns.scenario)
    runs += detector_yaw_runs(runs, ds)
    extra, controls = trained_runs(ns.run, ds, kwargs)
    runs += extra
    rows = agent_runs.score_runs(runs, ds, ("detected",))["detected"]
    text = (
        f"{ns.scenario} · {ds.n_windows} windows ({args.split or 'subval'}) · detected frames · "
        f"learned agents mean ± std over training seeds\n\n" + tables(rows, controls)
    )
    print(text)
    if ns.out:
        out = Path(ns.out)
        atomic_write_json(
            out / "results.json", {"scenario": ns.scenario, "n_windows": ds.n_windows, "agents": rows}
        )
        atomic_write_text(out / "table.md", text)
    if ns.figure:
        fig = curves_figure(ns.scenario, Path(ns.figure), variants)
        print(f"figure: {fig}")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
