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

What it learns from (``TrainArgs.cob_data``): ``train`` (the paper) runs the branches over their own
training windows. Those estimates are in-sample: the branches fitted that very detector noise, so
the COB learns to trust them more than new data will warrant. ``fresh`` runs them over
:data:`COB_DRAW`, a fresh draw of the same training tracks
(:func:`~train.supervised.data.fresh_training_windows`: the simulated detector measures them
afresh; linear-gaussian draws new tracks), which no branch was trained on, whatever its
``fresh_data``. The validation windows are the same either way.
"""

from __future__ import annotations

import math
import time
from typing import Any, Final

import torch
from torch import Tensor

from agents.deepkalpose import CobConfig, DeepKalPoseAgent, LearnedCOB, save_cob
from agents.edlkf import load_edlkf
from kalpose_env.scenarios import SCENARIOS
from kalpose_env.windows import WindowsDataset
from train.supervised.config import COB_ROLE, TrainArgs, role_seed
from train.supervised.data import fresh_training_windows, training_loss
from train.supervised.ddp import distributed
from train.supervised.run_dir import RunDir

#: The draw of the training windows the COB learns from under ``cob_data="fresh"``: far beyond the
#: draws ``fresh_data`` gives the branches (one per ``fresh_data`` epochs of a run).
COB_DRAW: Final[int] = 900_001


def cob_windows(args: TrainArgs, train_ds: WindowsDataset) -> WindowsDataset:
    """The windows the COB learns from: ``train_ds`` itself (``cob_data="train"``) or
    :data:`COB_DRAW` of the same training tracks (``"fresh"``).

    Raises:
        ValueError: ``"fresh"`` with a file detector (its detections are fixed: there is no fresh draw).
    """
    if args.cob_data == "train":
        return train_ds
    if args.detections is not None or SCENARIOS[args.scenario].detector == "file":
        raise ValueError(
            f"cob_data='fresh' needs a simulated detector or linear-gaussian; {args.scenario!r} reads "
            "fixed detection files, which have no fresh draw (use cob_data='train')"
        )
    return fresh_training_windows(args, COB_DRAW, train_ds)


def train_cob(args: TrainArgs, train_ds: WindowsDataset, val_ds: WindowsDataset) -> dict[str, Any]:
    """Train the learned COB on the frozen ``forward`` and ``backward`` branches of the run, from
    :func:`cob_windows`."""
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

    tf, tb, tm, tg, td = tensors(cob_windows(args, train_ds))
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
                            **({} if args.cob_data == "train" else {"cob_data": args.cob_data}),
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
        "cob_data": args.cob_data,
        "best_val": best,
        "best_iteration": best_it,
        "val_forward": val_f,
        "val_backward": val_b,
        "val_empirical_cob": val_emp,
        "seconds": time.perf_counter() - t0,
    }
