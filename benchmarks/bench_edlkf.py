"""EDLKF speed: training time of the paper's recipe and batched inference throughput.

``bench_edlkf()`` returns:

* ``train_seconds_per_iteration`` — one optimiser step of one EDLKF (batch 128, T = 20, default
  network, 1 torch thread), measured over ``iterations`` steps on kitti-mono ``subtrain`` windows;
* ``train_seconds_per_iteration_parallel`` — the same while a second process trains the other
  branch at the same time (what ``kalpose train --jobs 2`` does on the 2-core machine);
* ``train_seconds_paper_recipe`` — both branches, 2 × 4000 iterations, extrapolated from the
  parallel figure (4000 × s/it: the two branches run side by side);
  ``train_seconds_paper_recipe_sequential`` — 8000 × the single-process figure;
* ``edlkf_frames_per_s`` — DeepKalPose inference (forward + backward EDLKF + empirical COB), batched
  over 4096 windows, frames per second (windows × T / s); ``edlkf_frames_per_s_learned_cob`` with
  the learned COB.

Absolute figures depend on the machine and on what else runs on it; the measured wall time of an
actual full run is in the run's ``summary.json`` (``kalpose train``).
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents.deepkalpose import CobConfig, DeepKalPoseAgent, LearnedCOB  # noqa: E402
from agents.edlkf import EDLKF, EDLKFConfig, Normalisation, paper_loss  # noqa: E402
from kalpose_env.windows import build_windows  # noqa: E402

PAPER_ITERATIONS = 4000
BATCH = 128


def _windows(scenario: str = "kitti") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    try:
        ds = build_windows(scenario, "mono", 20, 1, "subtrain", 0)
    except (FileNotFoundError, ValueError):  # no KITTI labels: the linear-gaussian source
        ds = build_windows("linear-gaussian", split="subtrain")
    return np.asarray(ds.meas), np.asarray(ds.detected), np.asarray(ds.gt)


def seconds_per_iteration(iterations: int = 150, warmup: int = 10, seed: int = 0) -> float:
    """Mean wall time of one training step (forward, backward, clip, Adam) at batch 128."""
    torch.set_num_threads(1)
    meas, det, gt = _windows()
    model = EDLKF(EDLKFConfig(), Normalisation.fit(meas, det))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=1e-5)
    m, d, g = (
        torch.tensor(meas, dtype=torch.float32),
        torch.tensor(det),
        torch.tensor(gt, dtype=torch.float32),
    )
    gen = torch.Generator().manual_seed(seed)
    t0 = 0.0
    for it in range(warmup + iterations):
        if it == warmup:
            t0 = time.perf_counter()
        idx = torch.randint(0, len(m), (BATCH,), generator=gen)
        loss = paper_loss(model(m[idx], d[idx]), g[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    return (time.perf_counter() - t0) / iterations


def frames_per_s(n_windows: int = 4096, learned: bool = False) -> float:
    """Batched DeepKalPose inference throughput (both branches + COB), frames per second."""
    torch.set_num_threads(1)
    meas, det, _ = _windows()
    meas, det = meas[:n_windows], det[:n_windows]
    norm = Normalisation.fit(meas, det)
    cob = LearnedCOB(CobConfig(), norm) if learned else None
    agent = DeepKalPoseAgent(EDLKF(EDLKFConfig(), norm), EDLKF(EDLKFConfig(), norm), cob)
    agent.estimate_arrays(meas[:64], det[:64])
    t0 = time.perf_counter()
    agent.estimate_arrays(meas, det)
    return meas.shape[0] * meas.shape[1] / (time.perf_counter() - t0)


def bench_edlkf(iterations: int = 150) -> dict[str, float]:
    """The figures listed in the module docstring."""
    single = seconds_per_iteration(iterations)
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn")) as pool:
        both = list(pool.map(seconds_per_iteration, [iterations, iterations], [10, 10], [0, 1]))
    parallel = max(both)
    return {
        "train_seconds_per_iteration": single,
        "train_seconds_per_iteration_parallel": parallel,
        "train_seconds_paper_recipe": PAPER_ITERATIONS * parallel,
        "train_seconds_paper_recipe_sequential": 2 * PAPER_ITERATIONS * single,
        "edlkf_frames_per_s": frames_per_s(),
        "edlkf_frames_per_s_learned_cob": frames_per_s(learned=True),
        "bench_iterations": float(iterations),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--iterations", type=int, default=150)
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    ns = p.parse_args(argv)
    res = bench_edlkf(ns.iterations)
    for k, v in res.items():
        print(f"{k:>40}: {v:,.3f}")
    if ns.out:
        from kalpose_env.atomic import atomic_write_json

        atomic_write_json(ns.out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
