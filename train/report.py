"""The paper's tables (and figures) for one scenario: ``kalpose compare ... --out DIR``.

Writes ``DIR/results.json`` and ``DIR/results.md`` (and PNG figures) with:

* Table 2 — every agent: ARED, Acc(π/6), Acc(π/18), Mederr; best **bold**, second <u>underlined</u>;
  ARED relative to ``raw`` and to the tuned model-based KF, ΔAcc(π/6) against raw. Learned agents
  (those exposing ``train_seeds``) are mean ± std over their training seeds. One table per protocol.
* Table 3 — by KITTI occlusion level; Table 4 — by depth (0–40 m, 40 m+); Table 5 — the ablation
  (STFEM on/off × forward/backward/both), when its agents are in the list.
* On ``linear-gaussian``: the MSE (dB) of every agent and its gap to the true-model KF and RTS.
* On the mono scenarios, when ``rts-oracle`` (the smoother told the simulated detector's hidden
  states, :mod:`agents.kalman.oracle`) is among the agents: the gap of every agent to it — a
  section per protocol (ARED, Mederr, Acc(π/6) minus the oracle's, ARED × the oracle's, and the
  share of raw's ARED gap to the oracle an agent leaves) and an ``ARED ×rts-oracle`` column in
  Tables 2–5. Without ``rts-oracle`` every table is exactly as before.
* Hit rates — every agent's 3D-IoU>0.7 rate and ``acc`` rate (:mod:`kalpose_env.metrics`: the
  estimated pose with the true box size; yaw < π/18 and translation < 5 %), beside ARED, and the
  change of the hit rate against each RL agent's starting point (:func:`start_of`). A table of its
  own per protocol, after Table 2: the other tables are unchanged.


Running and scoring the agents (:func:`~train.agent_runs.run_agents`, :func:`~train.agent_runs.score_runs`)
are :mod:`train.agent_runs`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from agents import make_agent
from kalpose_env.atomic import atomic_write_json, atomic_write_text
from kalpose_env.metrics import HIT_KEYS
from kalpose_env.windows import WindowsDataset
from train.agent_runs import HEADLINE_KEYS, AgentRun

FloatArray = npt.NDArray[np.float64]
LOWER_IS_BETTER = {
    "ared_pct": True,
    "acc_pi6_pct": False,
    "acc_pi18_pct": False,
    "mederr_deg": True,
    "mse_db": True,
    "iou3d_hit_pct": False,
    "acc_hit_pct": False,
}
COLUMN_TITLES = {
    "ared_pct": "ARED %",
    "acc_pi6_pct": "Acc(π/6) %",
    "acc_pi18_pct": "Acc(π/18) %",
    "mederr_deg": "Mederr °",
    "mse_db": "MSE dB",
    "iou3d_hit_pct": "3D-IoU>0.7 %",
    "acc_hit_pct": "acc %",
}
OCCLUSION_NAMES = {"0": "0 visible", "1": "1 partly", "2": "2 largely", "3": "3 fully/unknown"}
TUNED_KF = "kf-cv-tuned"
#: The smoother that knows the simulated detector's hidden states (:mod:`agents.kalman.oracle`): a
#: reference point of the simulator, not an optimum; agents' gap to it is reported.
ORACLE = "rts-oracle"
#: Agents that read the detection score, information the oracle does not have (the simulated
#: detector's score carries its frame's error, :mod:`kalpose_env.simulated_detections`): marked
#: :data:`SCORE_MARK` in every table, with :data:`SCORE_NOTE` under it.
SCORE_READERS = frozenset({"hybrid-rts-noise"})
SCORE_MARK = "†"
SCORE_NOTE = (
    f"{SCORE_MARK} reads the detection score, which {ORACLE} does not: on the simulated scenarios "
    "that score carries information about each frame's error (kalpose calibrate)."
)
ABLATION = (
    ("edlkf-forward", "forward", "on"),
    ("edlkf-backward", "backward", "on"),
    ("deepkalpose", "both (COB)", "on"),
    ("edlkf-forward-no-stfem", "forward", "off"),
    ("edlkf-backward-no-stfem", "backward", "off"),
    ("deepkalpose-no-stfem", "both (COB)", "off"),
)


def _fmt(m: Mapping[str, Any], key: str) -> str:
    v = m.get(key)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    s = f"{v:.2f}"
    std = m.get(key + "_std")
    if m.get("n_seeds", 1) > 1 and std is not None:
        s += f" ± {std:.2f}"
    return s


def _ranked(rows: Mapping[str, Mapping[str, Any]], key: str) -> dict[str, str]:
    vals = {n: r.get(key) for n, r in rows.items()}
    finite = {n: float(v) for n, v in vals.items() if v is not None and not math.isnan(float(v))}
    order = sorted(finite, key=lambda n: finite[n], reverse=not LOWER_IS_BETTER[key])
    marks = {}
    if order:
        marks[order[0]] = "**"
    if len(order) > 1 and finite[order[1]] != finite[order[0]]:
        marks[order[1]] = "<u>"
    return marks


def _cell(rows: Mapping[str, Mapping[str, Any]], name: str, key: str, marks: Mapping[str, str]) -> str:
    s = _fmt(rows[name], key)
    mark = marks.get(name)
    if mark == "**":
        return f"**{s}**"
    if mark == "<u>":
        return f"<u>{s}</u>"
    return s


def _ratio(r: Mapping[str, Any], ref: Mapping[str, Any], key: str = "ared_pct") -> str:
    """``r[key] / ref[key]`` to 3 decimals ("–" where undefined)."""
    a, b = r.get(key), ref.get(key)
    if a is None or b is None or not math.isfinite(float(a)) or not math.isfinite(float(b)) or float(b) == 0:
        return "–"
    return f"{float(a) / float(b):.3f}"


def agent_label(name: str) -> str:
    """The agent's name as tables show it: :data:`SCORE_MARK` after an agent of :data:`SCORE_READERS`."""
    return name + SCORE_MARK if name in SCORE_READERS else name


def _note(names: Sequence[str] | Mapping[str, Any]) -> str:
    """:data:`SCORE_NOTE` as a paragraph after a table that has a marked agent, else nothing."""
    return f"\n{SCORE_NOTE}\n" if any(n in SCORE_READERS for n in names) else ""


def table_main(rows: Mapping[str, Mapping[str, Any]], keys: Sequence[str] = HEADLINE_KEYS[:4]) -> str:
    """Table 2: every agent with ranks and ratios to raw and to the tuned KF."""
    marks = {k: _ranked(rows, k) for k in keys}
    head = ["agent", *[COLUMN_TITLES[k] for k in keys], "ARED ×raw", f"ARED ×{TUNED_KF}", "ΔAcc(π/6) vs raw"]
    oracle = rows.get(ORACLE)
    if oracle:
        head.append(f"ARED ×{ORACLE}")
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    raw = rows.get("raw")
    kf = rows.get(TUNED_KF)
    for name, r in rows.items():
        cells = [_cell(rows, name, k, marks[k]) for k in keys]
        cells.append(f"{r['ared_pct'] / raw['ared_pct']:.3f}" if raw else "–")
        cells.append(f"{r['ared_pct'] / kf['ared_pct']:.3f}" if kf else "–")
        cells.append(f"{r['acc_pi6_pct'] - raw['acc_pi6_pct']:+.2f}" if raw else "–")
        if oracle:
            cells.append(_ratio(r, oracle))
        lines.append(f"| {agent_label(name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n" + _note(rows)


def table_breakdown(rows: Mapping[str, Mapping[str, Any]], group: str, names: Mapping[str, str]) -> str:
    """Tables 3 and 4: ARED and Acc(π/6) per bin (occlusion level or depth); with ``rts-oracle``
    among the rows, each agent's ARED × the oracle's per bin after them."""
    bins = [b for b in names if any(r[group][b]["n_frames"] for r in rows.values())]
    head = ["agent"]
    for b in bins:
        head += [f"ARED % {names[b]}", f"Acc(π/6) % {names[b]}"]
    oracle = ORACLE in rows
    if oracle:
        head += [f"ARED ×{ORACLE} {names[b]}" for b in bins]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    sub = {b: {n: r[group][b] for n, r in rows.items()} for b in bins}
    for name in rows:
        cells = []
        for b in bins:
            for k in ("ared_pct", "acc_pi6_pct"):
                cells.append(_cell(sub[b], name, k, _ranked(sub[b], k)))
        if oracle:
            cells += [_ratio(sub[b][name], sub[b][ORACLE]) for b in bins]
        lines.append(f"| {agent_label(name)} | " + " | ".join(cells) + " |")
    frames = ", ".join(f"{names[b]}: {next(iter(rows.values()))[group][b]['n_frames']}" for b in bins)
    return "\n".join(lines) + f"\n\nframes per bin: {frames}\n" + _note(rows)


def table_ablation(rows: Mapping[str, Mapping[str, Any]]) -> str | None:
    """Table 5: STFEM on/off × forward/backward/both, from whichever ablation agents were run."""
    present = [(n, d, s) for n, d, s in ABLATION if n in rows]
    if len(present) < 2:
        return None
    keys = HEADLINE_KEYS[:4]
    sub = {n: rows[n] for n, _, _ in present}
    marks = {k: _ranked(sub, k) for k in keys}
    oracle = rows.get(ORACLE)
    extra = f" ARED ×{ORACLE} |" if oracle else ""
    lines = [
        "| branch | STFEM | " + " | ".join(COLUMN_TITLES[k] for k in keys) + " |" + extra,
        "|---|---|" + "---:|" * (len(keys) + (1 if oracle else 0)),
    ]
    for n, d, s in present:
        cells = [_cell(sub, n, k, marks[k]) for k in keys]
        if oracle:
            cells.append(_ratio(rows[n], oracle))
        lines.append(f"| {d} | {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def optimality_section(rows: Mapping[str, Mapping[str, Any]]) -> str | None:
    """On linear-gaussian: MSE (dB) of each agent and the gap to kf-true / rts-true."""
    kf, rts = rows.get("kf-true"), rows.get("rts-true")
    if kf is None and rts is None:
        return None
    lines = ["| agent | MSE dB | gap to kf-true dB | gap to rts-true dB |", "|---|---:|---:|---:|"]
    for name, r in rows.items():
        g1 = f"{r['mse_db'] - kf['mse_db']:+.3f}" if kf else "–"
        g2 = f"{r['mse_db'] - rts['mse_db']:+.3f}" if rts else "–"
        lines.append(f"| {name} | {_fmt(r, 'mse_db')} | {g1} | {g2} |")
    return "\n".join(lines) + "\n"


def oracle_section(rows: Mapping[str, Mapping[str, Any]]) -> str | None:
    """On the mono scenarios: every agent's gap to ``rts-oracle`` (None without it).

    ΔARED, ΔMederr and ΔAcc(π/6) are the agent's value minus the oracle's (percentage points,
    degrees); ``ARED ×oracle`` the ratio; ``raw's gap left`` = (ARED − oracle's) / (raw's ARED −
    oracle's): 100 % for raw, 0 % for an agent as good as the oracle."""
    o = rows.get(ORACLE)
    if o is None:
        return None
    raw = rows.get("raw")
    head = [
        "agent",
        "ARED %",
        "ΔARED pp",
        f"ARED ×{ORACLE}",
        "raw's gap left",
        "Mederr °",
        "ΔMederr °",
        "Acc(π/6) %",
        "ΔAcc(π/6) pp",
    ]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]

    def diff(r: Mapping[str, Any], key: str) -> str:
        a, b = r.get(key), o.get(key)
        if a is None or b is None or not (math.isfinite(float(a)) and math.isfinite(float(b))):
            return "–"
        return f"{float(a) - float(b):+.3f}"

    for name, r in rows.items():
        left = "–"
        if raw is not None and float(raw["ared_pct"]) != float(o["ared_pct"]):
            left = f"{100.0 * (r['ared_pct'] - o['ared_pct']) / (raw['ared_pct'] - o['ared_pct']):.1f} %"
        cells = [
            _fmt(r, "ared_pct"),
            diff(r, "ared_pct"),
            _ratio(r, o),
            left,
            _fmt(r, "mederr_deg"),
            diff(r, "mederr_deg"),
            _fmt(r, "acc_pi6_pct"),
            diff(r, "acc_pi6_pct"),
        ]
        lines.append(f"| {agent_label(name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n" + _note(rows)


def start_of(name: str) -> str | None:
    """The agent an RL-trained agent started from: ``edlkf-forward`` for ``edlkf-forward-rl[-REWARD]``
    (and so for the backward branch and ``deepkalpose``), ``kf-cv-tuned`` (the base filter, action 0)
    for the tuners ``rl-*``; None for any other agent."""
    for suffix in ("-rl-iou3d", "-rl-acc", "-rl"):
        if name.endswith(suffix) and not name.startswith("rl-"):
            return name[: -len(suffix)]
    return TUNED_KF if name.startswith("rl-") else None


def table_hits(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """Hit rates: 3D-IoU>0.7 %, acc %, ARED %, and each RL agent's Δ of both rates against its start."""
    keys = ("iou3d_hit_pct", "acc_hit_pct", "ared_pct")
    marks = {k: _ranked(rows, k) for k in keys}
    head = [
        "agent",
        *[COLUMN_TITLES[k] for k in keys],
        "started from",
        "Δ3D-IoU>0.7 vs start",
        "Δacc vs start",
    ]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name, r in rows.items():
        cells = [_cell(rows, name, k, marks[k]) for k in keys]
        start = start_of(name)
        ref = rows.get(start) if start else None
        cells.append(start or "–")
        for k in HIT_KEYS:
            a, b = r.get(k), None if ref is None else ref.get(k)
            ok = a is not None and b is not None and math.isfinite(float(a)) and math.isfinite(float(b))
            cells.append(f"{float(a) - float(b):+.2f}" if ok else "–")  # type: ignore[arg-type]
        lines.append(f"| {agent_label(name)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n" + _note(rows)


def _interval(cell: Sequence[float] | None, signed: bool = False) -> str:
    """``estimate [low, high]`` to 2 decimals (signed for a difference); "–" where undefined."""
    if cell is None or not all(math.isfinite(float(v)) for v in cell):
        return "–"
    f = "{:+.2f}" if signed else "{:.2f}"
    est, lo, hi = (f.format(float(v)) for v in cell)
    return f"{est} [{lo}, {hi}]"


def table_intervals(boot: Mapping[str, Any], keys: Sequence[str] = ("ared_pct", "acc_pi6_pct")) -> str:
    """Every agent's mean with its track-bootstrap interval (:mod:`train.intervals`), and the paired
    difference to the reference agent with its interval (when the run has a reference).

    ``boot`` is one protocol's :func:`train.intervals.bootstrap_table`. A difference whose interval
    excludes 0 is marked ``*``. The note under the table says what the interval covers."""
    ref = boot.get("reference")
    head = ["agent"]
    for k in keys:
        head.append(f"{COLUMN_TITLES[k]} [{100 * boot['level']:.0f} % CI]")
        if ref:
            head.append(f"Δ{COLUMN_TITLES[k].split(' ')[0]} vs {ref} [CI]")
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    for name, row in boot["agents"].items():
        cells = []
        for k in keys:
            cells.append(_interval(row.get(k)))
            if ref:
                d = row.get("delta_" + k)
                star = "" if name == ref or d is None else ("*" if _excludes_zero(d) else "")
                cells.append("–" if name == ref else _interval(d, signed=True) + star)
        lines.append(f"| {agent_label(name)} | " + " | ".join(cells) + " |")
    draws = boot.get("detector_seeds") or []
    what = (
        f"{len(draws)} detector-noise draws (detector seeds {', '.join(map(str, draws))}) averaged"
        if len(draws) > 1
        else "one detector-noise draw"
    )
    note = (
        f"\nPercentile bootstrap over the split's {boot['n_tracks']} tracks ({boot['n_boot']} resamples, "
        f"seed {boot['seed']}; {what}; learned agents: the mean over their training seeds inside each "
        "resample): the interval is the data's uncertainty, the ± of the tables above is the "
        "training seeds' spread. Δ: paired, the same resampled tracks for both agents; * its "
        "interval excludes 0.\n"
    )
    return "\n".join(lines) + "\n" + note + _note(boot["agents"])


def _excludes_zero(cell: Sequence[float]) -> bool:
    from train.intervals import excludes_zero

    return excludes_zero(cell)


def table_training(rows: Mapping[str, Mapping[str, Any]]) -> str | None:
    """Training cost of the trained agents: seeds, wall time, training frames, RL env steps.

    Training frames: iterations × batch × T for the EDLKF networks, objective evaluations ×
    windows × T for the KF noise fits (each evaluation filters every fitting window)."""
    trained = {n: r["training"] for n, r in rows.items() if "training" in r}
    if not trained:
        return None
    lines = [
        "| agent | seeds | training wall s | training frames | RL env steps |",
        "|---|---:|---:|---:|---:|",
    ]

    def count(v: Any) -> str:
        return "–" if v is None else f"{v:,.0f}"

    for name, t in trained.items():
        wall = "not logged" if t["wall_s"] is None else f"{t['wall_s']:.0f}"
        if t["wall_s"] is not None and t["n_seeds"] > 1 and t["wall_s_std"] is not None:
            wall += f" ± {t['wall_s_std']:.0f}"
        lines.append(f"| {name} | {t['n_seeds']} | {wall} | {count(t['frames'])} | {count(t['env_steps'])} |")
    return "\n".join(lines) + "\n"


def format_report(result: Mapping[str, Any]) -> str:
    """The Markdown of results.md."""
    head = (
        f"# {result['scenario']} · split {result['split']} · {result['n_windows']} windows of "
        f"{result['window']} frames\n\n"
        "Learned agents: mean ± std over training seeds (n_seeds in results.json). "
        "Best **bold**, second <u>underlined</u>.\n"
    )
    parts = [head]
    from kalpose_env.metrics import DEPTH_BINS

    depth_names = {b: b for b in ("0-40m", "40m+")}
    _ = DEPTH_BINS
    for p, rows in result["protocols"].items():
        label = "detected frames (paper protocol)" if p == "detected" else "all frames"
        parts.append(f"\n## Table 2 — all agents, {label}\n\n" + table_main(rows))
        if any(math.isfinite(float(r.get("iou3d_hit_pct", math.nan))) for r in rows.values()):
            parts.append(
                f"\n## Hit rates — 3D IoU > 0.7 and acc, {label}\n\n"
                "3D-IoU>0.7: the estimated pose with the frame's true box size has 3D IoU > 0.7 with "
                "the true box (the AP_3D@0.7 criterion); acc: yaw error < π/18 and relative translation "
                "error < 5 %. Δ: against the agent an RL agent started from (the supervised branch; "
                f"{TUNED_KF} for the RL noise tuners).\n\n" + table_hits(rows)
            )
        opt = optimality_section(rows)
        if opt and p == "detected":
            parts.append("\n## Physical limit — MSE against the true-model KF / RTS\n\n" + opt)
        boot = result.get("intervals", {}).get(p)
        if boot:
            parts.append(f"\n## Uncertainty — track-bootstrap intervals, {label}\n\n" + table_intervals(boot))
        gap = oracle_section(rows)
        if gap:
            parts.append(
                f"\n## Gap to the oracle ({ORACLE}: knows the simulated detector's hidden states), "
                f"{label}\n\n" + gap
            )
        if p == "detected":
            parts.append(
                "\n## Table 3 — by occlusion level, detected frames\n\n"
                + table_breakdown(rows, "by_occlusion", OCCLUSION_NAMES)
            )
            parts.append(
                "\n## Table 4 — by depth, detected frames\n\n"
                + table_breakdown(rows, "by_depth", depth_names)
            )
            abl = table_ablation(rows)
            if abl:
                parts.append("\n## Table 5 — ablation, detected frames\n\n" + abl)
            cost = table_training(rows)
            if cost:
                parts.append(
                    "\n## Training cost\n\nWall time on the machine that trained the shipped files "
                    "(a 2-core CPU, often shared by other jobs, so seed-to-seed spread is mostly load). "
                    "Training frames: iterations × batch × T for the EDLKF networks (summed over the "
                    "networks an agent uses: forward, backward, COB), objective evaluations × windows "
                    "× T for the KF noise fits; RL env steps: environment steps of the RL tuners and of "
                    "RL fine-tuning.\n\n" + cost
                )
    if result.get("ap"):
        from train.ap_table import format_ap_section

        parts.append(
            "\n## Table 1 — KITTI 3D detection AP (Car, R40) of raw and smoothed detections\n\n"
            + format_ap_section(result["ap"])
        )
    if result.get("figures"):
        parts.append(
            "\n## Figures\n\n"
            + "\n".join(f"![{Path(f).stem}]({Path(f).name})" for f in result["figures"])
            + "\n"
        )
    return "".join(parts)


def write_report(result: Mapping[str, Any], out: Path) -> tuple[Path, Path]:
    """Write results.json and results.md atomically into ``out``."""
    j = atomic_write_json(out / "results.json", result)
    m = atomic_write_text(out / "results.md", format_report(result))
    return j, m


def make_figures(
    ds: WindowsDataset,
    runs: Sequence[AgentRun],
    out: Path,
    log_paths: Sequence[Path] = (),
    make_kwargs: Mapping[str, Any] | None = None,
) -> list[str]:
    """The paper's figures from the runs that exist; returns the PNG paths written."""
    from kalpose_env.cob import empirical_cob
    from train import figures

    est = {r.name: r.estimates[0] for r in runs}
    show = [n for n in ("raw", TUNED_KF, "rts-cv-tuned", "deepkalpose") if n in est] or list(est)[:3]
    written = []
    i = figures.pick_hard_window(ds)
    written.append(figures.birdseye_figure(ds, i, {n: est[n] for n in show}, out / "fig_birdseye.png"))
    written.append(
        figures.ared_vs_distance_figure(ds, {n: est[n] for n in show}, out / "fig_ared_vs_depth.png")
    )
    if all(n in est for n in ("edlkf-forward", "edlkf-backward", "deepkalpose")):
        branches = {n: est[n] for n in ("edlkf-forward", "edlkf-backward", "deepkalpose")}
    else:
        base = TUNED_KF if TUNED_KF in est else next(iter(est))
        fwd = est[base]
        bwd = make_agent(base, **(make_kwargs or {})).estimate(ds, "backward") if base != "raw" else fwd
        comb, _ = empirical_cob(fwd, bwd, ds.meas, ds.detected)
        branches = {f"{base} forward": fwd, f"{base} backward": bwd, f"{base} COB": comb}
    written.append(figures.error_per_step_figure(ds, branches, out / "fig_error_per_step.png"))
    curves = figures.training_curves_figure(list(log_paths), out / "fig_training_curves.png")
    if curves is not None:
        written.append(curves)
    return [str(p) for p in written]
