"""``kalpose smooth`` on every core (``--jobs N``) or on a Ray cluster (``--engine ray``).

Smoothing is embarrassingly parallel over batches of sequence files: :func:`train.smooth.smooth_files`
is a pure function of the batch, the agent and the settings, and a directory is cut into the same
batches everywhere (:func:`train.smooth.file_groups`: consecutive files of about
``SmoothSettings.group_bytes``, 16 MiB by default; ``kalpose smooth --group-mb``), so the batches
can be spread over workers and every output file is byte for byte what one process writes (the
tests check it against :func:`train.smooth.smooth_directory`). Both engines here do the same three
things:

1. **plan** (:func:`plan_tasks`): the same directory checks as ``smooth_directory`` (missing or
   empty folder, a requested sequence without a file, ``--out`` equal to ``--detections``, a
   world-frame agent without ``--ego-poses``, a missing ego-pose file), before any work;
2. **warm up in the driver**: the driver smooths the smallest batch itself with its own agent. That
   makes (or loads) every fit the agent needs (``rts-robust-tuned`` and ``hybrid-rts`` fit the
   robust smoother: :mod:`agents.fit_cache`), so workers load the fit from the cache instead of
   each fitting it again; on another machine they get the cache entries shipped with their
   constructor arguments (:func:`agents.fit_cache.used_entries` / ``install_entries``);
3. **spread the rest**: each worker builds the agent **once** from an :class:`AgentSpec` (name,
   frame, factory keywords: an agent object itself need not pickle) and then, per batch, reads its
   files, smooths them and writes each ``OUT/NNNN.txt`` atomically
   (:func:`kalpose_env.detection_files.write_text`: a reader never sees half a file); the driver
   only adds up the statistics.

Engines:

* ``local`` (:func:`smooth_local`): a :class:`concurrent.futures.ProcessPoolExecutor` of ``jobs``
  processes started by **spawn** (``import torchrl`` switches the start method to spawn anyway,
  and a forked copy of a process holding torch threads is unsafe), largest batches first so the
  pool ends together;
* ``ray`` (:func:`smooth_ray`, ``pip install kalpose[ray]``): a Ray Data dataset of one row per
  batch of files, ``map_batches`` with a callable class run by an actor pool of ``jobs`` actors
  (each actor builds the agent once), one batch of files per Ray batch. ``--ray-address`` joins an
  existing cluster (``ray://HOST:10001`` or ``auto``), else a local one is started for the run and shut
  down after. Workers read and write the files themselves: on a multi-machine cluster
  ``--detections``, ``--out`` and ``--ego-poses`` must be on storage every node sees (NFS, a
  mounted bucket) and kalpose must be installed on every node.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import logging
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Final

import numpy as np

from agents import make_agent
from agents.base import Agent
from agents.fit_cache import install_entries, used_entries
from agents.frame import WorldFrameAgent
from kalpose_env.atomic import staged_folder
from kalpose_env.detection_files import sequence_files, write_text
from kalpose_env.kitti import parse_ego_poses
from train.cli_args import positive_int
from train.smooth import SmoothStats, file_groups, smooth_files
from train.track_estimates import SmoothSettings

LOG = logging.getLogger(__name__)

#: The engines of ``--engine``.
ENGINES: Final[tuple[str, ...]] = ("local", "ray")


@dataclass(frozen=True)
class AgentSpec:
    """How to make an agent in a worker: :func:`agents.make_agent` ``(name, frame=frame, **kwargs)``."""

    name: str
    frame: str | None = None
    kwargs: dict[str, Any] = field(default_factory=dict)

    def build(self) -> Agent:
        return make_agent(self.name, frame=self.frame, **self.kwargs)


@dataclass(frozen=True)
class FileTask:
    """One sequence file to smooth: input, output and (world-frame agents) the ego-pose file."""

    sequence: int
    path: str
    out: str
    ego_poses: str | None = None
    size: int = 0


def plan_tasks(
    detections: str | Path,
    out: str | Path,
    sequences: list[int] | None = None,
    world: bool = False,
    ego_poses: str | Path | None = None,
) -> list[FileTask]:
    """The files to smooth, in sequence order, checked as :func:`train.smooth.smooth_directory`
    checks them (module docstring).

    Raises:
        FileNotFoundError: a missing or empty detections folder, no file for a requested sequence,
            a missing ego-pose file.
        ValueError: ``out`` is the detections folder; a world-frame agent without ``ego_poses``.
    """
    det_dir, out_dir = Path(detections), Path(out)
    files = sequence_files(det_dir)
    if not files:
        raise FileNotFoundError(
            f"no KITTI tracking result files (NNNN.txt) in the detections directory {det_dir}"
        )
    if out_dir.resolve() == det_dir.resolve():
        raise ValueError(
            f"--out must differ from --detections ({det_dir}): the input files would be overwritten"
        )
    if sequences is not None:
        missing = [int(q) for q in sequences if int(q) not in files]
        if missing:
            raise FileNotFoundError(
                f"no result file for sequence(s) {', '.join(f'{q:04d}' for q in missing)} in {det_dir} "
                f"(it has {', '.join(f'{q:04d}' for q in files)})"
            )
        files = {int(q): files[int(q)] for q in sequences}
    if world and ego_poses is None:
        raise ValueError(
            "a world-frame agent needs the ego poses: pass --ego-poses DIR "
            "(e.g. data/kitti_tracking/ego_poses) or filter in the camera frame"
        )
    tasks = []
    for seq, path in sorted(files.items()):
        pose = None
        if world and ego_poses is not None:
            pose_path = Path(ego_poses) / f"{seq:04d}.txt"
            if not pose_path.is_file():
                raise FileNotFoundError(f"ego-pose file not found for sequence {seq:04d}: {pose_path}")
            pose = str(pose_path)
        tasks.append(FileTask(seq, str(path), str(out_dir / path.name), pose, path.stat().st_size))
    return tasks


def run_group(agent: Agent, settings: SmoothSettings, group: list[FileTask]) -> list[SmoothStats]:
    """Smooth one batch of files with :func:`train.smooth.smooth_files` and write each output
    atomically; the statistics per file."""
    batch = [
        (Path(t.path), t.sequence, parse_ego_poses(Path(t.ego_poses)) if t.ego_poses is not None else None)
        for t in group
    ]
    out = []
    for task, (text, stats) in zip(group, smooth_files(agent, batch, settings), strict=True):
        write_text(task.out, text)
        out.append(stats)
    return out


def plan_groups(tasks: list[FileTask], settings: SmoothSettings) -> list[list[FileTask]]:
    """The batches of :func:`train.smooth.file_groups` (``settings.group_bytes``) over ``tasks``:
    the same batches as one process smooths, so every engine writes the same bytes."""
    return [[tasks[i] for i in g] for g in file_groups([t.size for t in tasks], settings.group_bytes)]


@dataclass(frozen=True)
class WorkerSetup:
    """Everything a worker needs to build its agent once: the agent, the fallback's spec (settings
    travel without the fallback agent object), the settings and the shipped fit-cache entries."""

    agent: AgentSpec
    fallback: AgentSpec | None
    settings: SmoothSettings
    fits: dict[str, bytes]

    def build(self) -> tuple[Agent, SmoothSettings]:
        install_entries(self.fits)
        fallback = self.fallback.build() if self.fallback is not None else None
        return self.agent.build(), replace(self.settings, fallback=fallback)


def worker_setup(spec: AgentSpec, settings: SmoothSettings) -> WorkerSetup:
    """The :class:`WorkerSetup` of an agent and settings, after the driver's warm-up (the fit-cache
    entries it used are shipped)."""
    fb = settings.fallback
    fallback = AgentSpec(fb.name, getattr(fb, "frame", None), spec.kwargs) if fb is not None else None
    return WorkerSetup(spec, fallback, replace(settings, fallback=None), used_entries())


# -- the local engine: spawned processes ------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _init_local_worker(setup: WorkerSetup) -> None:
    """Process-pool initializer: build the agent once per worker process."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER["agent"], _WORKER["settings"] = setup.build()


def _local_group(group: list[FileTask]) -> list[SmoothStats]:
    return run_group(_WORKER["agent"], _WORKER["settings"], group)


def _size(group: list[FileTask]) -> int:
    return sum(t.size for t in group)


def _warm_up(
    agent: Agent, settings: SmoothSettings, groups: list[list[FileTask]]
) -> tuple[int, list[SmoothStats]]:
    """Smooth the smallest batch in the driver (module docstring, step 2); returns its index."""
    first = min(range(len(groups)), key=lambda i: (_size(groups[i]), i))
    return first, run_group(agent, settings, groups[first])


def _total(stats: list[list[SmoothStats]], t0: float) -> SmoothStats:
    total = SmoothStats()
    for group in stats:
        for st in group:
            total.add(st)
    total.seconds = time.perf_counter() - t0
    return total


def smooth_local(
    agent: Agent, spec: AgentSpec, settings: SmoothSettings, tasks: list[FileTask], jobs: int
) -> SmoothStats:
    """Smooth ``tasks`` with ``jobs`` spawned processes (module docstring); ``agent`` is the driver's
    own agent of ``spec`` (warm-up). The statistics add up in sequence order, as one process's."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    t0 = time.perf_counter()
    if not tasks:
        return _total([], t0)
    groups = plan_groups(tasks, settings)
    first, warm = _warm_up(agent, settings, groups)
    results: dict[int, list[SmoothStats]] = {first: warm}
    rest = sorted((i for i in range(len(groups)) if i != first), key=lambda i: -_size(groups[i]))
    if jobs == 1 or not rest:
        for i in sorted(rest):
            results[i] = run_group(agent, settings, groups[i])
    else:
        setup = worker_setup(spec, settings)
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            max_workers=min(jobs, len(rest)),
            mp_context=ctx,
            initializer=_init_local_worker,
            initargs=(setup,),
        ) as pool:
            for i, st in zip(rest, pool.map(_local_group, [groups[i] for i in rest]), strict=True):
                results[i] = st
    return _total([results[i] for i in range(len(groups))], t0)


# -- the Ray engine ---------------------------------------------------------------------------------


class RaySmoother:
    """The callable class of Ray Data's ``map_batches``: one per actor, the agent built once in
    ``__init__``; each batch is rows of :class:`FileTask` fields, each row smoothed and written."""

    def __init__(self, setup: WorkerSetup) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        self.agent, self.settings = setup.build()

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        stats = []
        for k in range(len(batch["group"])):
            group = [FileTask(**t) for t in json.loads(str(batch["tasks"][k]))]
            done = run_group(self.agent, self.settings, group)
            stats.append(json.dumps([st.to_dict() for st in done]))
        return {"group": np.asarray(batch["group"]), "stats": np.asarray(stats, dtype=object)}


def stats_from_dict(d: dict[str, Any]) -> SmoothStats:
    """A :class:`~train.smooth.SmoothStats` back from its :meth:`~train.smooth.SmoothStats.to_dict`."""
    names = {f.name for f in fields(SmoothStats)}
    return SmoothStats(**{k: v for k, v in d.items() if k in names})


def import_ray() -> Any:
    """The ``ray`` module, or an ImportError saying how to install it."""
    try:
        import ray
        import ray.data
    except ImportError as exc:
        raise ImportError(f"--engine {RAY_MISSING} ({exc})") from exc
    return ray


def smooth_ray(
    agent: Agent,
    spec: AgentSpec,
    settings: SmoothSettings,
    tasks: list[FileTask],
    jobs: int,
    address: str | None = None,
) -> SmoothStats:
    """Smooth ``tasks`` with Ray Data on ``jobs`` actors (module docstring): on the cluster at
    ``address``, on the Ray already initialised in this process, or on a local one started (with
    ``jobs`` CPUs) and shut down here."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    ray = import_ray()
    t0 = time.perf_counter()
    if not tasks:
        return _total([], t0)
    groups = plan_groups(tasks, settings)
    first, warm = _warm_up(agent, settings, groups)
    results: dict[int, list[SmoothStats]] = {first: warm}
    rest = [i for i in range(len(groups)) if i != first]
    started = False
    if rest:
        if not ray.is_initialized():
            kw: dict[str, Any] = {"address": address} if address else {"num_cpus": jobs}
            ray.init(**kw, include_dashboard=False, log_to_driver=False, configure_logging=False)
            started = True
        try:
            setup = worker_setup(spec, settings)
            rows = [
                {"group": i, "tasks": json.dumps([asdict(t) for t in groups[i]])}
                for i in sorted(rest, key=lambda i: -_size(groups[i]))
            ]
            ds = ray.data.from_items(rows, override_num_blocks=len(rows))
            done = ds.map_batches(
                RaySmoother,
                fn_constructor_kwargs={"setup": setup},
                batch_size=1,
                concurrency=min(jobs, len(rows)),
                num_cpus=1,
            ).take_all()
        finally:
            if started:
                ray.shutdown()
        for row in done:
            results[int(row["group"])] = [stats_from_dict(d) for d in json.loads(row["stats"])]
    return _total([results[i] for i in range(len(groups))], t0)


# -- the CLI -----------------------------------------------------------------------------------------


#: What ``--engine ray`` says when Ray is not installed.
RAY_MISSING: Final[str] = "ray needs Ray Data, which is not installed: pip install 'kalpose[ray]'"


def engine_choice(value: str) -> str:
    """The ``--engine`` type: one of :data:`ENGINES`; ``ray`` only when Ray is installed (checked
    without importing it, so the refusal comes at parse time, before any agent or fit is made)."""
    if value not in ENGINES:
        raise argparse.ArgumentTypeError(f"invalid choice: {value!r} (choose from {', '.join(ENGINES)})")
    if value == "ray" and importlib.util.find_spec("ray") is None:
        raise argparse.ArgumentTypeError(RAY_MISSING)
    return value


def add_engine_arguments(p: argparse.ArgumentParser) -> None:
    """``--jobs``, ``--engine`` and ``--ray-address`` of ``kalpose smooth``."""
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=1,
        help="worker processes (local engine) or Ray actors over the sequence files; output files are "
        "byte-identical to --jobs 1 (default 1: this process)",
    )
    p.add_argument(
        "--engine",
        type=engine_choice,
        default="local",
        metavar="{local,ray}",
        help="local: processes on this machine; ray: Ray Data actors (pip install 'kalpose[ray]') "
        "(default local)",
    )
    p.add_argument(
        "--ray-address",
        default=None,
        help="with --engine ray: the cluster to join (e.g. ray://HOST:10001 or auto); default: a local "
        "Ray started for the run with --jobs CPUs",
    )


def uses_engine(ns: argparse.Namespace) -> bool:
    """Whether the parsed ``kalpose smooth`` options ask for an engine of this module (checked
    before any agent is made).

    Raises:
        ValueError: ``--ray-address`` without ``--engine ray``.
    """
    if getattr(ns, "ray_address", None) and getattr(ns, "engine", "local") != "ray":
        raise ValueError(
            f"--ray-address {ns.ray_address} needs --engine ray (the local engine runs on this machine)"
        )
    return getattr(ns, "jobs", 1) > 1 or getattr(ns, "engine", "local") == "ray"


def smooth_with_engine(
    ns: argparse.Namespace,
    agent: Agent,
    frame: str | None,
    kwargs: dict[str, Any],
    settings: SmoothSettings,
) -> SmoothStats:
    """``kalpose smooth`` on the engine and jobs of ``ns`` (``agent`` made by
    :func:`train.smooth_cli.run_smooth` from ``ns.agent``, ``frame`` and ``kwargs``)."""
    spec = AgentSpec(ns.agent, frame, dict(kwargs))
    world = isinstance(agent, WorldFrameAgent)
    tasks = plan_tasks(ns.detections, ns.out, ns.sequences, world, ns.ego_poses)
    # all or nothing, as smooth_directory: written beside --out, renamed into place when all succeeded
    with staged_folder(ns.out, bool(getattr(ns, "overwrite", False))) as stage:
        tasks = [replace(t, out=str(stage / Path(t.out).name)) for t in tasks]
        if ns.engine == "ray":
            return smooth_ray(agent, spec, settings, tasks, ns.jobs, ns.ray_address)
        return smooth_local(agent, spec, settings, tasks, ns.jobs)
