"""``make bench``: speed figures of KalPose, printed and written to runs/bench/bench.json.

Keys:
* ``env_steps_per_s`` — KalPose-v0 (synthetic-mono, the class itself) stepped with the
  measurement as action, one process; ``env_steps_per_s_gym_make`` — the same through
  ``gym.make`` (with Gymnasium's checker and order-enforcing wrappers).
* ``kitti_build_s`` — building the windows of all 21 KITTI sequences (labels + mono detector),
  cache bypassed.
* ``kf_*`` — batched Kalman filter against a per-window filterpy loop (benchmarks/bench_kf.py).
Ratios are measured side by side in one run; absolute figures depend on the machine.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import kalpose_env  # noqa: E402
from kalpose_env.atomic import atomic_write_json  # noqa: E402
from kalpose_env.env import KalPoseEnv  # noqa: E402
from kalpose_env.windows import _CACHE, build_windows  # noqa: E402


def steps_per_s(env: gym.Env[Any, Any], n_steps: int) -> float:
    obs, _ = env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(n_steps):
        obs, _, term, trunc, _ = env.step(obs["measurement"])
        if term or trunc:
            obs, _ = env.reset()
    return n_steps / (time.perf_counter() - t0)


def bench_env(n_steps: int) -> dict[str, float]:
    ds = build_windows("synthetic", "mono", split="subtrain")
    env = KalPoseEnv(dataset=ds)
    made = gym.make(kalpose_env.ENV_ID, dataset=ds)
    return {
        "env_steps_per_s": steps_per_s(env, n_steps),
        "env_steps_per_s_gym_make": steps_per_s(made, n_steps),
        "env_steps": float(n_steps),
    }


def bench_kitti_build(repeats: int = 3) -> dict[str, float]:
    times = []
    for _ in range(repeats):
        _CACHE.clear()
        t0 = time.perf_counter()
        ds = build_windows("kitti", "mono", split="all")
        times.append(time.perf_counter() - t0)
    return {"kitti_build_s": float(np.median(times)), "kitti_windows": float(ds.n_windows)}


def bench_kf_if_available(n_windows: int) -> dict[str, float]:
    path = ROOT / "benchmarks" / "bench_kf.py"
    if not path.is_file():
        return {}
    spec = importlib.util.spec_from_file_location("bench_kf", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return dict(mod.bench_kf(n_windows))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", default="runs/bench/bench.json")
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--kf-windows", type=int, default=10_000)
    ns = p.parse_args()
    out: dict[str, float] = {}
    out.update(bench_env(ns.steps))
    out.update(bench_kitti_build())
    out.update(bench_kf_if_available(ns.kf_windows))
    print(json.dumps(out, indent=2))
    atomic_write_json(ns.out, out)
    print(f"wrote {ns.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
