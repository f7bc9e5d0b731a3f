"""Stopping a training run cleanly: on SIGTERM or ^C, when the parent dies, and in worker processes.

A run stops only **between two optimiser steps**, after writing its resumable state, so the run
directory never holds a half-written checkpoint and ``kalpose train --resume`` continues it:

* :class:`StopFlag` is what the training loop polls once per iteration
  (``train_edlkf(..., should_stop=flag)``); :func:`stop_on_signals` sets it from SIGTERM / SIGINT
  instead of letting the signal kill the process mid-write.
* :func:`run_in_processes` trains roles in ``jobs`` spawned worker processes. When the parent is
  told to stop it stops starting workers, sends each running worker SIGTERM (the worker's own
  flag: it finishes the step, saves its state and returns), waits up to ``grace`` seconds, kills
  what is left, and joins every worker before returning — no worker outlives the parent's
  ``kalpose train``.
* A worker whose parent dies without warning (SIGKILL, a crash) notices it within half a second
  (:func:`watch_parent`: its parent process id changes) and stops the same way.

After a stop :func:`run_training` raises :class:`TrainingInterrupted`; the command line turns it
into one line and exit status 128 + the signal number (143 for SIGTERM).
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from multiprocessing.reduction import ForkingPickler
from typing import Any

#: Signals that stop a run cleanly.
STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGINT)


class TrainingInterrupted(RuntimeError):
    """A training run stopped on a signal after saving its state (resume with ``--resume``)."""

    def __init__(self, signum: int, message: str) -> None:
        super().__init__(message)
        self.signum = int(signum)


class StopFlag:
    """Set once (by a signal handler, the parent watchdog or the caller); true from then on."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._event = threading.Event()

    def set(self, signum: int = signal.SIGTERM) -> None:
        if self.signum is None:
            self.signum = int(signum)
        self._event.set()

    def __call__(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)


@contextmanager
def stop_on_signals(flag: StopFlag, signals: Sequence[int] = STOP_SIGNALS) -> Iterator[StopFlag]:
    """Within the block, the ``signals`` set ``flag`` instead of killing the process; the previous
    handlers come back afterwards. Off the main thread (where Python cannot install handlers)
    the block runs with the flag alone."""
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    previous = {s: signal.getsignal(s) for s in signals}

    def handler(signum: int, _frame: Any) -> None:
        flag.set(signum)

    for s in signals:
        signal.signal(s, handler)
    try:
        yield flag
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def watch_parent(parent_pid: int, flag: StopFlag, every: float = 0.5) -> threading.Thread:
    """Start a daemon thread that sets ``flag`` when this process's parent is no longer
    ``parent_pid`` (the parent died and the process was re-parented)."""

    def loop() -> None:
        while not flag.wait(every):
            if os.getppid() != parent_pid:
                flag.set(signal.SIGHUP)
                return

    thread = threading.Thread(target=loop, name="kalpose-parent-watch", daemon=True)
    thread.start()
    return thread


Task = Callable[[str, Any, int, StopFlag], dict[str, Any]]


def _worker_main(task: Task, role: str, args: Any, position: int, results: Any, parent_pid: int) -> None:
    flag = StopFlag()
    with stop_on_signals(flag):
        watch_parent(parent_pid, flag)
        try:
            out: tuple[str, bool, Any] = (role, True, task(role, args, position, flag))
        except BaseException as exc:  # handed to the parent, which raises it
            out = (role, False, exc)
        try:
            ForkingPickler.dumps(out)
        except Exception:  # an exception that does not pickle
            out = (role, False, RuntimeError(f"training worker {role}: {out[2]!r}"))
        results.put(out)
        results.close()
        results.join_thread()  # the result is in the pipe
    # Skip the interpreter's teardown of its modules (seconds with torch loaded, longer on a busy
    # machine): every file of the run is written and fsynced and the result sent, so run the exit
    # handlers (multiprocessing's finalizers among them), flush the console and leave.
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def stop_workers(procs: Sequence[Any], grace: float = 30.0) -> None:
    """SIGTERM each live process, wait up to ``grace`` seconds in all, SIGKILL the rest, join all."""
    for p in procs:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + grace
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            p.kill()
            p.join()


def run_in_processes(
    task: Task, roles: Sequence[str], args: Any, jobs: int, flag: StopFlag, grace: float = 30.0
) -> dict[str, dict[str, Any]]:
    """``task(role, args, position, stop_flag)`` for every role, ``jobs`` at a time in spawned
    processes; the results by role. Stops early (workers stopped as the module docstring says)
    when ``flag`` is set; re-raises the first worker's exception; a worker that dies without a
    result is a ``RuntimeError`` naming it."""
    ctx = mp.get_context("spawn")
    results_q = ctx.Queue()
    pending = list(enumerate(roles))
    running: dict[str, Any] = {}
    results: dict[str, dict[str, Any]] = {}
    try:
        while (pending or running) and not flag():
            while pending and len(running) < jobs and not flag():
                i, role = pending.pop(0)
                p = ctx.Process(
                    target=_worker_main,
                    args=(task, role, args, i % jobs, results_q, os.getpid()),
                    name=f"kalpose-train-{role}",
                )
                p.start()
                running[role] = p
            try:
                role, ok, payload = results_q.get(timeout=0.2)
            except queue.Empty:
                dead = [r for r, p in running.items() if not p.is_alive()]
                if dead:
                    try:  # its last words may still be in the pipe
                        role, ok, payload = results_q.get(timeout=1.0)
                    except queue.Empty:
                        r = dead[0]
                        raise RuntimeError(
                            f"training worker {r} exited with code {running[r].exitcode} without a result"
                        ) from None
                else:
                    continue
            running.pop(role).join()
            if not ok:
                raise payload
            results[role] = payload
    finally:
        stop_workers(list(running.values()), grace)
        results_q.close()
    return results
