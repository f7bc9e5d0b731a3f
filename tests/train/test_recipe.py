"""The improved EDLKF recipe (issue #11): the paper recipe is unchanged, and each switch does what it says.

Switches: first-measurement init, per-axis (diagonal) and bounded gain (EDLKF config), the
warm-up + cosine lr, the MSE loss, fresh training data per draw, model selection (TrainArgs), the
``online-v2`` role and its agent, and ``kalpose train --recipe``.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from agents import make_agent
from agents.deepkalpose import WEIGHTS_DIR
from agents.edlkf import EDLKF, EDLKFConfig, Normalisation, load_edlkf, run_batched
from kalpose_env.metrics import summarize
from kalpose_env.windows import build_windows, scenario_windows
from train.cli import main as kalpose_main
from train.supervised import TrainArgs, run_training
from train.supervised.config import ALL_ROLES, KNOWN_ROLES, RECIPES, edlkf_config, role_seed
from train.supervised.data import (
    fresh_training_windows,
    mse_loss,
    recipe_loss,
    split_by_track,
    training_windows,
)

TINY = (
    ("hidden", 8),
    ("sfem_hidden", 8),
    ("stfem_channels", 8),
    ("stfem_dilations", [1, 2]),
    ("sem_hidden", 4),
)


def tiny(**kw: object) -> EDLKF:
    ds = build_windows("linear-gaussian", split="subtrain", n_tracks=24)
    model = EDLKF(EDLKFConfig(**{**dict(TINY), **kw}), Normalisation.fit(ds.meas, ds.detected))  # type: ignore[arg-type]
    model.reset_parameters(torch.Generator().manual_seed(0))
    return model


def windows(n: int = 6) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    ds = build_windows("linear-gaussian", split="subtrain", n_tracks=24)
    det = np.ones((n, ds.window), dtype=bool)
    det[1, :3] = False  # a window whose first detection is at k = 3
    meas = np.where(det[..., None], ds.meas[:n], 0.0)
    return (
        torch.as_tensor(meas, dtype=torch.float32),
        torch.as_tensor(det),
        torch.tensor(ds.gt[:n], dtype=torch.float32),
    )


# ----------------------------------------------------------------------------- the paper stays
def test_paper_recipe_is_the_dataclass_defaults_and_todays_config() -> None:
    assert TrainArgs.from_recipe("paper") == TrainArgs()
    a = TrainArgs()
    assert (a.iterations, a.lr, a.weight_decay, a.batch_size, a.window) == (4000, 1e-3, 1e-5, 128, 20)
    assert (a.loss, a.lr_schedule, a.fresh_data, a.select, a.recipe) == (
        "paper",
        "constant",
        0,
        "val-loss",
        "paper",
    )
    assert all(a.lr_at(it) == 1e-3 for it in (0, 1, 1999, 3999))
    shipped = json.loads((WEIGHTS_DIR / "linear-gaussian_online.json").read_text())["config"]
    today = edlkf_config(a, "online").to_dict()
    assert {k: today[k] for k in shipped} == shipped  # the shipped online network's config exactly
    assert (today["gain"], today["gain_bound"]) == ("full", 0.0)
    # role seeds of the paper roles are unchanged; the new role comes after them
    assert ALL_ROLES == ("forward", "backward", "online", "forward-no-stfem", "backward-no-stfem", "cob")
    assert [role_seed(0, r) for r in ALL_ROLES] == [1, 2, 3, 4, 5, 6] and role_seed(1, "cob") == 1015
    assert KNOWN_ROLES[len(ALL_ROLES) :] == ("online-v2",)


def test_cli_without_new_options_is_the_paper_recipe() -> None:
    from train.cli import build_parser
    from train.supervised_cli import args_from_namespace

    base = ["train", "--scenario", "linear-gaussian", "--roles", "online"]
    for extra in ([], ["--recipe", "paper"]):
        a = args_from_namespace(build_parser().parse_args(base + extra))
        assert a == TrainArgs(scenario="linear-gaussian", roles=("online",))
    imp = args_from_namespace(build_parser().parse_args([*base, "--recipe", "improved", "--iterations", "7"]))
    want = {**RECIPES["improved"], "iterations": 7}
    assert imp.recipe == "improved" and all(getattr(imp, k) == v for k, v in want.items() if k != "edlkf")
    assert dict(imp.edlkf) == {"init": "first", "gain": "diagonal", "gain_bound": 1.0}
    one = args_from_namespace(build_parser().parse_args([*base, "--recipe", "improved", "--gain", "full"]))
    assert dict(one.edlkf)["gain"] == "full"  # a single switch overrides the recipe's


def test_cli_bad_recipe_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert kalpose_main(["train", "--scenario", "linear-gaussian", "--recipe", "bogus"]) == 2
    assert "bogus" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown recipe"):
        TrainArgs.from_recipe("bogus")


def test_old_checkpoint_loads_with_paper_behaviour() -> None:
    """The shipped paper weights (written before the switches existed) load as a full, unbounded gain
    and give the README's linear-gaussian subval MSE of edlkf-online (-9.78 dB; the value below was
    measured with the code before the switches were added, to the last digit)."""
    model, _ = load_edlkf(WEIGHTS_DIR / "linear-gaussian_online")
    assert (model.config.gain, model.config.gain_bound, model.config.init) == ("full", 0.0, "zero")
    ds = scenario_windows("linear-gaussian", "subval", window=20, seed=0)
    mse = summarize(run_batched(model, ds.meas, ds.detected), ds.gt, ds.detected)["mse_db"]
    assert mse == pytest.approx(-9.7831568795253, abs=1e-6)


# ----------------------------------------------------------------------------- network switches
def zero_update(model: EDLKF) -> EDLKF:
    """No SEM step (prior = previous estimate) and a zero gain head output."""
    with torch.no_grad():
        model.sem2.weight.zero_()
        model.sem2.bias.zero_()
        model.gain.weight.zero_()
        model.gain.bias.zero_()
    return model


@pytest.mark.parametrize("context", ["window", "causal"])
def test_first_measurement_init_starts_at_the_first_measurement(context: str) -> None:
    meas, det, _ = windows()
    model = zero_update(tiny(init="first", context=context, gain="diagonal"))  # gain 0: K = 0
    with torch.no_grad():
        out = model(meas, det)
    torch.testing.assert_close(out[0, 0], meas[0, 0], atol=1e-4, rtol=0)  # estimate of step 0 = r_0
    torch.testing.assert_close(out[0, -1], meas[0, 0], atol=1e-4, rtol=0)  # K = 0: it stays there
    if context == "window":  # window context: the first *detected* frame (k = 3)
        torch.testing.assert_close(out[1, 0], meas[1, 3], atol=1e-4, rtol=0)
    zero = zero_update(tiny(init="zero", context=context, gain="diagonal"))
    with torch.no_grad():
        z = zero(meas, det)
    torch.testing.assert_close(z[0, 0], torch.zeros(4), atol=1e-4, rtol=0)  # the paper: physical zero


@pytest.mark.parametrize(
    ("gain", "bound"), [("full", 0.0), ("full", 1.0), ("diagonal", 0.0), ("diagonal", 1.5)]
)
def test_initial_gain_is_half_identity(gain: str, bound: float) -> None:
    model = tiny(gain=gain, gain_bound=bound)
    with torch.no_grad():
        model.gain.weight.zero_()
        k = model.gain_matrix(model.gain.bias.unsqueeze(0))[0]
    kk = torch.diag(k) if gain == "diagonal" else k
    torch.testing.assert_close(kk, 0.5 * torch.eye(4), atol=1e-6, rtol=0)


def test_bounded_gain_stays_within_its_bound() -> None:
    z = 50.0 * torch.randn(256, 16, generator=torch.Generator().manual_seed(1))
    full = tiny(gain="full", gain_bound=1.2).gain_matrix(z)
    diag = full.diagonal(dim1=1, dim2=2)
    off = full[:, ~torch.eye(4, dtype=torch.bool)]
    assert (diag >= 0).all() and (diag <= 1.2).all() and diag.max() > 1.19
    assert (off.abs() <= 1.2).all() and off.min() < -1.19
    d = tiny(gain="diagonal", gain_bound=1.0).gain_matrix(z[:, :4])
    assert d.shape == (256, 4) and (d >= 0).all() and (d <= 1.0).all()
    unbounded = tiny(gain="full").gain_matrix(z)
    assert unbounded.abs().max() > 50  # the paper's gain is the head's output itself
    with pytest.raises(ValueError, match="gain_bound"):
        EDLKFConfig(gain_bound=0.3)
    with pytest.raises(ValueError, match="unknown EDLKF gain"):
        EDLKFConfig(gain="lower")


def test_diagonal_gain_keeps_position_innovations_out_of_yaw() -> None:
    meas, det, _ = windows()
    model = tiny(gain="diagonal", gain_bound=1.0)
    with torch.no_grad():
        model.gain.weight.normal_(generator=torch.Generator().manual_seed(3))
    gains = model.forward_trace(meas, det)["gain"]
    off = gains[..., ~torch.eye(4, dtype=torch.bool)]
    assert off.abs().max() == 0.0 and gains.diagonal(dim1=-2, dim2=-1).std() > 0.01
    # with a constant gain (head weight 0) and a prior blind to frame 5 (no STFEM, which sees
    # frames <= k; causal: no window-mean substitution), moving the x of frame 5 moves x only at
    # step 5; a full gain with the same diagonal and non-zero cross terms moves the other axes too
    moved = meas.clone()
    moved[:, 5, 0] += 3.0
    model = tiny(gain="diagonal", gain_bound=1.0, use_stfem=False, context="causal")
    full = tiny(gain="full", gain_bound=1.0, use_stfem=False, context="causal")
    with torch.no_grad():
        for m in (model, full):
            m.gain.weight.zero_()
        full.gain.bias.copy_(torch.full((16,), 0.3))
        a, b = model(meas, det), model(moved, det)
        fa, fb = full(meas, det), full(moved, det)
    assert (a[:, 5, 0] - b[:, 5, 0]).abs().min() > 0.01
    torch.testing.assert_close(a[:, 5, 1:], b[:, 5, 1:], atol=1e-6, rtol=0)
    assert (fa[:, 5, 1:] - fb[:, 5, 1:]).abs().min() > 1e-4


# ----------------------------------------------------------------------------- training switches
def test_lr_schedule_warmup_and_cosine_end() -> None:
    a = TrainArgs(iterations=1001, lr=2e-3, lr_schedule="cosine", warmup=100, lr_final=0.01)
    assert a.lr_at(0) == pytest.approx(2e-5) and a.lr_at(49) == pytest.approx(1e-3)
    assert a.lr_at(99) == pytest.approx(2e-3) and a.lr_at(100) == pytest.approx(2e-3)
    assert a.lr_at(550) == pytest.approx(2e-3 * (0.01 + 0.99 * 0.5))  # half-way: the mean of both ends
    assert a.lr_at(1000) == pytest.approx(2e-5)  # the last step: lr_final · lr
    lrs = [a.lr_at(i) for i in range(100, 1001)]
    assert all(x >= y for x, y in itertools.pairwise(lrs))
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainArgs(lr_schedule="step")


def test_mse_loss_is_the_squared_error_with_wrapped_yaw() -> None:
    est = torch.tensor([[[1.0, 0.0, 0.0, 3.1], [0.0, 2.0, 0.0, 0.0]]])
    gt = torch.tensor([[[0.0, 0.0, 0.0, -3.1], [0.0, 0.0, 0.0, 0.0]]])
    yaw = 2 * math.pi - 6.2  # 3.1 - (-3.1) wrapped
    want_all = ((1.0 + yaw**2) / 4 + 4.0 / 4) / 2
    assert float(mse_loss(est, gt, torch.ones(1, 2, dtype=torch.bool))) == pytest.approx(want_all, rel=1e-5)
    det = torch.tensor([[True, False]])
    assert float(mse_loss(est, gt, det, "detected")) == pytest.approx((1.0 + yaw**2) / 4, rel=1e-5)


def test_yaw_l1_loss_is_the_l1_error_with_the_wrapped_yaw_magnitude() -> None:
    """``yaw-l1``: |Δx| + |Δy| + |Δz| + |wrap(Δθ)| (a 10° error as 0.17, not the paper's 0.015)."""
    est = torch.tensor([[[1.0, 0.0, 0.0, 3.1], [0.0, -2.0, 0.0, math.radians(10.0)]]])
    gt = torch.tensor([[[0.0, 0.0, 0.0, -3.1], [0.0, 0.0, 0.0, 0.0]]])
    yaw = 2 * math.pi - 6.2
    ones = torch.ones(1, 2, dtype=torch.bool)
    want = ((1.0 + yaw) + (2.0 + math.radians(10.0))) / 2
    assert float(recipe_loss("yaw-l1", est, gt, ones)) == pytest.approx(want, rel=1e-5)
    det = torch.tensor([[False, True]])
    assert float(recipe_loss("yaw-l1", est, gt, det, "detected")) == pytest.approx(2.0 + 0.17453, rel=1e-4)
    with pytest.raises(ValueError, match="valid: paper, mse, yaw-l1"):
        recipe_loss("huber", est, gt, ones)
    assert TrainArgs(loss="yaw-l1").loss == "yaw-l1"


@pytest.mark.parametrize("scenario", ["linear-gaussian", "synthetic-mono"])
def test_fresh_draw_keeps_the_windows_and_the_held_out_tracks(scenario: str) -> None:
    kw: dict[str, object] = {"n_tracks": 60} if scenario == "linear-gaussian" else {"sequences": (0,)}
    a = TrainArgs(scenario=scenario, **kw)  # type: ignore[arg-type]
    ds = training_windows(a)
    train, val = split_by_track(ds, 0.2, 0)
    fresh = fresh_training_windows(a, 1, train)
    again = fresh_training_windows(a, 1, train)
    other = fresh_training_windows(a, 2, train)
    assert fresh.n_windows == train.n_windows
    np.testing.assert_array_equal(fresh.meas, again.meas)  # a pure function of the draw
    assert not np.allclose(np.nan_to_num(fresh.meas), np.nan_to_num(other.meas))
    assert not np.allclose(np.nan_to_num(fresh.meas), np.nan_to_num(train.meas))
    keys = {(s, t) for s, t in zip(val.sequence, val.track, strict=True)}
    assert not keys & {(s, t) for s, t in zip(fresh.sequence, fresh.track, strict=True)}
    if scenario == "linear-gaussian":  # new tracks
        assert not np.allclose(fresh.gt, train.gt)
    else:  # the same tracks measured afresh
        np.testing.assert_array_equal(fresh.gt, train.gt)


def small(tmp: Path, recipe: str, **kw: object) -> TrainArgs:
    fields = {
        "scenario": "linear-gaussian",
        "roles": ("online-v2",),
        "iterations": 12,
        "batch_size": 16,
        "val_every": 4,
        "save_every": 4,
        "out": str(tmp),
        "progress": False,
        "n_tracks": 40,
        "edlkf": TINY,
        **kw,
    }
    return TrainArgs.from_recipe(recipe, **fields)


def test_improved_recipe_trains_records_itself_and_loads_as_edlkf_online_v2(tmp_path: Path) -> None:
    args = small(tmp_path / "imp", "improved", fresh_data=1)
    assert args.lr_schedule == "cosine" and dict(args.edlkf)["init"] == "first"
    run_training(args)
    model, meta = load_edlkf(tmp_path / "imp" / "online-v2")
    cfg = model.config
    assert (cfg.context, cfg.init, cfg.gain, cfg.gain_bound, cfg.hidden) == (
        "causal",
        "first",
        "diagonal",
        1.0,
        8,
    )
    assert meta["training"]["recipe"] == "improved" and meta["training"]["loss"] == "mse"
    agent = make_agent("edlkf-online-v2", checkpoint=str(tmp_path / "imp"))
    ds = build_windows("linear-gaussian", split="subval", n_tracks=10)
    assert np.isfinite(agent.estimate(ds)).all()
    # the paper recipe records nothing new (its checkpoints read as before)
    run_training(small(tmp_path / "pap", "paper", iterations=4))
    _, pmeta = load_edlkf(tmp_path / "pap" / "online-v2")
    assert set(pmeta["training"]) == {"batch_size", "window", "seed"}


def test_select_last_keeps_the_final_weights(tmp_path: Path) -> None:
    run_training(small(tmp_path, "improved", select="last", iterations=10))
    _, meta = load_edlkf(tmp_path / "online-v2")
    assert meta["iteration"] == 10


def test_fresh_data_changes_training_and_same_seed_repeats(tmp_path: Path) -> None:
    def weights(name: str, fresh: int) -> dict[str, torch.Tensor]:
        run_training(replace(small(tmp_path / name, "improved", fresh_data=fresh), iterations=8))
        model, _ = load_edlkf(tmp_path / name / "online-v2")
        return model.state_dict()

    a, b, c = weights("a", 1), weights("b", 1), weights("c", 0)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a if a[k].is_floating_point())


def test_shipped_online_v2_is_within_a_tenth_of_a_db_of_kf_true() -> None:
    """The issue's target on linear-gaussian subval: edlkf-online-v2 (every shipped training seed)
    within 0.1 dB of kf-true's MSE (the MMSE optimum)."""
    ds = scenario_windows("linear-gaussian", "subval", window=20, seed=0)
    kf = make_agent("kf-true", scenario="linear-gaussian", model=ds.model)
    kf_db = summarize(kf.estimate(ds), ds.gt, ds.detected)["mse_db"]
    agent = make_agent("edlkf-online-v2", scenario="linear-gaussian")
    seeds = agent.train_seeds
    assert 0 in seeds
    for s in seeds:
        a = make_agent("edlkf-online-v2", scenario="linear-gaussian", train_seed=s)
        mse = summarize(a.estimate(ds), ds.gt, ds.detected)["mse_db"]
        assert kf_db <= mse <= kf_db + 0.1, (s, mse, kf_db)


# ----------------------------------------------------------------------------- out-of-sample COB
def test_cob_learns_from_a_fresh_draw_no_branch_saw() -> None:
    """``cob_data="fresh"`` (the improved recipe's): the COB's windows are the training tracks
    measured afresh (same ground truth, new detector noise, none of the branches' draws);
    ``"train"`` (the paper's) is the training windows themselves; a file detector has no fresh draw."""
    from train.supervised.cob import COB_DRAW, cob_windows

    assert TrainArgs().cob_data == "train" and RECIPES["improved"]["cob_data"] == "fresh"
    a = TrainArgs(scenario="synthetic-mono", sequences=(0,))
    train, _ = split_by_track(training_windows(a), 0.2, 0)
    assert cob_windows(a, train) is train
    fresh = cob_windows(replace(a, cob_data="fresh"), train)
    np.testing.assert_array_equal(fresh.gt, train.gt)
    assert not np.allclose(np.nan_to_num(fresh.meas), np.nan_to_num(train.meas))
    # not any draw the branches' --fresh-data could have used (one per fresh_data epochs)
    assert COB_DRAW > 10_000
    np.testing.assert_array_equal(fresh.meas, fresh_training_windows(a, COB_DRAW, train).meas)
    with pytest.raises(ValueError, match="no fresh draw"):
        cob_windows(TrainArgs(scenario="kitti-pointrcnn", cob_data="fresh"), train)
    with pytest.raises(ValueError, match="unknown cob_data"):
        TrainArgs(cob_data="oof")


def test_cob_data_fresh_trains_and_records_itself(tmp_path: Path) -> None:
    from agents.deepkalpose import load_cob
    from train.cli import build_parser
    from train.supervised_cli import args_from_namespace

    base = ["train", "--scenario", "linear-gaussian", "--roles", "forward,backward,cob"]
    assert args_from_namespace(build_parser().parse_args(base)).cob_data == "train"
    assert args_from_namespace(build_parser().parse_args([*base, "--cob-data", "fresh"])).cob_data == "fresh"
    assert args_from_namespace(build_parser().parse_args([*base, "--recipe", "improved"])).cob_data == "fresh"
    args = replace(
        small(tmp_path, "paper", iterations=4),
        roles=("forward", "backward", "cob"),
        cob_iterations=8,
        cob_data="fresh",
    )
    summary = run_training(args)
    assert summary["roles"]["cob"]["cob_data"] == "fresh"
    _, meta = load_cob(tmp_path / "cob")
    assert meta["training"]["cob_data"] == "fresh"
    agent = make_agent("deepkalpose-learned-cob", checkpoint=str(tmp_path))
    ds = build_windows("linear-gaussian", split="subval", n_tracks=10)
    assert np.isfinite(agent.estimate(ds)).all()
