"""One supervised training run: its roles in order, in parallel processes or on DDP ranks, then the COB.

:func:`run_training` is the whole of ``kalpose train``: it checks the roles, builds the windows
and the by-track split once, trains every EDLKF role (one after another, or ``--jobs N`` roles at
once in spawned processes that rebuild the same windows), then the learned COB, and writes
``summary.json`` (and ships the weights with ``--ship``). :func:`run_launched` is the same as a
launched process sees it (joining the torchrun group first), :func:`ddp_spawn` runs it on ``N``
in-process gloo ranks.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from kalpose_env.atomic import atomic_write_json
from train.supervised.cob import train_cob
from train.supervised.config import COB_ROLE, KNOWN_ROLES, TrainArgs
from train.supervised.data import train_val_windows
from train.supervised.ddp import distributed, join_torchrun_group, leave_group
from train.supervised.loop import train_edlkf
from train.supervised.run_dir import RunDir, ship_weights
from train.supervised.stop import StopFlag, TrainingInterrupted, run_in_processes, stop_on_signals


def _role_worker(role: str, args: TrainArgs, position: int, stop: StopFlag) -> dict[str, Any]:
    torch.set_num_threads(max(1, min(2, args.threads)))
    _, train_ds, val_ds = train_val_windows(args)
    return train_edlkf(role, args, train_ds, val_ds, position=position, should_stop=stop)


def run_training(args: TrainArgs, stop: StopFlag | None = None) -> dict[str, Any]:
    """Train ``args.roles`` for ``args.scenario``; returns (and writes) ``summary.json``.

    SIGTERM or ^C (or ``stop`` set by the caller) stops the run between two optimiser steps after
    saving every role's resumable state, and stops the ``--jobs`` workers with it
    (:mod:`train.supervised.stop`); it then raises :class:`TrainingInterrupted`. Under DDP the
    signals keep their default action (a rank stopping alone would hang the others).
    """
    flag = stop if stop is not None else StopFlag()
    if distributed()[1] > 1:
        return _run_training(args, flag)
    with stop_on_signals(flag):
        return _run_training(args, flag)


def _interrupted(flag: StopFlag, out: Path, roles: list[str]) -> TrainingInterrupted:
    signum = flag.signum or signal.SIGTERM
    try:
        name = signal.Signals(signum).name
    except ValueError:
        name = f"signal {signum}"
    return TrainingInterrupted(
        signum,
        f"{name}: training of {', '.join(roles)} stopped between two steps; every worker has stopped "
        f"and the resumable state is saved in {out} (continue with --resume)",
    )


def _run_training(args: TrainArgs, flag: StopFlag) -> dict[str, Any]:
    unknown = [r for r in args.roles if r not in KNOWN_ROLES]
    if unknown:
        raise ValueError(f"unknown role(s) {', '.join(unknown)}; valid: {', '.join(KNOWN_ROLES)}, all")
    rank, world = distributed()
    torch.set_num_threads(max(1, min(2, args.threads)))
    out = args.run_dir()
    out.mkdir(parents=True, exist_ok=True)
    ds, train_ds, val_ds = train_val_windows(args)
    t0 = time.perf_counter()
    nets = [r for r in args.roles if r != COB_ROLE]
    results: dict[str, Any] = {}
    if args.jobs > 1 and world == 1 and len(nets) > 1:
        results.update(run_in_processes(_role_worker, nets, args, args.jobs, flag))
    else:
        for r in nets:
            if flag():
                break
            results[r] = train_edlkf(r, args, train_ds, val_ds, should_stop=flag)
    if flag():
        raise _interrupted(flag, out, nets)
    if args.stop_after is None and COB_ROLE in args.roles:
        results[COB_ROLE] = train_cob(args, train_ds, val_ds)
    summary = {
        "scenario": args.scenario,
        "args": {k: v for k, v in asdict(args).items() if k != "extra"},
        "n_windows_subtrain": ds.n_windows,
        "n_train": train_ds.n_windows,
        "n_val": val_ds.n_windows,
        "validation": (
            f"{args.val_fraction:.0%} of subtrain tracks (seeded), never subval"
            if args.val_sequences is None
            else f"held-out sequences {', '.join(map(str, args.val_sequences))}"
        ),
        "roles": results,
        "seconds": time.perf_counter() - t0,
        "world_size": world,
    }
    if rank == 0:
        atomic_write_json(RunDir(out).summary, summary)
        if args.ship and args.stop_after is None:
            summary["shipped"] = [str(p) for p in ship_weights(out, args.scenario, args.roles)]
    return summary


def run_launched(args: TrainArgs) -> dict[str, Any]:
    """:func:`run_training` in a launched process: under torchrun (``WORLD_SIZE`` > 1) this joins the
    gloo group and trains one role at a time (``jobs=1``); the group is left at the end either way."""
    if join_torchrun_group():
        args = replace(args, jobs=1)
    try:
        return run_training(args)
    finally:
        leave_group()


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
