"""The training loop of the learned COB, on the frozen ``forward`` and ``backward`` branches of a run.

The two best EDLKF checkpoints of the run directory are loaded and run once over the training and
the validation windows; their estimates x̂^f, x̂^b stay fixed. The
:class:`~agents.deepkalpose.LearnedCOB` then learns the per-frame weight w of the backward branch::

    x̂_k = x̂^f_k + w_k (x̂^b_k − x̂^f_k)   (yaw along the short arc),   loss = ℓ(x̂, gt)

with ℓ the paper loss, Adam as for the branches, batches of ``min(batch_size, N)`` windows drawn
with replacement from one ``torch.Generator`` seeded by the ``cob`` role (which also draws the
initial weights), validation every ``val_every`` iterations and the best checkpoint by validation
loss kept as ``RUN/cob``. The summary sets it beside the two branches alone and the empirical COB
(the paper's rule), all on the same validation windows. Single-process: under DDP every rank
trains the same COB and rank 0 writes it.
"""

from __future__ import annotations

import math
import time
from typing import Any

import torch
from torch import Tensor

from agents.deepkalpose import CobConfig, DeepKalPoseAgent, LearnedCOB, save_cob
from agents.edlkf import load_edlkf
from kalpose_env.windows import WindowsDataset
from train.supervised.config import COB_ROLE, TrainArgs, role_seed
from train.supervised.data import training_loss
from train.supervised.ddp import distributed
from train.supervised.run_dir import RunDir


def train_cob(args: TrainArgs, train_ds: WindowsDataset, val_ds: WindowsDataset) -> dict[str, Any]:
    """Train the learned COB on the frozen ``forward`` and ``backward`` branches of the run."""
    rank, _ = distributed()
    run = RunDir(args.run_dir())
    fwd, _ = load_edlkf(run.best("forward"))
    bwd, _ = load_edlkf(run.best("backward"))
    pair = DeepKalPoseAgent(fwd, bwd)
    t0 = time.perf_counter()

    def tensors(ds: WindowsDataset) -> tuple[Tensor, ...]:
        f, b = pair.branches(ds.meas, ds.detected)
        arrays = [torch.tensor(a, dtype=torch.float32) for a in (f, b, ds.meas, ds.gt)]
        return (*arrays, torch.tensor(ds.detected))

    tf, tb, tm, tg, td = tensors(train_ds)
    vf, vb, vm, vg, vd = tensors(val_ds)
    cob = LearnedCOB(CobConfig(per=args.cob_per), fwd.norm)
    gen = torch.Generator().manual_seed(role_seed(args.seed, COB_ROLE))
    cob.reset_parameters(gen)
    opt = torch.optim.Adam(cob.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    best, best_it, rows = math.inf, 0, []
    n = len(tf)
    bs = min(args.batch_size, n)
    for it in range(args.cob_iterations):
        idx = torch.randint(0, n, (bs,), generator=gen)
        comb, _ = cob(tf[idx], tb[idx], tm[idx], td[idx])
        loss = training_loss(comb, tg[idx], td[idx], args.loss_frames)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(cob.parameters(), args.clip)
        opt.step()
        done = it + 1
        if done % args.val_every == 0 or done == args.cob_iterations:
            with torch.no_grad():
                val = float(training_loss(cob(vf, vb, vm, vd)[0], vg, vd, args.loss_frames))
            if val < best:
                best, best_it = val, done
                if rank == 0:
                    save_cob(
                        run.best(COB_ROLE),
                        cob,
                        role=COB_ROLE,
                        scenario=args.scenario,
                        iteration=done,
                        val_loss=val,
                        training={
                            "batch_size": bs,
                            "window": args.window,
                            "seed": args.seed,
                            **({} if args.loss_frames == "all" else {"loss_frames": args.loss_frames}),
                        },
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
        run.write_log(COB_ROLE, rows)
    with torch.no_grad():
        emp = DeepKalPoseAgent(fwd, bwd).estimate_arrays(val_ds.meas, val_ds.detected)
        vt = torch.tensor(val_ds.gt)
        val_emp = float(training_loss(torch.as_tensor(emp), vt, vd, args.loss_frames))
        val_f = float(training_loss(vf, vg, vd, args.loss_frames))
        val_b = float(training_loss(vb, vg, vd, args.loss_frames))
    return {
        "role": COB_ROLE,
        "best_val": best,
        "best_iteration": best_it,
        "val_forward": val_f,
        "val_backward": val_b,
        "val_empirical_cob": val_emp,
        "seconds": time.perf_counter() - t0,
    }
