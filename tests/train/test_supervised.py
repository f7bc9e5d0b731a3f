"""Supervised trainer and checkpoints: round trip, corrupt files, resume, DDP on two CPU processes."""

from __future__ import annotations

import csv
import hashlib
import inspect
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import checkpoint as ckpt
from agents.checkpoint import CheckpointError, load_tensors, save_tensors
from agents.edlkf import EDLKF, EDLKFConfig, Normalisation, load_edlkf, save_edlkf
from kalpose_env.store import canonical
from train.supervised import TrainArgs, ddp_spawn, run_training, split_by_track, training_windows

TINY = (
    ("hidden", 8),
    ("sfem_hidden", 8),
    ("stfem_channels", 8),
    ("stfem_dilations", [1, 2]),
    ("sem_hidden", 4),
)


def args(tmp: Path, **kw: object) -> TrainArgs:
    base = TrainArgs(
        scenario="linear-gaussian",
        roles=("forward",),
        iterations=12,
        batch_size=16,
        val_every=4,
        save_every=4,
        out=str(tmp),
        progress=False,
        n_tracks=40,
        edlkf=TINY,
        cob_iterations=8,
    )
    return replace(base, **kw)  # type: ignore[arg-type]


def small_model(seed: int = 0) -> EDLKF:
    m = EDLKF(
        EDLKFConfig(hidden=8, sfem_hidden=8, stfem_channels=8, stfem_dilations=(1, 2), sem_hidden=4),
        Normalisation((1.0, 2.0, 30.0), (5.0, 0.5, 10.0), (0.1, 0.1, 0.1, 0.02, 0.001)),
    )
    m.reset_parameters(torch.Generator().manual_seed(seed))
    return m


# ----------------------------------------------------------------------------- checkpoints
def _rehash(js: Path, doc: dict) -> None:
    """Write an edited sidecar with a matching metadata hash (what a careful forger would do)."""
    body = {k: v for k, v in doc.items() if k != "meta_sha256"}
    js.write_text(json.dumps({**body, "meta_sha256": hashlib.sha256(canonical(body)).hexdigest()}))


def test_checkpoint_round_trip(tmp_path: Path) -> None:
    m = small_model()
    js = save_edlkf(tmp_path / "net", m, role="forward")
    loaded, meta = load_edlkf(tmp_path / "net.safetensors")
    assert meta["role"] == "forward" and meta["format_version"] == ckpt.FORMAT_VERSION
    assert json.loads(js.read_text())["config"] == m.config.to_dict()
    assert loaded.config == m.config and loaded.norm == m.norm
    x = torch.randn(3, 20, 4) + torch.tensor([0.0, 1.5, 30.0, 0.0])
    d = torch.rand(3, 20) > 0.2
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, d), m(x, d), rtol=0, atol=0)


def test_corrupt_truncated_and_mismatched_checkpoints(tmp_path: Path) -> None:
    save_edlkf(tmp_path / "a", small_model(0))
    save_edlkf(tmp_path / "b", small_model(1))
    st = tmp_path / "a.safetensors"
    good = st.read_bytes()
    st.write_bytes(good[: len(good) // 2])
    with pytest.raises(CheckpointError, match="truncated, corrupt or from another run"):
        load_edlkf(tmp_path / "a")
    st.write_bytes((tmp_path / "b.safetensors").read_bytes())  # weights of another model
    with pytest.raises(CheckpointError, match="does not match"):
        load_edlkf(tmp_path / "a")
    st.write_bytes(good)
    load_edlkf(tmp_path / "a")
    js = tmp_path / "a.json"
    doc = json.loads(js.read_text())
    js.write_text(js.read_text()[:40])
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_edlkf(tmp_path / "a")
    js.write_text(json.dumps({**doc, "format_version": 99}))
    with pytest.raises(CheckpointError, match="format version 99"):
        load_edlkf(tmp_path / "a")
    wide = dict(doc, config={**doc["config"], "hidden": 16})
    js.write_text(json.dumps(wide))
    with pytest.raises(CheckpointError, match="does not match its hash"):  # an edited JSON is refused
        load_edlkf(tmp_path / "a")
    _rehash(js, wide)  # a consistent JSON whose config does not fit the weights
    with pytest.raises(CheckpointError, match="expects"):  # shapes do not fit the configured model
        load_edlkf(tmp_path / "a")
    with pytest.raises(CheckpointError, match="not found"):
        load_edlkf(tmp_path / "missing")


def test_checkpoint_never_unpickles() -> None:
    src = inspect.getsource(ckpt)
    assert "torch.load" not in src and "pickle" not in src.replace("no pickle", "")


def test_generic_tensors_shape_check(tmp_path: Path) -> None:
    save_tensors(tmp_path / "t", {"w": torch.zeros(2, 3)}, "test", {})
    doc = json.loads((tmp_path / "t.json").read_text())
    doc["shapes"]["w"] = [3, 2]
    _rehash(tmp_path / "t.json", doc)
    with pytest.raises(CheckpointError, match="shape"):
        load_tensors(tmp_path / "t")


# ----------------------------------------------------------------------------- training
def test_validation_split_holds_out_whole_tracks(tmp_path: Path) -> None:
    ds = training_windows(args(tmp_path))
    tr, va = split_by_track(ds, 0.15, 0)
    assert tr.n_windows + va.n_windows == ds.n_windows and va.n_windows > 0
    key = lambda d: set(zip(d.sequence.tolist(), d.track.tolist(), strict=True))  # noqa: E731
    assert not key(tr) & key(va)


def test_training_logs_and_no_nan(tmp_path: Path) -> None:
    summary = run_training(args(tmp_path, roles=("forward", "backward", "cob")))
    for role in ("forward", "backward", "cob"):
        rows = list(csv.DictReader((tmp_path / f"{role}.log.csv").open()))
        assert rows and all(np.isfinite(float(r["val_loss"])) for r in rows)
        assert np.isfinite(summary["roles"][role]["best_val"])
    _, meta = load_edlkf(tmp_path / "forward")
    assert meta["iteration"] == summary["roles"]["forward"]["best_iteration"]
    assert meta["training"] == {"batch_size": 16, "window": 20, "seed": 0}


def test_training_cost_of_an_agent_from_its_logs(tmp_path: Path) -> None:
    """wall time = the logs' last ``seconds``; frames = iterations × batch × T, summed per network."""
    from agents import make_agent

    run_training(args(tmp_path, roles=("forward", "backward", "cob")))
    agent = make_agent("deepkalpose-learned-cob", checkpoint=str(tmp_path))
    cost = agent.training_cost()
    assert set(cost["parts"]) == {"forward", "backward", "cob"}
    assert cost["parts"]["forward"]["frames"] == 12 * 16 * 20
    assert cost["parts"]["cob"]["frames"] == 8 * 16 * 20
    assert cost["frames"] == (12 + 12 + 8) * 16 * 20
    logs = [list(csv.DictReader((tmp_path / f"{r}.log.csv").open())) for r in cost["parts"]]
    logged = [float(rows[-1]["seconds"]) for rows in logs]
    assert cost["wall_s"] == pytest.approx(sum(logged)) and all(w > 0 for w in logged)


def test_resume_ends_with_the_same_weights(tmp_path: Path) -> None:
    run_training(args(tmp_path / "full"))
    run_training(args(tmp_path / "cut", stop_after=6))  # interrupted between two saves of the state
    state = load_tensors(tmp_path / "cut" / "forward.state")[1]
    assert state["iteration"] == 6
    run_training(args(tmp_path / "cut", resume=True))
    a = load_tensors(tmp_path / "full" / "forward.state")[0]
    b = load_tensors(tmp_path / "cut" / "forward.state")[0]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    la = (tmp_path / "full" / "forward.log.csv").read_text().splitlines()
    lb = (tmp_path / "cut" / "forward.log.csv").read_text().splitlines()
    strip = lambda lines: [",".join(line.split(",")[:4]) for line in lines]  # noqa: E731  (drop seconds)
    assert strip(la) == strip(lb)


@pytest.mark.slow
def test_ddp_two_processes_identical_weights(tmp_path: Path) -> None:
    a = args(tmp_path, iterations=6, val_every=3, save_every=3)
    ddp_spawn(a, world=2)
    r0 = load_tensors(tmp_path / "forward.rank0")[0]
    r1 = load_tensors(tmp_path / "forward.rank1")[0]
    assert r0.keys() == r1.keys()
    for k in r0:
        assert torch.equal(r0[k], r1[k]), k
    # the ranks trained (weights moved from their initialisation) and rank 0 saved the best
    init = small_model().state_dict()
    assert any(not torch.equal(r0[k], init[k]) for k in r0 if k in init and r0[k].shape == init[k].shape)
    load_edlkf(tmp_path / "forward")


def test_cli_parses(tmp_path: Path) -> None:
    from train.cli import build_parser

    ns = build_parser().parse_args(
        ["train", "--scenario", "linear-gaussian", "--roles", "all", "--set", "init=first", "hidden=8"]
    )
    from train.supervised import ALL_ROLES
    from train.supervised_cli import args_from_namespace

    a = args_from_namespace(ns)
    assert a.roles == ALL_ROLES and dict(a.edlkf) == {"init": "first", "hidden": 8}


def test_same_seed_same_weights_different_seed_different(tmp_path: Path) -> None:
    run_training(args(tmp_path / "a", seed=3))
    run_training(args(tmp_path / "b", seed=3))
    run_training(args(tmp_path / "c", seed=4))
    a, b, c = (load_tensors(tmp_path / d / "forward.state")[0] for d in ("a", "b", "c"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point())


@pytest.mark.slow
def test_no_nan_over_five_seeds(tmp_path: Path) -> None:
    """NaN-free training over 5 seeds (the paper's optimiser and loss, short runs on linear-gaussian)."""
    for seed in range(5):
        summary = run_training(
            args(tmp_path / f"s{seed}", seed=seed, iterations=40, roles=("forward", "backward"))
        )
        for role in ("forward", "backward"):
            assert np.isfinite(summary["roles"][role]["best_val"])
            weights = load_tensors(tmp_path / f"s{seed}" / f"{role}.state")[0]
            assert all(torch.isfinite(w).all() for w in weights.values() if w.is_floating_point())
