"""What the supervised trainer reads: training windows, the by-track split, batch tensors, batch order.

* :func:`training_windows` — the scenario's ``subtrain`` windows (the only split training touches),
  or those of the given sequences / detections directory; :func:`train_val_windows` adds the
  validation windows (held-out sequences, or held-out tracks).
* :func:`split_by_track` — hold out whole (sequence, track) pairs for validation: stride-1 windows
  of one track overlap in T − 1 frames, so a split by window would validate on training frames.
* :func:`fresh_training_windows` — a fresh draw of the training windows (``--fresh-data``).
* :func:`training_loss` / :func:`mse_loss` — the paper loss and the squared-error loss.
* :class:`Batchable` — the tensors of one direction (``backward`` = the windows reversed in time).
* :class:`BatchOrder` — which windows step ``it`` of a rank reads. The order is a pure function of
  the seed and the epoch (``DistributedSampler`` with ``set_epoch``), which is what lets a resumed
  run end with the same weights as an uninterrupted one, and what splits a batch over DDP ranks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DistributedSampler

from agents.edlkf import paper_loss, pose_diff
from kalpose_env.scenarios import scenario_sequences
from kalpose_env.windows import WindowsDataset, scenario_windows
from train.supervised.config import TrainArgs


def _options(args: TrainArgs, sequences: Sequence[int] | None) -> dict[str, Any]:
    options: dict[str, Any] = {}
    if args.n_tracks is not None:
        options["n_tracks"] = args.n_tracks
    if args.detections is not None:
        options["detections"] = args.detections
    if args.kitti_root is not None:
        options["kitti_root"] = args.kitti_root
    if sequences is not None:
        options["sequences"] = list(sequences)
    return options


def draw_seed(data_seed: int, draw: int) -> int:
    """The seed of fresh draw ``draw`` ≥ 1 of the training windows (``--fresh-data``): distinct
    from ``data_seed`` and from every other draw of it."""
    return (int(data_seed) + 1) * 1_000_003 + int(draw)


def training_windows(args: TrainArgs, draw: int = 0) -> WindowsDataset:
    """The scenario's ``subtrain`` windows (``args.sequences`` when given, without the
    ``args.val_sequences``; optionally the first ``max_windows``), from ``args.detections`` for a
    file-detector scenario.

    ``draw`` > 0 is a fresh draw (:func:`draw_seed`): new tracks for the linear-gaussian source
    (a new windows seed), the same tracks measured afresh (``detector_seed``) for the others.

    Raises:
        FileNotFoundError: a detections directory without the file of a training sequence.
        ValueError: training sequences whose detections match no labelled car, or none left once
            the validation sequences are taken out.
    """
    seqs: list[int] | None = list(args.sequences) if args.sequences is not None else None
    if args.val_sequences is not None:
        every = seqs if seqs is not None else scenario_sequences(args.scenario, "subtrain")
        if every is None:
            raise ValueError(f"scenario {args.scenario!r} has no sequences: drop val_sequences")
        seqs = [s for s in every if s not in set(args.val_sequences)]
        if not seqs:
            raise ValueError(f"no training sequence left: every one of {every} is a validation sequence")
    options = _options(args, seqs)
    seed = args.data_seed
    if draw > 0:
        if args.scenario == "linear-gaussian":
            seed = draw_seed(args.data_seed, draw)
        else:
            options["detector_seed"] = draw_seed(args.data_seed, draw)
    ds = scenario_windows(args.scenario, "subtrain", window=args.window, seed=seed, **options)
    if args.max_windows is not None and args.max_windows < ds.n_windows:
        ds = ds.subset(np.arange(args.max_windows))
    return ds


def train_val_windows(args: TrainArgs) -> tuple[WindowsDataset, WindowsDataset, WindowsDataset]:
    """``(all training windows, train, validation)``: validation on the windows of
    ``args.val_sequences`` (held out of training) when given, else on ``val_fraction`` of the
    training tracks (:func:`split_by_track`)."""
    ds = training_windows(args)
    if args.val_sequences is None:
        return ds, *split_by_track(ds, args.val_fraction, args.seed)
    val = scenario_windows(
        args.scenario,
        "subtrain",
        window=args.window,
        seed=args.data_seed,
        **_options(args, list(args.val_sequences)),
    )
    return ds, ds, val


def split_by_track(ds: WindowsDataset, fraction: float, seed: int) -> tuple[WindowsDataset, WindowsDataset]:
    """Hold out ``fraction`` of the (sequence, track) pairs: ``(train, val)``, disjoint tracks."""
    if not 0.0 < fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {fraction}")
    keys = _track_keys(ds)
    uniq = np.unique(keys)
    if len(uniq) < 2:
        raise ValueError("need at least two tracks to hold some out for validation")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 4242]))
    n_val = min(max(1, round(fraction * len(uniq))), len(uniq) - 1)
    val_keys = rng.permutation(uniq)[:n_val]
    is_val = np.isin(keys, val_keys)
    return ds.subset(np.flatnonzero(~is_val)), ds.subset(np.flatnonzero(is_val))


def fresh_training_windows(args: TrainArgs, draw: int, train_ds: WindowsDataset) -> WindowsDataset:
    """Fresh draw ``draw`` of the training windows, restricted to the (sequence, track) pairs of
    ``train_ds`` (the validation tracks stay held out) and checked to hold as many windows, so the
    batch order (:class:`BatchOrder`) stays a function of the seed and the iteration."""
    ds = training_windows(args, draw)
    keep = np.isin(_track_keys(ds), _track_keys(train_ds))
    ds = ds.subset(np.flatnonzero(keep))
    if ds.n_windows != train_ds.n_windows:
        raise ValueError(
            f"fresh draw {draw} of {args.scenario!r} has {ds.n_windows} training windows, the first "
            f"{train_ds.n_windows}: --fresh-data needs the same windows every draw"
        )
    return ds


def _track_keys(ds: WindowsDataset) -> np.ndarray:
    return ds.sequence.astype(np.int64) * 1_000_003 + ds.track.astype(np.int64)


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


class BatchOrder:
    """The window indices of each optimiser step on one rank: ``batch_size / world`` per step.

    Epoch ``e`` is a permutation of the ``n`` windows drawn by a ``DistributedSampler`` seeded with
    ``seed`` after ``set_epoch(e)``; rank ``r`` reads its share of it, one slice of
    ``batch_size / world`` windows per step, ``steps_per_epoch = ⌊(n / world) / (batch_size / world)⌋``
    steps an epoch (at least one). Step ``it`` is therefore a pure function of ``(seed, it)``.
    """

    def __init__(self, n: int, batch_size: int, rank: int, world: int, seed: int) -> None:
        self.n = n
        self.batch_size = batch_size
        self.per_rank = batch_size // world
        self.sampler: DistributedSampler[int] = DistributedSampler(
            range(n),  # type: ignore[arg-type]  # any sized index set will do
            num_replicas=world,
            rank=rank,
            shuffle=True,
            seed=seed,
        )
        self.steps_per_epoch = max(len(self.sampler) // self.per_rank, 1)
        if len(self.sampler) < self.per_rank:
            raise ValueError(f"{n} training windows are fewer than a batch of {batch_size}")
        self._epoch, self._order = -1, torch.empty(0, dtype=torch.int64)

    def __call__(self, it: int) -> Tensor:
        """The indices of step ``it`` (0-based), shape ``(batch_size / world,)``, int64."""
        epoch, pos = divmod(it, self.steps_per_epoch)
        if epoch != self._epoch:
            self.sampler.set_epoch(epoch)
            self._order, self._epoch = torch.as_tensor(list(self.sampler), dtype=torch.int64), epoch
        return self._order[pos * self.per_rank : (pos + 1) * self.per_rank]


def mse_loss(est: Tensor, gt: Tensor, det: Tensor, frames: str = "all") -> Tensor:
    """Mean squared error of the 4 pose components (yaw difference wrapped to [-π, π)) of
    ``est`` (B, T, 4) against ``gt``, over every frame or the ``detected`` ones (as
    :func:`training_loss`): the quantity the linear-gaussian MSE (dB) scores."""
    d = pose_diff(est, gt)
    per = (d * d).mean(dim=-1)
    if frames == "all":
        return per.mean()
    w = det.to(per.dtype)
    return (per * w).sum() / w.sum().clamp(min=1.0)


def yaw_l1_loss(est: Tensor, gt: Tensor, det: Tensor, frames: str = "all") -> Tensor:
    """``|Δx| + |Δy| + |Δz| + |wrap(Δθ)|`` of ``est`` (B, T, 4) against ``gt`` (yaw in radians,
    wrapped to [-π, π)), over every frame or the ``detected`` ones (as :func:`training_loss`): the
    paper loss with a yaw term that grows like the error itself (a 10° error costs 0.17, as much
    as 17 cm of position, where the paper's ``1 − cos`` costs 0.015)."""
    per = pose_diff(est, gt).abs().sum(dim=-1)
    if frames == "all":
        return per.mean()
    w = det.to(per.dtype)
    return (per * w).sum() / w.sum().clamp(min=1.0)


def recipe_loss(loss: str, est: Tensor, gt: Tensor, det: Tensor, frames: str = "all") -> Tensor:
    """The training loss ``loss`` (``paper``: :func:`training_loss`; ``mse``: :func:`mse_loss`;
    ``yaw-l1``: :func:`yaw_l1_loss`)."""
    if loss == "mse":
        return mse_loss(est, gt, det, frames)
    if loss == "yaw-l1":
        return yaw_l1_loss(est, gt, det, frames)
    if loss != "paper":
        raise ValueError(f"unknown loss {loss!r}; valid: paper, mse, yaw-l1")
    return training_loss(est, gt, det, frames)


def training_loss(est: Tensor, gt: Tensor, det: Tensor, frames: str = "all") -> Tensor:
    """The paper loss ``|Δx| + |Δy| + |Δz| + 1 − cos Δθ`` of estimates ``est`` (B, T, 4) against
    ``gt``, averaged over every frame (``frames="all"``, the paper; :func:`agents.edlkf.paper_loss`)
    or over the frames the detector saw (``"detected"``: ``Σ ℓ·d / Σ d`` with ``d`` = ``det``
    (B, T), the frames the paper's protocol scores; a batch without one gives 0)."""
    if frames == "all":
        return paper_loss(est, gt)
    if frames != "detected":
        raise ValueError(f"unknown loss frames {frames!r}; valid: all, detected")
    per = (est[..., :3] - gt[..., :3]).abs().sum(dim=-1) + 1.0 - torch.cos(est[..., 3] - gt[..., 3])
    w = det.to(per.dtype)
    return (per * w).sum() / w.sum().clamp(min=1.0)
