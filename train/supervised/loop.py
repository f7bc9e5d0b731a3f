"""The training loop of one EDLKF role: optimiser, iterations, validation, model selection, resume.

One role (:data:`~train.supervised.config.ROLE_SPECS`) is trained as::

    θ ← Adam(lr, weight decay),   for it = start … iterations − 1:
        loss = ℓ(EDLKF_θ(meas[B_it], det[B_it]), gt[B_it])      B_it = BatchOrder(it) on this rank
        θ ← θ − Adam step of ∇loss, after clipping ‖∇loss‖ to ``clip``

with ℓ the paper loss :func:`agents.edlkf.paper_loss` (mean over steps and batch of
``|Δx| + |Δy| + |Δz| + 1 − cos Δθ``). Every ``val_every`` iterations (and at the last one) the
mean training loss since the previous validation and the loss on the held-out tracks
(:func:`mean_loss`) join the log; a validation loss below the best so far saves the *best
checkpoint* — the weights a run ships.

The switches of the improved recipe (:data:`~train.supervised.config.RECIPES`; each off in the
paper's): ``loss="mse"`` (ℓ = squared error, yaw wrapped), ``lr_schedule="cosine"`` (the step's
lr is :meth:`TrainArgs.lr_at`: warm-up, then cosine decay), ``fresh_data=N`` (every N epochs the
training windows are a new draw: :func:`~train.supervised.data.fresh_training_windows`) and
``select`` (``val-mse``: the log's ``val_loss`` column and the selection use the held-out MSE;
``last``: the final weights are the checkpoint). Every ``save_every`` iterations the full state is saved, and
``--resume`` restarts from it (:mod:`train.supervised.run_dir`). Under DDP the model is wrapped in
``DistributedDataParallel`` (gradients averaged over ranks), the logged training loss is averaged
over the ranks, and rank 0 alone writes files.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from agents.checkpoint import exists, save_tensors
from agents.edlkf import EDLKF, Normalisation, save_edlkf
from kalpose_env.windows import WindowsDataset
from train.supervised.config import ROLE_SPECS, TrainArgs, edlkf_config, role_seed
from train.supervised.data import Batchable, BatchOrder, fresh_training_windows, recipe_loss
from train.supervised.ddp import distributed, mean_over_ranks
from train.supervised.run_dir import RunDir, load_state, save_state


@torch.no_grad()
def mean_loss(
    model: EDLKF, data: Batchable, chunk: int = 2048, frames: str = "all", loss: str = "paper"
) -> float:
    """The loss ``loss`` (the paper loss, or ``mse``: :func:`~train.supervised.data.recipe_loss`)
    of ``model`` over all of ``data`` (``frames``: every frame, or the detected ones)."""
    was = model.training
    model.eval()
    total, weight = 0.0, 0.0
    for i in range(0, len(data), chunk):
        sl = slice(i, i + chunk)
        est = model(data.meas[sl], data.det[sl])
        w = float(len(est)) if frames == "all" else float(data.det[sl].sum())
        total += float(recipe_loss(loss, est, data.gt[sl], data.det[sl], frames)) * w
        weight += w
    model.train(was)
    return total / max(weight, 1.0)


def recipe_meta(args: TrainArgs) -> dict[str, Any]:
    """What a checkpoint records of the recipe: the fields that differ from the paper's (none for
    the paper recipe, so its checkpoints read as before)."""
    paper = TrainArgs()
    keys = ("recipe", "loss", "lr", "lr_schedule", "warmup", "lr_final", "fresh_data", "select", "iterations")
    out = {k: getattr(args, k) for k in keys if getattr(args, k) != getattr(paper, k)}
    return out if set(out) - {"lr", "iterations"} else {}


def train_edlkf(
    role: str,
    args: TrainArgs,
    train_ds: WindowsDataset,
    val_ds: WindowsDataset,
    position: int = 0,
    should_stop: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """Train one EDLKF role; the best checkpoint (by validation loss) ends in ``RUN/ROLE``.

    ``should_stop`` is asked after every optimiser step; once it answers true the resumable state
    is saved and the role returns early (a SIGTERM: :mod:`train.supervised.stop`)."""
    rank, world = distributed()
    if args.batch_size % world:
        raise ValueError(f"batch size {args.batch_size} must be divisible by the world size {world}")
    run = RunDir(args.run_dir())
    spec = ROLE_SPECS[role]
    tr, va = Batchable.of(train_ds, spec.direction), Batchable.of(val_ds, spec.direction)
    cfg = edlkf_config(args, role)
    model = EDLKF(cfg, Normalisation.fit(train_ds.meas, train_ds.detected))
    model.reset_parameters(torch.Generator().manual_seed(role_seed(args.seed, role)))
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    state_path, best_path = run.state(role), run.best(role)
    start, best_val, best_it, rows, running, elapsed = 0, math.inf, 0, [], [], 0.0
    if args.resume and exists(state_path):
        meta = load_state(state_path, model, opt)
        start, best_val, best_it = int(meta["iteration"]), float(meta["best_val"]), int(meta["best_it"])
        rows, running, elapsed = list(meta["rows"]), list(meta["running"]), float(meta["seconds"])
    net: torch.nn.Module = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(model)
    batches = BatchOrder(len(tr), args.batch_size, rank, world, role_seed(args.seed, role))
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
        "training": {
            "batch_size": args.batch_size,
            "window": args.window,
            "seed": args.seed,
            **({} if args.loss_frames == "all" else {"loss_frames": args.loss_frames}),
            **recipe_meta(args),
        },
    }
    val_loss = "mse" if args.select == "val-mse" else args.loss
    draw, steps = 0, batches.steps_per_epoch
    t0 = time.perf_counter() - elapsed
    for it in range(start, args.iterations):
        if args.fresh_data and (it // steps) // args.fresh_data != draw:
            draw = (it // steps) // args.fresh_data  # a new draw every fresh_data epochs
            tr = Batchable.of(fresh_training_windows(args, draw, train_ds), spec.direction)
        if args.lr_schedule != "constant":
            for group in opt.param_groups:
                group["lr"] = args.lr_at(it)
        idx = batches(it)
        est = net(tr.meas[idx], tr.det[idx])
        loss = recipe_loss(args.loss, est, tr.gt[idx], tr.det[idx], args.loss_frames)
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
                train_loss = mean_over_ranks(train_loss, world)
            running = []
            val = mean_loss(model, va, frames=args.loss_frames, loss=val_loss)
            if val < best_val or args.select == "last":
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
                run.write_log(role, rows)
        stop = args.stop_after is not None and done >= args.stop_after
        stop = stop or (should_stop is not None and should_stop())  # SIGTERM: save the state, stop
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
        save_tensors(run.rank_weights(role, rank), dict(model.state_dict()), "rank-weights", {"rank": rank})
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
