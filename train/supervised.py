"""``kalpose train``: supervised training of the EDLKF branches and the learned COB.

Reads top to bottom: arguments → windows → train/validation split → one EDLKF per role → the
learned COB on the frozen branches → (optionally) ship the weights into ``agents/weights/``.

The paper's recipe is the default: Adam, lr 1e-3, weight decay 1e-5, batch 128, 4000 iterations,
T = 20, loss ``|Δx| + |Δy| + |Δz| + 1 - cos Δθ`` averaged over steps and batch. Training reads
batched tensors straight from the windows dataset (never steps the env).

* Data: the scenario's ``subtrain`` split. Validation: a held-out slice of *subtrain* made of whole
  tracks (15 % of the (sequence, track) pairs, drawn with a seeded numpy Generator). Not ``subval``:
  that is the split ``kalpose compare`` reports, and choosing the best checkpoint on it would leak
  the test set into model selection. Whole tracks, because stride-1 windows of one track overlap in
  19 of 20 frames: a random window split would validate on training frames.
* Roles: ``forward`` (windows as they are), ``backward`` (``ds.reversed()``), ``online`` (forward,
  causal context), ``forward-no-stfem`` / ``backward-no-stfem`` (ablation) and ``cob`` (the learned
  COB, trained after ``forward`` and ``backward`` with both frozen).
* Each role: progress bar, train/validation loss in ``ROLE.log.csv`` (rewritten atomically),
  best checkpoint by validation loss as ``ROLE.safetensors/.json``, the full training state
  (weights, Adam moments, iteration, log) in ``ROLE.state.*`` every ``--save-every`` iterations;
  ``--resume`` continues from it and ends with the same weights as an uninterrupted run (the batch
  order is a pure function of seed and epoch: ``DistributedSampler`` with ``set_epoch``).
* Gradient-norm clipping (1.0). All randomness from explicit ``torch.Generator`` / numpy
  ``Generator`` seeded by ``--seed``.
* ``--jobs 2`` trains two roles at once in two processes (one thread each: the 2-core machine's
  fastest way, since one EDLKF step is many tiny ops that a second thread does not speed up).
* DDP: ``torchrun --nproc_per_node=2 -m train.supervised --scenario ...`` (gloo on CPU) splits
  each batch of 128 over the ranks with a ``DistributedSampler``; gradients are averaged, so every
  rank holds the same weights; rank 0 logs and saves.

Ship the weights (the documented commands, one per scenario)::

    kalpose train --scenario kitti-mono --roles all --jobs 2 --ship
    kalpose train --scenario synthetic-mono --roles all --jobs 2 --ship
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor
from torch.utils.data import DistributedSampler
from tqdm import tqdm

from agents.checkpoint import exists, load_tensors, save_tensors
from agents.deepkalpose import (
    WEIGHTS_DIR,
    CobConfig,
    DeepKalPoseAgent,
    LearnedCOB,
    load_cob,
    save_cob,
)
from agents.edlkf import EDLKF, EDLKFConfig, Normalisation, load_edlkf, paper_loss, save_edlkf
from kalpose_env.atomic import atomic_write_csv, atomic_write_json
from kalpose_env.windows import WindowsDataset, scenario_windows


@dataclass(frozen=True)
class RoleSpec:
    """How a role is trained: the direction of its windows and its EDLKF config overrides."""

    direction: str
    overrides: tuple[tuple[str, Any], ...] = ()


ROLE_SPECS: Final[dict[str, RoleSpec]] = {
    "forward": RoleSpec("forward"),
    "backward": RoleSpec("backward"),
    "online": RoleSpec("forward", (("context", "causal"),)),
    "forward-no-stfem": RoleSpec("forward", (("use_stfem", False),)),
    "backward-no-stfem": RoleSpec("backward", (("use_stfem", False),)),
}
COB_ROLE: Final[str] = "cob"
ALL_ROLES: Final[tuple[str, ...]] = (*ROLE_SPECS, COB_ROLE)
DEFAULT_ROLES: Final[tuple[str, ...]] = ("forward", "backward", COB_ROLE)
LOG_FIELDS: Final[tuple[str, ...]] = ("iteration", "train_loss", "val_loss", "best_val", "seconds")


@dataclass(frozen=True)
class TrainArgs:
    """Arguments of ``kalpose train`` (defaults: the paper's recipe)."""

    scenario: str = "kitti-mono"
    """Scenario whose ``subtrain`` windows are used (synthetic-mono, kitti-mono, linear-gaussian…)."""
    roles: tuple[str, ...] = DEFAULT_ROLES
    """Networks to train, in order; ``cob`` needs ``forward`` and ``backward`` (trained or in out)."""
    iterations: int = 4000
    """Optimiser steps per EDLKF (paper: 4000)."""
    batch_size: int = 128
    """Windows per step over all ranks (paper: 128)."""
    lr: float = 1e-3
    """Adam learning rate (paper)."""
    weight_decay: float = 1e-5
    """Adam weight decay (paper)."""
    clip: float = 1.0
    """Gradient-norm clipping threshold."""
    window: int = 20
    """Frames per window T (paper: 20)."""
    val_fraction: float = 0.15
    """Fraction of subtrain tracks held out for validation."""
    val_every: int = 200
    """Validate (and maybe save the best checkpoint) every this many iterations."""
    save_every: int = 500
    """Write the resumable training state every this many iterations."""
    seed: int = 0
    """Seeds weight init, batch order and the validation split."""
    data_seed: int = 0
    """Seed of the windows dataset (scenes, detector noise)."""
    out: str | None = None
    """Run directory (default ``runs/train/SCENARIO``)."""
    resume: bool = False
    """Continue every role from its ``ROLE.state`` checkpoint if present."""
    stop_after: int | None = None
    """Stop after this iteration (after saving the state): simulates an interruption."""
    jobs: int = 1
    """Roles trained in parallel processes (ignored under torchrun)."""
    threads: int = 1
    """Torch threads per process (≤ 2 on these machines)."""
    edlkf: tuple[tuple[str, Any], ...] = ()
    """EDLKF config overrides for every role (``--set init=first`` …)."""
    cob_iterations: int = 2000
    """Optimiser steps of the learned COB."""
    cob_per: str = "frame"
    """Learned COB granularity: ``frame`` or ``window``."""
    ship: bool = False
    """Copy the best checkpoints to ``agents/weights/SCENARIO_ROLE.*`` at the end."""
    progress: bool = True
    """Show progress bars (rank 0)."""
    max_windows: int | None = None
    """Use only this many training windows (tests, quick looks)."""
    n_tracks: int | None = None
    """linear-gaussian: tracks per split (default of the source: 2000)."""
    dump_rank_weights: bool = False
    """Every rank writes its final weights to ``ROLE.rankR`` (the DDP test)."""
    extra: dict[str, Any] = field(default_factory=dict)

    def run_dir(self) -> Path:
        return Path(self.out) if self.out else Path("runs") / "train" / self.scenario


# ----------------------------------------------------------------------------------- data
def training_windows(args: TrainArgs) -> WindowsDataset:
    """The scenario's ``subtrain`` windows (optionally the first ``max_windows``)."""
    options: dict[str, Any] = {}
    if args.n_tracks is not None:
        options["n_tracks"] = args.n_tracks
    ds = scenario_windows(args.scenario, "subtrain", window=args.window, seed=args.data_seed, **options)
    if args.max_windows is not None and args.max_windows < ds.n_windows:
        ds = ds.subset(np.arange(args.max_windows))
    return ds


def split_by_track(ds: WindowsDataset, fraction: float, seed: int) -> tuple[WindowsDataset, WindowsDataset]:
    """Hold out ``fraction`` of the (sequence, track) pairs: ``(train, val)``, disjoint tracks."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {fraction}")
    keys = ds.sequence.astype(np.int64) * 1_000_003 + ds.track.astype(np.int64)
    uniq = np.unique(keys)
    if len(uniq) < 2:
        raise ValueError("need at least two tracks to hold some out for validation")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 4242]))
    n_val = min(max(1, round(fraction * len(uniq))), len(uniq) - 1)
    val_keys = rng.permutation(uniq)[:n_val]
    is_val = np.isin(keys, val_keys)
    return ds.subset(np.flatnonzero(~is_val)), ds.subset(np.flatnonzero(is_val))


@dataclass(frozen=True)
class Batchable:
    """Training tensors of one direction: meas (N, T, 4) f32, det (N, T) bool, gt (N, T, 4) f32."""

    meas: Tensor
    det: Tensor
    gt: Tensor

    @classmethod
    def of(cls, ds: WindowsDataset, direction: str) -> Batchable:
        d = ds.reversed() if direction == "backward" else ds
        return cls(
            torch.tensor(d.meas, dtype=torch.float32),
            torch.tensor(d.detected),
            torch.tensor(d.gt, dtype=torch.float32),
        )

    def __len__(self) -> int:
        return int(self.meas.shape[0])


@torch.no_grad()
def mean_loss(model: EDLKF, data: Batchable, chunk: int = 2048) -> float:
    """The paper loss of ``model`` over all of ``data``."""
    was = model.training
    model.eval()
    total = 0.0
    for i in range(0, len(data), chunk):
        est = model(data.meas[i : i + chunk], data.det[i : i + chunk])
        total += float(paper_loss(est, data.gt[i : i + chunk])) * len(est)
    model.train(was)
    return total / max(len(data), 1)


# ----------------------------------------------------------------------------------- state
def _role_seed(seed: int, role: str) -> int:
    return int(seed) * 1009 + ALL_ROLES.index(role) + 1


def _write_log(path: Path, rows: list[dict[str, float]]) -> None:
    atomic_write_csv(path, LOG_FIELDS, rows)


def save_state(
    path: Path, model: EDLKF, opt: torch.optim.Optimizer, iteration: int, info: dict[str, Any]
) -> None:
    """The resumable training state: weights, Adam moments and step, iteration and log."""
    tensors: dict[str, Tensor] = {f"model.{k}": v for k, v in model.state_dict().items()}
    params = list(model.parameters())
    for i, p in enumerate(params):
        st = opt.state.get(p, {})
        for key in ("exp_avg", "exp_avg_sq"):
            if key in st:
                tensors[f"opt.{i}.{key}"] = st[key]
        if "step" in st:
            tensors[f"opt.{i}.step"] = torch.as_tensor(st["step"], dtype=torch.float32).reshape(1)
    save_tensors(
        path,
        tensors,
        "train-state",
        {
            "iteration": iteration,
            "config": model.config.to_dict(),
            "normalisation": model.norm.to_dict(),
            **info,
        },
    )


def load_state(path: Path, model: EDLKF, opt: torch.optim.Optimizer) -> dict[str, Any]:
    """Restore what :func:`save_state` wrote into ``model`` and ``opt``; returns the meta."""
    from agents.checkpoint import CheckpointError, load_state_into

    tensors, meta = load_tensors(path, kind="train-state")
    if meta.get("config") != model.config.to_dict():
        raise CheckpointError(f"{path}: saved with another EDLKF config; cannot resume")
    load_state_into(model, {k: v for k, v in tensors.items() if k.startswith("model.")}, str(path), "model.")
    for i, p in enumerate(model.parameters()):
        if f"opt.{i}.step" in tensors:
            opt.state[p] = {
                "step": tensors[f"opt.{i}.step"][0].clone(),
                "exp_avg": tensors[f"opt.{i}.exp_avg"].clone(),
                "exp_avg_sq": tensors[f"opt.{i}.exp_avg_sq"].clone(),
            }
    return meta


def distributed() -> tuple[int, int]:
    """``(rank, world_size)`` of an initialised process group, else ``(0, 1)``."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


# ----------------------------------------------------------------------------------- one EDLKF
def edlkf_config(args: TrainArgs, role: str) -> EDLKFConfig:
    """The config of ``role``: defaults ← ``--set`` overrides ← the role's own switches."""
    kw = dict(args.edlkf)
    kw.update(dict(ROLE_SPECS[role].overrides))
    return EDLKFConfig.from_dict({**EDLKFConfig().to_dict(), **kw})


def train_edlkf(
    role: str,
    args: TrainArgs,
    train_ds: WindowsDataset,
    val_ds: WindowsDataset,
    position: int = 0,
) -> dict[str, Any]:
    """Train one EDLKF role; the best checkpoint (by validation loss) ends in ``RUN/ROLE``."""
    rank, world = distributed()
    if args.batch_size % world:
        raise ValueError(f"batch size {args.batch_size} must be divisible by the world size {world}")
    out = args.run_dir()
    spec = ROLE_SPECS[role]
    tr, va = Batchable.of(train_ds, spec.direction), Batchable.of(val_ds, spec.direction)
    cfg = edlkf_config(args, role)
    model = EDLKF(cfg, Normalisation.fit(train_ds.meas, train_ds.detected))
    model.reset_parameters(torch.Generator().manual_seed(_role_seed(args.seed, role)))
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    state_path, best_path = out / f"{role}.state", out / role
    start, best_val, best_it, rows, running, elapsed = 0, math.inf, 0, [], [], 0.0
    if args.resume and exists(state_path):
        meta = load_state(state_path, model, opt)
        start, best_val, best_it = int(meta["iteration"]), float(meta["best_val"]), int(meta["best_it"])
        rows, running, elapsed = list(meta["rows"]), list(meta["running"]), float(meta["seconds"])
    net: torch.nn.Module = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model)
    per_rank = args.batch_size // world
    sampler: DistributedSampler[int] = DistributedSampler(
        range(len(tr)),  # type: ignore[arg-type]  # any sized index set will do
        num_replicas=world,
        rank=rank,
        shuffle=True,
        seed=_role_seed(args.seed, role),
    )
    steps_per_epoch = max(len(sampler) // per_rank, 1)
    if len(sampler) < per_rank:
        raise ValueError(f"{len(tr)} training windows are fewer than a batch of {args.batch_size}")
    order_epoch, order = -1, torch.empty(0, dtype=torch.int64)
    bar = tqdm(
        total=args.iterations,
        initial=start,
        desc=role,
        position=position,
        disable=not (args.progress and rank == 0),
        dynamic_ncols=True,
        leave=True,
    )
    meta_common = {
        "role": role,
        "scenario": args.scenario,
        "direction": spec.direction,
        "training": {"batch_size": args.batch_size, "window": args.window, "seed": args.seed},
    }
    t0 = time.perf_counter() - elapsed
    for it in range(start, args.iterations):
        epoch, pos = divmod(it, steps_per_epoch)
        if epoch != order_epoch:
            sampler.set_epoch(epoch)
            order, order_epoch = torch.as_tensor(list(sampler), dtype=torch.int64), epoch
        idx = order[pos * per_rank : (pos + 1) * per_rank]
        loss = paper_loss(net(tr.meas[idx], tr.det[idx]), tr.gt[idx])
        if not torch.isfinite(loss):
            raise FloatingPointError(f"{role}: non-finite training loss at iteration {it}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip)
        opt.step()
        running.append(loss.item())
        done = it + 1
        bar.update(1)
        if done % args.val_every == 0 or done == args.iterations:
            train_loss = float(np.mean(running)) if running else math.nan
            if world > 1:
                t = torch.tensor([train_loss])
                dist.all_reduce(t)
                train_loss = float(t) / world
            running = []
            val = mean_loss(model, va)
            if val < best_val:
                best_val, best_it = val, done
                if rank == 0:
                    save_edlkf(best_path, model, **meta_common, iteration=done, val_loss=val)
            rows.append(
                {
                    "iteration": done,
                    "train_loss": train_loss,
                    "val_loss": val,
                    "best_val": best_val,
                    "seconds": time.perf_counter() - t0,
                }
            )
            bar.set_postfix(train=f"{train_loss:.3f}", val=f"{val:.3f}", best=f"{best_val:.3f}")
            if rank == 0:
                _write_log(out / f"{role}.log.csv", rows)
        stop = args.stop_after is not None and done >= args.stop_after
        if rank == 0 and (done % args.save_every == 0 or done == args.iterations or stop):
            save_state(
                state_path,
                model,
                opt,
                done,
                {
                    **meta_common,
                    "best_val": best_val,
                    "best_it": best_it,
                    "rows": rows,
                    "running": running,
                    "seconds": time.perf_counter() - t0,
                },
            )
        if stop:
            break
    bar.close()
    if world > 1:
        dist.barrier()
    if args.dump_rank_weights:
        save_tensors(out / f"{role}.rank{rank}", dict(model.state_dict()), "rank-weights", {"rank": rank})
    last_it = rows[-1]["iteration"] if rows else start
    return {
        "role": role,
        "best_val": best_val,
        "best_iteration": best_it,
        "last_iteration": last_it,
        "seconds": time.perf_counter() - t0,
        "n_train": len(tr),
        "n_val": len(va),
    }


# ----------------------------------------------------------------------------------- learned COB
def train_cob(args: TrainArgs, train_ds: WindowsDataset, val_ds: WindowsDataset) -> dict[str, Any]:
    """Train the learned COB on the frozen ``forward`` and ``backward`` branches of the run."""
    rank, _ = distributed()
    out = args.run_dir()
    fwd, _ = load_edlkf(out / "forward")
    bwd, _ = load_edlkf(out / "backward")
    pair = DeepKalPoseAgent(fwd, bwd)
    t0 = time.perf_counter()

    def tensors(ds: WindowsDataset) -> tuple[Tensor, ...]:
        f, b = pair.branches(ds.meas, ds.detected)
        arrays = [torch.tensor(a, dtype=torch.float32) for a in (f, b, ds.meas, ds.gt)]
        return (*arrays, torch.tensor(ds.detected))

    tf, tb, tm, tg, td = tensors(train_ds)
    vf, vb, vm, vg, vd = tensors(val_ds)
    cob = LearnedCOB(CobConfig(per=args.cob_per), fwd.norm)
    gen = torch.Generator().manual_seed(_role_seed(args.seed, COB_ROLE))
    cob.reset_parameters(gen)
    opt = torch.optim.Adam(cob.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    best, best_it, rows = math.inf, 0, []
    n = len(tf)
    bs = min(args.batch_size, n)
    for it in range(args.cob_iterations):
        idx = torch.randint(0, n, (bs,), generator=gen)
        comb, _ = cob(tf[idx], tb[idx], tm[idx], td[idx])
        loss = paper_loss(comb, tg[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(cob.parameters(), args.clip)
        opt.step()
        done = it + 1
        if done % args.val_every == 0 or done == args.cob_iterations:
            with torch.no_grad():
                val = float(paper_loss(cob(vf, vb, vm, vd)[0], vg))
            if val < best:
                best, best_it = val, done
                if rank == 0:
                    save_cob(
                        out / COB_ROLE,
                        cob,
                        role=COB_ROLE,
                        scenario=args.scenario,
                        iteration=done,
                        val_loss=val,
                        training={"batch_size": bs, "window": args.window, "seed": args.seed},
                    )
            rows.append(
                {
                    "iteration": done,
                    "train_loss": loss.item(),
                    "val_loss": val,
                    "best_val": best,
                    "seconds": time.perf_counter() - t0,
                }
            )
    if rank == 0:
        _write_log(out / f"{COB_ROLE}.log.csv", rows)
    with torch.no_grad():
        emp = DeepKalPoseAgent(fwd, bwd).estimate_arrays(val_ds.meas, val_ds.detected)
        val_emp = float(paper_loss(torch.as_tensor(emp), torch.as_tensor(val_ds.gt)))
        val_f = float(paper_loss(vf, vg))
        val_b = float(paper_loss(vb, vg))
    return {
        "role": COB_ROLE,
        "best_val": best,
        "best_iteration": best_it,
        "val_forward": val_f,
        "val_backward": val_b,
        "val_empirical_cob": val_emp,
        "seconds": time.perf_counter() - t0,
    }


# ----------------------------------------------------------------------------------- orchestration
def _role_worker(role: str, args: TrainArgs, position: int) -> dict[str, Any]:
    torch.set_num_threads(max(1, min(2, args.threads)))
    ds = training_windows(args)
    train_ds, val_ds = split_by_track(ds, args.val_fraction, args.seed)
    return train_edlkf(role, args, train_ds, val_ds, position=position)


def ship_weights(
    run_dir: str | Path, scenario: str, roles: Sequence[str], dest: Path = WEIGHTS_DIR
) -> list[Path]:
    """Copy the best checkpoints of ``run_dir`` to ``dest/SCENARIO_ROLE.*`` (re-verified)."""
    run = Path(run_dir)
    written = []
    for role in roles:
        if role == COB_ROLE:
            cob, meta = load_cob(run / role)
            meta_keep = {k: v for k, v in meta.items() if k in ("iteration", "val_loss", "training")}
            written.append(
                save_cob(dest / f"{scenario}_{role}", cob, role=role, scenario=scenario, **meta_keep)
            )
        else:
            model, meta = load_edlkf(run / role)
            meta_keep = {
                k: v for k, v in meta.items() if k in ("iteration", "val_loss", "direction", "training")
            }
            written.append(
                save_edlkf(dest / f"{scenario}_{role}", model, role=role, scenario=scenario, **meta_keep)
            )
    return written


def run_training(args: TrainArgs) -> dict[str, Any]:
    """Train ``args.roles`` for ``args.scenario``; returns (and writes) ``summary.json``."""
    unknown = [r for r in args.roles if r not in ALL_ROLES]
    if unknown:
        raise ValueError(f"unknown role(s) {', '.join(unknown)}; valid: {', '.join(ALL_ROLES)}, all")
    rank, world = distributed()
    torch.set_num_threads(max(1, min(2, args.threads)))
    out = args.run_dir()
    out.mkdir(parents=True, exist_ok=True)
    ds = training_windows(args)
    train_ds, val_ds = split_by_track(ds, args.val_fraction, args.seed)
    t0 = time.perf_counter()
    nets = [r for r in args.roles if r != COB_ROLE]
    results: dict[str, Any] = {}
    if args.jobs > 1 and world == 1 and len(nets) > 1:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=args.jobs, mp_context=mp.get_context("spawn")) as pool:
            futs = {r: pool.submit(_role_worker, r, args, i % args.jobs) for i, r in enumerate(nets)}
            for r, f in futs.items():
                results[r] = f.result()
    else:
        for r in nets:
            results[r] = train_edlkf(r, args, train_ds, val_ds)
    if args.stop_after is None and COB_ROLE in args.roles:
        results[COB_ROLE] = train_cob(args, train_ds, val_ds)
    summary = {
        "scenario": args.scenario,
        "args": {k: v for k, v in asdict(args).items() if k != "extra"},
        "n_windows_subtrain": ds.n_windows,
        "n_train": train_ds.n_windows,
        "n_val": val_ds.n_windows,
        "validation": f"{args.val_fraction:.0%} of subtrain tracks (seeded), never subval",
        "roles": results,
        "seconds": time.perf_counter() - t0,
        "world_size": world,
    }
    if rank == 0:
        atomic_write_json(out / "summary.json", summary)
        if args.ship and args.stop_after is None:
            summary["shipped"] = [str(p) for p in ship_weights(out, args.scenario, args.roles)]
    return summary


# ----------------------------------------------------------------------------------- DDP smoke
def _ddp_worker(rank: int, world: int, init_file: str, args: TrainArgs) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        run_training(replace(args, dump_rank_weights=True, jobs=1, progress=False))
    finally:
        dist.destroy_process_group()


def ddp_spawn(args: TrainArgs, world: int = 2) -> None:
    """Run :func:`run_training` on ``world`` CPU processes (gloo) via ``torch.multiprocessing``.

    The same as ``torchrun --nproc_per_node=WORLD``; every rank also writes its final weights
    (``ROLE.rankR``) so that a test can check they are identical.
    """
    import torch.multiprocessing as tmp

    out = args.run_dir()
    out.mkdir(parents=True, exist_ok=True)
    init_file = out / f".ddp_init_{os.getpid()}"
    init_file.unlink(missing_ok=True)
    tmp.spawn(_ddp_worker, args=(world, str(init_file.resolve()), args), nprocs=world, join=True)
    init_file.unlink(missing_ok=True)


# ----------------------------------------------------------------------------------- CLI
def _parse_set(items: Sequence[str] | None) -> tuple[tuple[str, Any], ...]:
    out: list[tuple[str, Any]] = []
    for item in items or ():
        if "=" not in item:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            val: Any = json.loads(v)
        except json.JSONDecodeError:
            val = v
        out.append((k.strip(), val))
    return tuple(out)


def _parse_roles(text: str) -> tuple[str, ...]:
    if text.strip() == "all":
        return ALL_ROLES
    return tuple(r.strip() for r in text.split(",") if r.strip())


def args_from_namespace(ns: argparse.Namespace) -> TrainArgs:
    return TrainArgs(
        scenario=ns.scenario,
        roles=_parse_roles(ns.roles),
        iterations=ns.iterations,
        batch_size=ns.batch_size,
        lr=ns.lr,
        weight_decay=ns.weight_decay,
        clip=ns.clip,
        window=ns.window,
        val_fraction=ns.val_fraction,
        val_every=ns.val_every,
        save_every=ns.save_every,
        seed=ns.seed,
        data_seed=ns.data_seed,
        out=ns.out,
        resume=ns.resume,
        jobs=ns.jobs,
        threads=ns.threads,
        edlkf=_parse_set(ns.set),
        cob_iterations=ns.cob_iterations,
        cob_per=ns.cob_per,
        ship=ns.ship,
        progress=not ns.no_progress,
        max_windows=ns.max_windows,
        n_tracks=ns.n_tracks,
    )


def _train_cmd(ns: argparse.Namespace) -> int:
    args = args_from_namespace(ns)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
        args = replace(args, jobs=1)
    try:
        summary = run_training(args)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if distributed()[0] == 0:
        for role, res in summary["roles"].items():
            print(
                f"{role:>18}: best val loss {res['best_val']:.4f} at iteration {res['best_iteration']} "
                f"({res['seconds']:.0f} s)"
            )
        print(f"total {summary['seconds']:.0f} s; run directory {args.run_dir()}")
        for p in summary.get("shipped", []):
            print(f"shipped {p}")
    return 0


def _ship_cmd(ns: argparse.Namespace) -> int:
    for p in ship_weights(ns.run, ns.scenario, _parse_roles(ns.roles)):
        print(f"shipped {p}")
    return 0


def add_cli(subparsers: Any) -> None:
    """Add ``train`` and ``ship-weights`` to the ``kalpose`` command line."""
    d = TrainArgs()
    t = subparsers.add_parser("train", help="train the EDLKF branches and the learned COB (DeepKalPose)")
    t.add_argument("--scenario", default=d.scenario, help="synthetic-mono, kitti-mono, linear-gaussian …")
    t.add_argument(
        "--roles", default=",".join(d.roles), help=f"comma-separated from {', '.join(ALL_ROLES)}, or all"
    )
    t.add_argument("--iterations", type=int, default=d.iterations)
    t.add_argument("--batch-size", type=int, default=d.batch_size)
    t.add_argument("--lr", type=float, default=d.lr)
    t.add_argument("--weight-decay", type=float, default=d.weight_decay)
    t.add_argument("--clip", type=float, default=d.clip)
    t.add_argument("--window", type=int, default=d.window)
    t.add_argument("--val-fraction", type=float, default=d.val_fraction)
    t.add_argument("--val-every", type=int, default=d.val_every)
    t.add_argument("--save-every", type=int, default=d.save_every)
    t.add_argument("--seed", type=int, default=d.seed)
    t.add_argument("--data-seed", type=int, default=d.data_seed)
    t.add_argument("--out", default=None, help="run directory (default runs/train/SCENARIO)")
    t.add_argument("--resume", action="store_true", help="continue from ROLE.state checkpoints")
    t.add_argument("--jobs", type=int, default=d.jobs, help="roles trained in parallel processes")
    t.add_argument("--threads", type=int, default=d.threads, help="torch threads per process (≤ 2)")
    t.add_argument(
        "--set", nargs="*", default=None, help="EDLKF config overrides, e.g. init=first missed=skip"
    )
    t.add_argument("--cob-iterations", type=int, default=d.cob_iterations)
    t.add_argument("--cob-per", default=d.cob_per, help="learned COB weights per frame or window")
    t.add_argument("--ship", action="store_true", help="copy the best weights into agents/weights/")
    t.add_argument("--no-progress", action="store_true")
    t.add_argument("--max-windows", type=int, default=None)
    t.add_argument("--n-tracks", type=int, default=None, help="linear-gaussian tracks per split")
    t.set_defaults(func=_train_cmd)
    s = subparsers.add_parser("ship-weights", help="copy a training run's best weights into agents/weights/")
    s.add_argument("--run", required=True, help="training run directory")
    s.add_argument("--scenario", required=True)
    s.add_argument("--roles", default="all")
    s.set_defaults(func=_ship_cmd)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m train.supervised …`` (what torchrun launches): the ``train`` subcommand's options."""
    p = argparse.ArgumentParser(prog="python -m train.supervised")
    sub = p.add_subparsers(dest="command")
    add_cli(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("train", "ship-weights"):
        argv = ["train", *argv]
    ns = p.parse_args(argv)
    return int(ns.func(ns))


if __name__ == "__main__":
    sys.exit(main())
