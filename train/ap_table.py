"""Table 1 of ``kalpose compare --out``: KITTI 3D detection AP of the raw and the smoothed detections.

The paper's Table 1 asks what smoothing does to the metric a detector user reports. For a ``kitti``
scenario, with the evaluated sequences (``--sequences``, else the split's):

1. **raw detections** — ``kitti-mono``: the simulated mono detector's result files
   (:func:`kalpose_env.simulated_detections.write_mono_detections`, the same seed, so their poses
   are the windows' measurements) written to ``OUT/detections/raw/``; ``kitti-file``: the
   ``--detections`` files themselves.
2. **smoothed detections** — every other agent of the comparison, made exactly as for the other
   tables (same keyword arguments, so tuned filters use the same noise fits and learned agents every
   shipped training seed), smooths the raw files as ``kalpose smooth`` does (:mod:`train.smooth`:
   linked without ground truth, whole tracks or most-central windows) into
   ``OUT/detections/AGENT/`` (``…/AGENT/seedK/`` per training seed). The association gates
   (:data:`~kalpose_env.linking.LINK_PRESETS`): ``mono`` for the simulated mono detector; for result
   files, ``lidar`` when the training windows' median relative depth error is below
   :data:`LIDAR_DEPTH_ERROR` (LiDAR-grade: PointRCNN's is 0.2–0.4 %, a monocular detector's ≈ 3 %),
   else ``mono``. World-frame agents (``compare --frame world``) read the KITTI root's ``ego_poses/``.
3. **AP** — :func:`kalpose_env.kitti_ap.evaluate_kitti_ap` against ``label_02`` of the evaluated
   sequences (every frame an image): AP_3D and AP_BEV at IoU 0.7 and 0.5, easy / moderate / hard,
   R40 (R11 too in ``results.json``). Learned agents: mean ± std over training seeds.

``--windows N`` subsamples the windows of the other tables only; AP always uses every frame. The
result is ``results.json["ap"]`` and a section of ``results.md`` (:func:`format_ap_section`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np

from agents import make_agent
from agents.frame import WorldFrameAgent
from kalpose_env.detection_files import sequence_files
from kalpose_env.geometry import Z
from kalpose_env.kitti_ap import DIFFICULTIES, PROTOCOLS, evaluate_kitti_ap
from kalpose_env.linking import LINK_PRESETS
from kalpose_env.paths import kitti_root
from kalpose_env.scenarios import (
    SCENARIOS,
    TEST_SPLIT,
    locked_test_build,
    scenario_detections,
    scenario_sequences,
)
from kalpose_env.simulated_detections import write_mono_detections
from train.seeds import pick_train_seeds
from train.smooth import smooth_directory
from train.track_estimates import SmoothSettings

logger = logging.getLogger(__name__)

#: The keys Table 1 shows (``results.json`` holds all six of the evaluator's).
TABLE_KEYS: Final[tuple[str, ...]] = ("3d@0.7", "bev@0.7", "3d@0.5", "bev@0.5")
_TITLES: Final[dict[str, str]] = {"3d": "AP_3D", "bev": "AP_BEV", "2d": "AP_2D"}
#: Median |dz| / z (training windows, detected frames) below which result files get the LiDAR gates.
LIDAR_DEPTH_ERROR: Final[float] = 0.015


def link_preset(detector: str, train: Any) -> str:
    """The association gates for Table 1 (module docstring): ``mono`` or ``lidar``."""
    if detector != "file" or train is None:
        return "mono"
    det = np.asarray(train.detected, dtype=bool)
    if not det.any():
        return "mono"
    gz = np.abs(np.asarray(train.gt)[..., Z][det])
    rel = np.abs(np.asarray(train.meas)[..., Z][det] - np.asarray(train.gt)[..., Z][det]) / np.maximum(
        gz, 1e-6
    )
    return "lidar" if float(np.median(rel)) < LIDAR_DEPTH_ERROR else "mono"


def applies(scenario: str) -> bool:
    """Table 1 exists for scenarios of the KITTI source (labels to score against)."""
    return scenario in SCENARIOS and SCENARIOS[scenario].source == "kitti"


def _raw_detections(args: Any, out_dir: Path, sequences: list[int]) -> tuple[Path, str, list[int]]:
    sc = SCENARIOS[args.scenario]
    if sc.detector == "mono":
        d = out_dir / "detections" / "raw"
        seed, what = args.seed, f"seed {args.seed}"
        if args.split == TEST_SPLIT:  # the locked test's own noise draw, not the subval draw tuned on
            seed = locked_test_build(args.scenario, args.seed)[2]
            what = f"the locked test draw, detector seed {seed}"
        write_mono_detections(d, kitti_root(args.kitti_root), sequences, seed=seed)
        return d, f"simulated mono detector ({what}, `kalpose detect`)", sequences
    det_dir = scenario_detections(args.scenario, args.detections)
    if sc.detector != "file" or det_dir is None:
        raise ValueError(f"Table 1 needs KITTI result files for scenario {args.scenario!r}")
    d = Path(det_dir)
    have = sequence_files(d)
    missing = [s for s in sequences if s not in have]
    if len(missing) == len(sequences):
        raise FileNotFoundError(
            f"Table 1: no result file in {d} for the evaluated sequences "
            f"{', '.join(f'{s:04d}' for s in sequences)} (pass --sequences of files it has)"
        )
    if missing:
        logger.warning("Table 1: %s has no file for sequences %s; AP leaves them out", d, missing)
    return d, f"result files of {d}", [s for s in sequences if s in have]


def _mean_std(results: Sequence[Mapping[str, Mapping[str, list[float]]]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for proto in PROTOCOLS:
        keys = results[0][proto]
        out[proto] = {k: np.mean([r[proto][k] for r in results], axis=0).tolist() for k in keys}
        out[proto + "_std"] = {
            k: (
                np.std([r[proto][k] for r in results], axis=0, ddof=1) if len(results) > 1 else np.zeros(3)
            ).tolist()
            for k in keys
        }
    return out


def ap_results(
    args: Any,
    make_kwargs: Mapping[str, Any],
    out_dir: str | Path,
    train_seeds: Sequence[int] = (0, 1, 2),
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Table 1 (module docstring) for ``args`` (a :class:`train.evaluate.CompareArgs`); agents made
    with ``make_kwargs`` as :func:`train.agent_runs.run_agents` makes them."""
    out = Path(out_dir)
    sc = SCENARIOS[args.scenario]
    sequences = (
        list(args.sequences) if args.sequences else (scenario_sequences(args.scenario, args.split) or [])
    )
    raw_dir, what, sequences = _raw_detections(args, out, sequences)
    root = kitti_root(args.kitti_root)
    preset = link_preset(sc.detector, make_kwargs.get("train"))
    settings = SmoothSettings(window=args.window, link=LINK_PRESETS[preset])
    agents: dict[str, Any] = {}
    n_images, n_gt = 0, [0, 0, 0]
    for name in args.agents:
        if progress:
            progress(f"AP of {name}")
        t0 = time.perf_counter()
        if name == "raw":
            res = evaluate_kitti_ap(root, raw_dir, sequences)
            n_images, n_gt = res.n_images, list(res.n_gt)
            entry = {**res.to_dict(), "n_seeds": 1, "train_seeds": [], "dir": str(raw_dir)}
        else:
            agent = make_agent(name, **make_kwargs)
            if not agent.smooths_files:  # rts-oracle, the true-model filters: need hidden truth
                logger.info("Table 1: %s cannot smooth detection files; left out", name)
                continue
            available = list(agent.train_seeds)
            seeds = pick_train_seeds(name, train_seeds, available) if available else []
            per_seed, dirs, smoothed = [], [], []
            runs: list[int | None] = list(seeds) if seeds else [None]
            for s in runs:
                a = (
                    agent
                    if s is None or s == agent.train_seed
                    else make_agent(name, **make_kwargs, train_seed=s)
                )
                d = out / "detections" / name / (f"seed{s}" if s is not None and len(seeds) > 1 else "")
                ego = root / "ego_poses" if isinstance(a, WorldFrameAgent) else None
                stats = smooth_directory(a, raw_dir, d, sequences, settings, ego_poses=ego, overwrite=True)
                per_seed.append(evaluate_kitti_ap(root, d, sequences).to_dict())
                dirs.append(str(d))
                smoothed.append(stats.smoothed / max(stats.detections, 1))
            entry = {
                **_mean_std(per_seed),
                "n_seeds": len(per_seed),
                "train_seeds": seeds,
                "dir": dirs if len(dirs) > 1 else dirs[0],
                "smoothed_fraction": float(np.mean(smoothed)),
            }
        entry["seconds"] = time.perf_counter() - t0
        agents[name] = entry
    if agents and "raw" not in agents:  # the labels' counts (whatever the detections): from the raw files
        gt = evaluate_kitti_ap(root, raw_dir, sequences)
        n_images, n_gt = gt.n_images, list(gt.n_gt)
    return {
        "detections": what,
        "link": preset,
        "sequences": sequences,
        "n_images": n_images,
        "n_gt": n_gt,
        "agents": agents,
    }


def _cell(entry: Mapping[str, Any], key: str, d: int, best: bool) -> str:
    v = entry["R40"][key][d]
    s = f"{v:.2f}"
    if entry.get("n_seeds", 1) > 1:
        s += f" ± {entry['R40_std'][key][d]:.2f}"
    return f"**{s}**" if best else s


def _title(key: str) -> str:
    metric, thr = key.split("@")
    return f"{_TITLES[metric]}@{thr}"


def format_ap_section(ap: Mapping[str, Any]) -> str:
    """The results.md section of Table 1: moderate AP with the change from raw, then every
    difficulty. Best per column **bold**."""
    rows: Mapping[str, Any] = ap["agents"]
    mod = DIFFICULTIES.index("moderate")
    names = list(rows)

    def best(key: str, d: int) -> set[str]:
        top = max(rows[n]["R40"][key][d] for n in names)
        return {n for n in names if rows[n]["R40"][key][d] == top}

    raw = rows.get("raw")
    head = ["agent", *[f"{_title(k)} mod." for k in TABLE_KEYS], "Δ AP_3D@0.7 mod. vs raw", "smoothed"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
    bests = {k: best(k, mod) for k in TABLE_KEYS}
    for n in names:
        r = rows[n]
        cells = [_cell(r, k, mod, n in bests[k]) for k in TABLE_KEYS]
        delta = r["R40"]["3d@0.7"][mod] - raw["R40"]["3d@0.7"][mod] if raw else float("nan")
        cells.append(f"{delta:+.2f}" if raw else "–")
        frac = r.get("smoothed_fraction")
        cells.append("–" if frac is None else f"{100 * frac:.0f} %")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    head2 = ["agent", *[f"{_title(k)} {d[0].upper()}" for k in TABLE_KEYS for d in DIFFICULTIES]]
    full = ["| " + " | ".join(head2) + " |", "|---|" + "---:|" * (len(head2) - 1)]
    for n in names:
        cells = [_cell(rows[n], k, d, n in best(k, d)) for k in TABLE_KEYS for d in range(len(DIFFICULTIES))]
        full.append(f"| {n} | " + " | ".join(cells) + " |")
    seqs = " ".join(f"{s:04d}" for s in ap["sequences"])
    n_gt = ap["n_gt"]
    intro = (
        f"Detections: {ap['detections']}; sequences {seqs} ({ap['n_images']} images; valid cars easy "
        f"{n_gt[0]} / moderate {n_gt[1]} / hard {n_gt[2]}). Smoothed as `kalpose smooth` does (tracks "
        f"linked without ground truth, {ap.get('link', 'mono')} association gates; whole tracks for "
        "Kalman/RTS and robust agents, most-central windows of T for the others); 'smoothed' = share of the "
        "detections whose pose an agent changed. "
        "Official KITTI rules, R40, class Car.\n\n"
    )
    return intro + "\n".join(lines) + "\n\nEvery difficulty:\n\n" + "\n".join(full) + "\n"
