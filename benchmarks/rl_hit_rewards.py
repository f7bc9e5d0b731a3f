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
miss rate on fixed subtrain windows, and the base filter's) and the fine-tuned branches'
``*_ROLE-rl-REWARD.log.csv`` (held-out miss rate; step 0 is the supervised start).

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
from train import report  # noqa: E402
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


def base_filter_runs(runs: list[report.AgentRun], ds: Any, scenario: str) -> list[report.AgentRun]:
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
        out.append(report.AgentRun(f"{run.name}@0", ests, list(run.seeds), 0.0))
    return out


def _fmt(m: dict[str, Any], key: str) -> str:
    v = float(m[key])
    if m.get("n_seeds", 1) > 1:
        return f"{v:.2f} ± {float(m[key + '_std']):.2f}"
    return f"{v:.2f}"


def tables(rows: dict[str, Any]) -> str:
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
    lines = ["\n".join(out), ""]
    pair_head = ["RL agent", "start", "Δ3D-IoU>0.7 per seed (pts)", "mean ± std", "Δacc mean", "ΔARED mean"]
    pairs = ["| " + " | ".join(pair_head) + " |", "|---|---|---:|---:|---:|---:|"]
    for name, r in rows.items():
        start = f"{name}@0" if f"{name}@0" in rows else report.start_of(name)
        if start is None or start not in rows:
            continue
        ref = rows[start]

        def deltas(key: str, r: dict[str, Any] = r, ref: dict[str, Any] = ref) -> np.ndarray:
            mine = np.asarray(r.get("per_seed", {}).get(key, [r[key]]), dtype=float)
            theirs = np.asarray(ref.get("per_seed", {}).get(key, [ref[key]]), dtype=float)
            if len(theirs) == 1:
                theirs = np.repeat(theirs, len(mine))
            n = min(len(mine), len(theirs))
            return np.asarray(mine[:n] - theirs[:n])

        d = deltas("iou3d_hit_pct")
        spread = f" ± {d.std(ddof=1):.2f}" if len(d) > 1 else ""
        pairs.append(
            f"| {name} | {start} | {', '.join(f'{v:+.2f}' for v in d)} | {d.mean():+.2f}{spread} | "
            f"{deltas('acc_hit_pct').mean():+.2f} | {deltas('ared_pct').mean():+.3f} |"
        )
    lines += ["\n".join(pairs), ""]
    return "\n".join(lines)


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def curves_figure(scenario: str, path: Path, variants: dict[str, Path] | None = None) -> Path | None:
    """Held-out / eval hit rate against env steps, minus the start's, one line per seed and reward;
    ``variants``: label → a ``kalpose finetune-rl --out`` curve (``ROLE-rl-REWARD.log.csv``) of a run
    that was not shipped, drawn dashed in the fine-tuning panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from agents.deepkalpose import seed_dir
    from agents.rl_tuned.agent import seed_model_dir
    from agents.rl_tuned.policies import model_stem

    fig, axes = plt.subplots(1, 2, figsize=(12.0, 4.2))
    colors = {"iou3d": "tab:red", "acc": "tab:blue", "paper": "tab:gray"}
    drawn = False
    for reward in REWARDS:
        if reward == "paper":
            continue
        for s in (0, 1, 2):
            stem = model_stem("ppo", scenario, seed_model_dir(s), reward)
            f = stem.with_name(f"{stem.name}-curve.csv")
            if f.is_file():
                pts = [r for r in _rows(f) if r["eval_loss"] not in ("", "nan")]
                xs = [float(r["env_steps"]) for r in pts]
                ys = [100.0 * (float(r["base_eval_loss"]) - float(r["eval_loss"])) for r in pts]
                axes[0].plot(
                    xs, ys, "-", color=colors[reward], alpha=0.8, label=f"rl-ppo-{reward}" if s == 0 else None
                )
                drawn = True
            g = seed_dir(s) / f"{scenario}_forward-rl-{reward}.log.csv"
            if g.is_file():
                pts = [r for r in _rows(g) if r["val_loss"] not in ("", "nan")]
                base = float(pts[0]["val_loss"])
                xs = [float(r["iteration"]) for r in pts]
                ys = [100.0 * (base - float(r["val_loss"])) for r in pts]
                label = f"edlkf-forward-rl-{reward}" if s == 0 else None
                axes[1].plot(xs, ys, "-o", ms=3, color=colors[reward], alpha=0.8, label=label)
                drawn = True
    for (label, f), c in zip(
        (variants or {}).items(), ("tab:green", "tab:purple", "tab:orange"), strict=False
    ):
        pts = [r for r in _rows(f) if r["val_loss"] not in ("", "nan")]
        base = float(pts[0]["val_loss"])
        xs = [float(r["env_steps"]) for r in pts]
        axes[1].plot(
            xs, [100.0 * (base - float(r["val_loss"])) for r in pts], "--s", ms=3, color=c, label=label
        )
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    for ax, title, ylab in (
        (
            axes[0],
            "RL noise tuner, SB3 PPO (one line per seed)",
            "hit rate − base filter's (action 0), points (subtrain eval)",
        ),
        (
            axes[1],
            "EDLKF forward RL fine-tuning (per seed)",
            "hit rate − supervised start's, points (held-out)",
        ),
    ):
        ax.axhline(0.0, color="k", lw=0.8)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(ylab)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=8)
    fig.suptitle(f"{scenario}: learning curves on the hit-or-miss reward the agent is trained on")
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
    runs = report.run_agents(names, ds, kwargs, (0, 1, 2), progress=lambda n: print(f"  running {n} …"))
    runs += base_filter_runs(runs, ds, ns.scenario)
    rows = report.score_runs(runs, ds, ("detected",))["detected"]
    text = (
        f"{ns.scenario} · {ds.n_windows} windows ({args.split or 'subval'}) · detected frames · "
        f"learned agents mean ± std over training seeds\n\n" + tables(rows)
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
