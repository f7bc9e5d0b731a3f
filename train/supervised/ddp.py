"""The process group of a DDP run: which rank this process is, joining and leaving, averaging a number.

Without an initialised ``torch.distributed`` group every helper here answers as the single process
of a world of one, so the trainers call them unconditionally. On CPU the backend is gloo; a run
is launched by ``torchrun --nproc_per_node=N -m train.supervised …`` (:func:`join_torchrun_group`
reads the ``WORLD_SIZE`` that torchrun exports) or spawned in-process by
:func:`train.supervised.run.ddp_spawn`.
"""

from __future__ import annotations

import os

import torch
import torch.distributed as dist


def distributed() -> tuple[int, int]:
    """``(rank, world_size)`` of an initialised process group, else ``(0, 1)``."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def mean_over_ranks(value: float, world: int) -> float:
    """The mean of ``value`` over the ``world`` ranks (an all-reduce sum divided by ``world``)."""
    t = torch.tensor([value])
    dist.all_reduce(t)
    return float(t) / world


def join_torchrun_group() -> bool:
    """Join the gloo group when torchrun launched this process (``WORLD_SIZE`` > 1); True if joined."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("gloo")
        return True
    return False


def leave_group() -> None:
    """Destroy the process group if there is one (afterwards :func:`distributed` says ``(0, 1)``)."""
    if dist.is_initialized():
        dist.destroy_process_group()
