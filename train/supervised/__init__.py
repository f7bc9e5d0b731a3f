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
* SIGTERM or ^C stops a run between two optimiser steps, after saving every role's resumable
  state; ``--jobs`` workers stop with it (and on their own if the parent dies), so the run
  directory is always complete and ``--resume`` continues it (:mod:`~train.supervised.stop`).
* DDP: ``torchrun --nproc_per_node=2 -m train.supervised --scenario ...`` (gloo on CPU) splits
  each batch of 128 over the ranks with a ``DistributedSampler``; gradients are averaged, so every
  rank holds the same weights; rank 0 logs and saves.

``--recipe improved`` (:data:`~train.supervised.config.RECIPES`) turns on the fixes of issue #11,
each also its own option (``--init first``, ``--gain diagonal``, ``--gain-bound``, ``--lr-schedule
cosine``, ``--warmup``, ``--lr-final``, ``--fresh-data N``, ``--loss mse``, ``--select val-mse``);
the online network it ships is the role ``online-v2`` (agent ``edlkf-online-v2``)::

    kalpose train --scenario linear-gaussian --roles online-v2 --recipe improved --ship

Ship the weights (the documented commands, one per scenario)::

    kalpose train --scenario kitti-mono --roles all --jobs 2 --ship
    kalpose train --scenario synthetic-mono --roles all --jobs 2 --ship

Where each part lives (each module imports only those above it in this list):

* :mod:`~train.supervised.config` — :class:`TrainArgs`, the roles and their EDLKF configs, seeds.
* :mod:`~train.supervised.ddp` — rank and world size of a DDP run, averaging over the ranks.
* :mod:`~train.supervised.data` — training windows, the by-track validation split, batch tensors
  and the batch order.
* :mod:`~train.supervised.run_dir` — what a run directory holds: logs, the resumable state,
  shipping the best checkpoints.
* :mod:`~train.supervised.loop` — one EDLKF role: optimiser, iterations, validation, best checkpoint.
* :mod:`~train.supervised.cob` — the learned COB on the frozen branches.
* :mod:`~train.supervised.stop` — stopping cleanly on SIGTERM / ^C / the parent's death, and the
  ``--jobs`` worker processes that stop with the parent.
* :mod:`~train.supervised.run` — one run: the roles in order, in processes or on DDP ranks, then
  the COB, ``summary.json`` and shipping.

The command line (``kalpose train``, ``kalpose ship-weights``, ``python -m train.supervised``)
is wired in :mod:`train.supervised_cli`; nothing here imports it.
"""

from train.supervised.cob import train_cob
from train.supervised.config import ALL_ROLES, COB_ROLE, DEFAULT_ROLES, ROLE_SPECS, RoleSpec, TrainArgs
from train.supervised.data import Batchable, BatchOrder, split_by_track, training_windows
from train.supervised.ddp import distributed
from train.supervised.loop import mean_loss, train_edlkf
from train.supervised.run import ddp_spawn, run_launched, run_training
from train.supervised.run_dir import LOG_FIELDS, RunDir, load_state, save_state, ship_weights
from train.supervised.stop import StopFlag, TrainingInterrupted

__all__ = [
    "ALL_ROLES",
    "COB_ROLE",
    "DEFAULT_ROLES",
    "LOG_FIELDS",
    "ROLE_SPECS",
    "BatchOrder",
    "Batchable",
    "RoleSpec",
    "RunDir",
    "StopFlag",
    "TrainArgs",
    "TrainingInterrupted",
    "ddp_spawn",
    "distributed",
    "load_state",
    "mean_loss",
    "run_launched",
    "run_training",
    "save_state",
    "ship_weights",
    "split_by_track",
    "train_cob",
    "train_edlkf",
    "training_windows",
]
