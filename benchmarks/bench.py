"""``make bench``: speed figures of KalPose, printed and written to runs/bench/bench.json.

Every ratio is measured side by side in one run, on one thread (``OMP_NUM_THREADS=1`` is set
before numpy loads), in CPU seconds (``time.process_time``); absolute figures depend on the machine,
which the output names (``machine``).

Keys:

* ``kf_rts_per_window_vs_filterpy``, ``kf_rts_per_window_vs_pykalman`` — filter + RTS smoother on
  10,000 windows × 20 frames with a per-window (depth-dependent) R, the exact per-axis path the
  agents run (:mod:`agents.kalman.peraxis`), against a filterpy ``predict`` / ``update`` /
  ``rts_smoother`` loop and pykalman's filter and smoother, per window (R of every frame set from
  the predicted depth, as ours). The baselines run on ``--baseline-windows`` of the same windows
  and are scaled to all of them (a per-window loop is linear in the windows); their smoothed means
  are checked against ours (``kf_rts_max_rel_diff_*``). ``kf_rts_dense_s``: the dense (7, 7) path
  on the same windows, for the record.
* ``kf_shared_vs_filterpy`` — the filter-only, fixed-R case (all windows share one covariance
  recursion per detection pattern, :func:`agents.kalman.filter.kf_filter`), against filterpy's
  ``batch_filter`` (benchmarks/bench_kf.py, the historical ``kf_speedup_vs_filterpy``);
  ``kf_shared_per_axis_vs_filterpy``: the per-axis path the agents run on the same windows.
* ``env_steps_per_s`` — KalPose-v0 stepped with the raw measurement as action (the class itself;
  ``env_steps_per_s_gym_make`` through ``gym.make``), ``env_steps_per_s_kf_cv`` with a kf-cv agent
  choosing each action (``agent.predict`` per step), ``env_steps_per_s_tuning`` for
  KalPoseTuning-v0 stepped with a constant action.
* ``fit_10k_cpu_s`` — CPU seconds of the exact-gradient noise fit
  (:func:`~agents.kalman.fastfit.fit_noise_fast`) on ``--fit-windows`` kitti-mono training windows
  per objective (``ml``, ``paper-kf``, ``paper-rts``;
  each paper fit started from the ML fit, whose time it excludes) and of the robust fit
  (``robust``); ``--no-fit`` skips them.
* ``smooth_detections_per_cpu_s`` — ``kalpose smooth`` (:func:`train.smooth.smooth_directory`)
  over the repository's PointRCNN files replicated to ``--smooth-detections`` detections, per
  agent; ``--no-smooth`` skips it.
* ``kitti_build_s`` — building the windows of all 21 KITTI sequences (``--kitti-build``).

    OMP_NUM_THREADS=1 python benchmarks/bench.py --out runs/bench/bench.json
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import importlib.util
import json
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from kalpose_env.atomic import atomic_write_json  # noqa: E402


def cpu_best(fn: Callable[[], Any], repeats: int) -> float:
    """Smallest CPU time of ``repeats`` calls of ``fn``."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return float(best)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} logical CPUs, Python {platform.python_version()}, numpy {np.__version__}"


# ------------------------------------------------------------------------------------------------
# filter + RTS with a per-window R
# ------------------------------------------------------------------------------------------------


def depth_r_spec(model: Any) -> Any:
    """The linear-gaussian source's true model with a depth-dependent R (per-window covariances),
    no angle handling (the baselines have none)."""
    from agents.kalman import KFSpec

    return KFSpec(
        F=model.F,
        H=model.H,
        Q=model.Q,
        R=model.R,
        r_depth=np.array([0.011, 0.002, 0.053, 0.0]),
        m0=model.m0,
        P0=model.P0,
    )


def _filterpy_rts(spec: Any, z: np.ndarray, det: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Smoothed means (T, d) of one window by filterpy, and the R it used per frame."""
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=spec.state_dim, dim_z=spec.meas_dim)
    kf.F, kf.H, kf.Q = spec.F, spec.H, spec.Q
    kf.x, kf.P = spec.m0.copy(), spec.P0.copy()
    t = len(z)
    mus = np.empty((t, spec.state_dim))
    covs = np.empty((t, spec.state_dim, spec.state_dim))
    rs = []
    sd, rd = np.sqrt(np.diag(spec.R)), spec.r_depth
    for k in range(t):
        if k:
            kf.predict()
        kf.R = np.diag((sd + rd * max(kf.x[2], 0.0)) ** 2)
        rs.append(kf.R)
        kf.update(z[k] if det[k] else None)
        mus[k], covs[k] = kf.x, kf.P
    xs, _, _, _ = kf.rts_smoother(mus, covs)
    return xs, rs


def _pykalman_rts(spec: Any, z: np.ndarray, det: np.ndarray, rs: list[np.ndarray]) -> np.ndarray:
    """Smoothed means (T, d) of one window by pykalman's filter and smoother (per-frame R)."""
    from pykalman.standard import _filter, _smooth

    obs = np.ma.masked_array(z, mask=np.repeat(~det[:, None], z.shape[1], axis=1))
    d, m = spec.state_dim, spec.meas_dim
    pm, pc, _, fm, fc = _filter(
        spec.F, spec.H, spec.Q, np.asarray(rs), np.zeros(d), np.zeros(m), spec.m0, spec.P0, obs
    )
    sm, _, _ = _smooth(spec.F, fm, fc, pm, pc)
    return np.asarray(sm)


def bench_kf_rts_per_window(n_windows: int, baseline_windows: int, repeats: int = 3) -> dict[str, Any]:
    from agents.kalman.estimate import estimate_poses
    from kalpose_env.windows import build_windows

    ds = build_windows("linear-gaussian", split="subval", n_tracks=n_windows)
    meas, det = np.asarray(ds.meas, dtype=np.float64), np.asarray(ds.detected) > 0.5
    rng = np.random.default_rng(0)
    det = det & (rng.random(det.shape) > 0.1)  # 10 % missed frames
    det[:, 0] = True
    spec = depth_r_spec(ds.model)
    n, t = det.shape
    ours = estimate_poses(spec, meas, det, smoother=True)
    t_ours = cpu_best(lambda: estimate_poses(spec, meas, det, smoother=True), repeats)
    t_dense = cpu_best(lambda: estimate_poses(spec, meas, det, smoother=True, engine="dense"), 1)
    nb = min(baseline_windows, n)
    err_fp = err_pk = 0.0
    t_fp = t_pk = 0.0
    for i in range(nb):
        c0 = time.process_time()
        xs, rs = _filterpy_rts(spec, meas[i], det[i])
        c1 = time.process_time()
        sm = _pykalman_rts(spec, meas[i], det[i], rs)
        c2 = time.process_time()
        t_fp += c1 - c0
        t_pk += c2 - c1
        scale = np.max(np.abs(xs[:, :4]))
        err_fp = max(err_fp, float(np.max(np.abs(xs[:, :4] - ours[i])) / scale))
        err_pk = max(err_pk, float(np.max(np.abs(sm[:, :4] - ours[i])) / scale))
    if max(err_fp, err_pk) > 1e-8:
        raise AssertionError(f"the baselines disagree with the per-axis smoother: {err_fp:.3g}, {err_pk:.3g}")
    fp_all, pk_all = t_fp / nb * n, t_pk / nb * n
    return {
        "kf_rts_windows": n,
        "kf_rts_frames": t,
        "kf_rts_per_axis_s": t_ours,
        "kf_rts_dense_s": t_dense,
        "kf_rts_filterpy_s": fp_all,
        "kf_rts_pykalman_s": pk_all,
        "kf_rts_baseline_windows": nb,
        "kf_rts_per_window_vs_filterpy": fp_all / t_ours,
        "kf_rts_per_window_vs_pykalman": pk_all / t_ours,
        "kf_rts_dense_vs_filterpy": fp_all / t_dense,
        "kf_rts_max_rel_diff_filterpy": err_fp,
        "kf_rts_max_rel_diff_pykalman": err_pk,
    }


def bench_kf_shared(n_windows: int, baseline_windows: int) -> dict[str, Any]:
    path = ROOT / "benchmarks" / "bench_kf.py"
    spec = importlib.util.spec_from_file_location("bench_kf", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = dict(mod.bench_kf(n_windows, baseline_windows=baseline_windows))
    out["kf_shared_vs_filterpy"] = out["kf_speedup_vs_filterpy"]
    return out


# ------------------------------------------------------------------------------------------------
# environments
# ------------------------------------------------------------------------------------------------


def _steps_per_s(env: Any, n_steps: int, act: Callable[[Any], Any]) -> float:
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(n_steps):
        obs, _, term, trunc, _ = env.step(act(obs))
        if term or trunc:
            obs, _ = env.reset()
    return n_steps / (time.perf_counter() - t0)


def bench_env(n_steps: int) -> dict[str, Any]:
    import gymnasium as gym

    import agents.rl_tuned  # noqa: F401  (registers KalPoseTuning-v0)
    import kalpose_env
    from agents import make_agent
    from agents.rl_tuned.env import KalPoseTuningEnv
    from kalpose_env.env import KalPoseEnv
    from kalpose_env.windows import build_windows

    ds = build_windows("synthetic", "mono", split="subtrain")
    env = KalPoseEnv(dataset=ds)
    made = gym.make(kalpose_env.ENV_ID, dataset=ds)
    kf = make_agent("kf-cv", scenario="synthetic-mono", frame="camera")
    state: list[Any] = [None]

    def kf_act(obs: Any) -> Any:
        action, state[0] = kf.predict(obs, state[0])
        return action

    tuning = KalPoseTuningEnv(env=KalPoseEnv(dataset=ds))
    zero = np.zeros(tuning.action_space.shape, dtype=np.float32)
    return {
        "env_steps_per_s": _steps_per_s(env, n_steps, lambda o: o["measurement"]),
        "env_steps_per_s_gym_make": _steps_per_s(made, n_steps, lambda o: o["measurement"]),
        "env_steps_per_s_kf_cv": _steps_per_s(KalPoseEnv(dataset=ds), n_steps // 2, kf_act),
        "env_steps_per_s_tuning": _steps_per_s(tuning, n_steps // 2, lambda o: zero),
        "env_steps": n_steps,
    }


# ------------------------------------------------------------------------------------------------
# fits
# ------------------------------------------------------------------------------------------------


def bench_fits(n_windows: int) -> dict[str, Any]:
    from agents.kalman.fastfit import fit_noise_fast
    from agents.kalman.params import default_settings
    from agents.kalman.robust_fit import fit_robust
    from agents.kalman.robust_model import RobustSwitches
    from kalpose_env.windows import scenario_windows

    ds = scenario_windows("kitti-mono", "subtrain")
    if len(ds.meas) > n_windows:
        ds = ds.subset(np.random.default_rng(0).choice(len(ds.meas), n_windows, replace=False))
    settings = default_settings("kitti-mono", "cv", 0)
    out: dict[str, float] = {}
    c0 = time.process_time()
    ml = fit_noise_fast(ds.meas, ds.detected, None, settings, objective="ml")
    out["ml"] = time.process_time() - c0
    for obj in ("paper-kf", "paper-rts"):
        c0 = time.process_time()
        fit_noise_fast(ds.meas, ds.detected, ds.gt, settings, objective=obj, init=ml.noise)
        out[obj] = time.process_time() - c0
    c0 = time.process_time()
    fit_robust(ds.meas, ds.detected, ds.gt, RobustSwitches())
    out["robust"] = time.process_time() - c0
    return {"fit_10k_cpu_s": out, "fit_windows": len(ds.meas)}


# ------------------------------------------------------------------------------------------------
# kalpose smooth
# ------------------------------------------------------------------------------------------------

SMOOTH_AGENTS = ("raw", "rts-cv-tuned", "rts-robust-tuned", "hybrid-rts")


def bench_smooth(min_detections: int, agents: tuple[str, ...] = SMOOTH_AGENTS) -> dict[str, Any]:
    """Replicate the PointRCNN files (renumbered copies) to ≥ ``min_detections`` and time
    ``smooth_directory`` per agent (a first small run builds the agent and any fit first)."""
    from agents import make_agent
    from kalpose_env.paths import data_path
    from train.smooth import smooth_directory

    src = data_path("detections", "pointrcnn")
    ego = data_path("kitti_tracking", "ego_poses")
    files = sorted(src.glob("[0-9][0-9][0-9][0-9].txt"))
    if not files:
        raise FileNotFoundError(f"no PointRCNN files in {src}")
    per_copy = sum(sum(1 for line in f.read_text().splitlines() if line.strip()) for f in files)
    copies = max(1, -(-min_detections // per_copy))
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        big, poses = Path(tmp, "det"), Path(tmp, "ego")
        big.mkdir()
        poses.mkdir()
        for c in range(copies):
            for f in files:
                seq = c * 100 + int(f.stem)
                shutil.copyfile(f, big / f"{seq:04d}.txt")
                pose = ego / f.name
                if pose.is_file():
                    shutil.copyfile(pose, poses / f"{seq:04d}.txt")
        for name in agents:
            agent = make_agent(name, scenario="kitti-pointrcnn")
            smooth_directory(agent, src, Path(tmp, f"warm-{name}"), ego_poses=ego)  # builds fits once
            c0 = time.process_time()
            stats = smooth_directory(agent, big, Path(tmp, f"out-{name}"), ego_poses=poses)
            cpu = time.process_time() - c0
            out[name] = stats.detections / cpu
        out["detections"] = copies * per_copy
    return {"smooth_detections_per_cpu_s": out}


def bench_kitti_build(repeats: int = 3) -> dict[str, float]:
    from kalpose_env.windows import _CACHE, build_windows

    times = []
    for _ in range(repeats):
        _CACHE.clear()
        t0 = time.perf_counter()
        ds = build_windows("kitti", "mono", split="all")
        times.append(time.perf_counter() - t0)
    return {"kitti_build_s": float(np.median(times)), "kitti_windows": float(ds.n_windows)}


#: The sections of ``--only``.
SECTIONS = ("kf", "env", "fit", "smooth")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/bench/bench.json")
    p.add_argument("--steps", type=int, default=20_000, help="env steps per KalPose-v0 measurement")
    p.add_argument("--kf-windows", type=int, default=10_000)
    p.add_argument("--baseline-windows", type=int, default=500, help="windows the baselines run on")
    p.add_argument("--fit-windows", type=int, default=10_000)
    p.add_argument("--smooth-detections", type=int, default=1_000_000)
    p.add_argument("--no-fit", action="store_true")
    p.add_argument("--no-smooth", action="store_true")
    p.add_argument("--kitti-build", action="store_true", help="also time building the KITTI windows")
    p.add_argument(
        "--quick",
        action="store_true",
        help="reduced sizes for a first look (2,000 KF / fit windows, 100 baseline windows, 4,000 env "
        "steps, one copy of the PointRCNN files); the ratios hold, the absolute times are noisier",
    )
    p.add_argument(
        "--only",
        default=",".join(SECTIONS),
        help=f"comma-separated sections to run, of {', '.join(SECTIONS)} (default: all)",
    )
    ns = p.parse_args()
    only = {s.strip() for s in ns.only.split(",") if s.strip()}
    if not only or only - set(SECTIONS):
        p.error(f"--only: unknown section(s) {sorted(only - set(SECTIONS))}; valid: {', '.join(SECTIONS)}")
    if ns.quick:
        ns.kf_windows, ns.baseline_windows, ns.steps = 2_000, 100, 4_000
        ns.fit_windows, ns.smooth_detections = 2_000, 1
    out: dict[str, Any] = {
        "machine": machine(),
        "threads": os.environ.get("OMP_NUM_THREADS"),
        "command": " ".join(["python", "benchmarks/bench.py", *sys.argv[1:]]),
    }
    if "kf" in only:
        out.update(bench_kf_rts_per_window(ns.kf_windows, ns.baseline_windows))
        out.update(bench_kf_shared(ns.kf_windows, ns.baseline_windows))
    if "env" in only:
        out.update(bench_env(ns.steps))
    if not ns.no_fit and "fit" in only:
        out.update(bench_fits(ns.fit_windows))
    if not ns.no_smooth and "smooth" in only:
        try:
            out.update(bench_smooth(ns.smooth_detections))
        except (ImportError, FileNotFoundError, ValueError) as e:  # the data or the CLI is not there
            out["smooth_detections_per_cpu_s"] = {"error": f"{type(e).__name__}: {e}"}
    if ns.kitti_build:
        out.update(bench_kitti_build())
    print(json.dumps(out, indent=2))
    atomic_write_json(ns.out, out)
    print(f"wrote {ns.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
