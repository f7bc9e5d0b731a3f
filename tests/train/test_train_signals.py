"""``kalpose train --jobs 2`` stopped by SIGTERM (or losing its parent) leaves no worker behind and a
run directory whose every checkpoint loads, and ``--resume`` finishes the run.

Real processes: the command runs as a subprocess, its spawned workers are found through /proc.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from train.supervised import TrainArgs

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds worker processes via /proc")


def _children(pid: int) -> list[int]:
    """Live (not zombie) direct children of ``pid``."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        state, ppid = fields[0], int(fields[1])
        if ppid == pid and state != "Z":
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _train_cmd(out: Path, iterations: int, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "train",
        "train",
        "--scenario",
        "linear-gaussian",
        "--n-tracks",
        "60",
        "--max-windows",
        "300",
        "--roles",
        "forward,backward",
        "--iterations",
        str(iterations),
        "--batch-size",
        "8",
        "--val-every",
        "5",
        "--save-every",
        "3",
        "--no-progress",
        "--out",
        str(out),
        *extra,
    ]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def _start_and_wait_for_states(out: Path) -> tuple[subprocess.Popen[bytes], list[int]]:
    proc = subprocess.Popen(
        _train_cmd(out, 1_000_000, "--jobs", "2"),
        cwd=ROOT,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    deadline = time.monotonic() + 240
    states = [out / "forward.state.json", out / "backward.state.json"]
    while not all(p.is_file() for p in states):
        if proc.poll() is not None:
            raise AssertionError(f"training ended early: {proc.communicate()[1].decode()[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            raise AssertionError("the workers wrote no training state in 240 s")
        time.sleep(0.2)
    workers = _children(proc.pid)
    workers = [
        w for w in workers if "spawn_main" in Path(f"/proc/{w}/cmdline").read_bytes().decode(errors="replace")
    ]
    return proc, workers


def _check_run_dir(out: Path) -> dict[str, int]:
    """Every artefact in ``out`` loads (hashes verified); no temp file is left; the saved iterations."""
    from agents.checkpoint import load_tensors
    from agents.edlkf import load_edlkf
    from kalpose_env.store import read_artifact

    assert not list(out.glob(".*.tmp")), "a half-written temp file was left"
    sidecars = sorted(out.glob("*.json"))
    assert sidecars
    saved = {}
    for js in sidecars:
        if js.name == "summary.json":
            continue
        art = read_artifact(js)  # verifies every payload's hash
        if art.kind == "train-state":
            _, meta = load_tensors(js, kind="train-state")
            saved[js.name.removesuffix(".state.json")] = int(meta["iteration"])
        elif art.kind == "edlkf":
            load_edlkf(js)
    assert set(saved) == {"forward", "backward"}
    return saved


def test_sigterm_stops_workers_and_leaves_a_resumable_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc, workers = _start_and_wait_for_states(out)
    assert len(workers) >= 2, f"expected two worker processes, found {workers}"
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    while any(_alive(w) for w in workers) and time.monotonic() - t0 < 30:
        time.sleep(0.05)
    workers_gone_in = time.monotonic() - t0
    rc = proc.wait(timeout=90)
    _, err = proc.communicate()
    assert rc == 128 + signal.SIGTERM, err.decode()[-2000:]
    assert "--resume" in err.decode() and "Traceback" not in err.decode()
    # Each worker finishes its step, saves its state and exits (well under a second on an idle
    # machine; the bound leaves room for a loaded one).
    assert workers_gone_in < 10, f"the workers took {workers_gone_in:.1f} s to stop"
    assert not [w for w in workers if _alive(w)], "a worker outlived the parent"
    saved = _check_run_dir(out)
    assert all(it >= 3 for it in saved.values())
    # A role stopped before its first validation has no log yet.
    logs = {r: p.read_text().splitlines() if (p := out / f"{r}.log.csv").is_file() else [] for r in saved}
    # Resume: both roles continue from their saved state to the new end, and the run completes.
    target = max(saved.values()) + 6
    done = subprocess.run(
        _train_cmd(out, target, "--resume", "--jobs", "2"),
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    for role in ("forward", "backward"):
        assert summary["roles"][role]["last_iteration"] == target
        rows = (out / f"{role}.log.csv").read_text().splitlines()
        assert rows[: len(logs[role])] == logs[role]  # the log continues; nothing rewritten
    resumed = _check_run_dir(out)
    assert resumed == {"forward": target, "backward": target}


@pytest.mark.slow
def test_workers_stop_when_the_parent_is_killed(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc, workers = _start_and_wait_for_states(out)
    assert len(workers) >= 2
    proc.kill()  # SIGKILL: no handler runs in the parent
    proc.wait(timeout=30)
    deadline = time.monotonic() + 15
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [w for w in workers if _alive(w)], "workers kept training after the parent died"
    _check_run_dir(out)


def _small_args(out: Path, **kw: object) -> TrainArgs:
    base = {
        "scenario": "linear-gaussian",
        "roles": ("forward", "backward"),
        "iterations": 6,
        "batch_size": 8,
        "val_every": 3,
        "save_every": 3,
        "out": str(out),
        "progress": False,
        "max_windows": 120,
        "n_tracks": 40,
        "edlkf": (("hidden", 8),),
    }
    base.update(kw)
    return TrainArgs(**base)  # type: ignore[arg-type]


def test_stop_flag_saves_the_state_and_raises(tmp_path: Path) -> None:
    """In process: a stop after the second optimiser step of the first role saves that step's
    state, skips the other role and raises (what SIGTERM does through the handler)."""
    from agents.checkpoint import load_tensors
    from train.supervised import StopFlag, TrainingInterrupted, run_training

    class StopAtThirdPoll(StopFlag):
        polls = 0

        def __call__(self) -> bool:
            self.polls += 1
            if self.polls == 3:  # 1: before the first role, 2 and 3: after its steps 1 and 2
                self.set(signal.SIGTERM)
            return super().__call__()

    with pytest.raises(TrainingInterrupted, match="--resume") as info:
        run_training(_small_args(tmp_path), stop=StopAtThirdPoll())
    assert info.value.signum == signal.SIGTERM
    assert not (tmp_path / "summary.json").exists()  # not a finished run
    _, meta = load_tensors(tmp_path / "forward.state", kind="train-state")
    assert meta["iteration"] == 2 and meta["best_val"] is None  # before the first validation
    assert not (tmp_path / "backward.state.json").exists()  # the second role never started
    # Resuming finishes both roles from there.
    summary = run_training(_small_args(tmp_path, resume=True))
    assert {r: summary["roles"][r]["last_iteration"] for r in ("forward", "backward")} == {
        "forward": 6,
        "backward": 6,
    }


@pytest.mark.slow
def test_jobs_two_gives_the_serial_weights(tmp_path: Path) -> None:
    """The worker processes train exactly what one process trains (same per-role seeds)."""
    import torch

    from agents.checkpoint import load_tensors
    from train.supervised import run_training

    serial = run_training(_small_args(tmp_path / "serial"))
    parallel = run_training(_small_args(tmp_path / "jobs", jobs=2))
    for role in ("forward", "backward"):
        assert serial["roles"][role]["best_val"] == parallel["roles"][role]["best_val"]
        a = load_tensors(tmp_path / "serial" / f"{role}.state")[0]
        b = load_tensors(tmp_path / "jobs" / f"{role}.state")[0]
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
