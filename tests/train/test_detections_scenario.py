"""Real detection files end to end (issue #14): the ``kitti-pointrcnn`` scenario and its splits,
``compare --detections`` on another directory, ``fit-kf --detections --out RUN``,
``compare / debug --weights RUN``, and the clear errors (exit 2) for detections-directory mistakes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents import make_agent
from kalpose_env.metrics import evaluate
from kalpose_env.paths import data_path
from kalpose_env.scenarios import (
    POINTRCNN_HELDOUT,
    POINTRCNN_TRAIN,
    SCENARIOS,
    SUBVAL_SEQUENCES,
    scenario_sequences,
)
from kalpose_env.windows import build_windows, scenario_windows
from train.cli import main

POINTRCNN = data_path("detections", "pointrcnn")


def labels_as_results(kitti_root: Path, out: Path, sequences: list[int], shift: float = 0.0) -> Path:
    """Write the Car labels of ``sequences`` as KITTI tracking result files (score 1, track id
    kept, ``shift`` metres added to x): perfect detections, or detections displaced by ``shift``."""
    out.mkdir(parents=True, exist_ok=True)
    for seq in sequences:
        rows = []
        for line in (kitti_root / "label_02" / f"{seq:04d}.txt").read_text().splitlines():
            f = line.split()
            if len(f) == 17 and f[2] == "Car":
                f[13] = f"{float(f[13]) + shift:.6f}"
                rows.append(" ".join([*f, "1.0"]))
        (out / f"{seq:04d}.txt").write_text("\n".join(rows) + "\n")
    return out


def test_pointrcnn_scenario_splits_and_default_directory() -> None:
    sc = SCENARIOS["kitti-pointrcnn"]
    assert (sc.source, sc.detector, sc.split) == ("kitti", "file", "heldout")
    assert sc.default_detections() == POINTRCNN.resolve()
    assert scenario_sequences("kitti-pointrcnn") == list(POINTRCNN_HELDOUT) == [5, 7, 10, 19]
    train = scenario_sequences("kitti-pointrcnn", "subtrain")
    assert train == list(POINTRCNN_TRAIN) and len(train) == 9 and not set(train) & set(POINTRCNN_HELDOUT)
    assert sorted(train + list(POINTRCNN_HELDOUT)) == sorted(int(p.stem) for p in POINTRCNN.glob("*.txt"))
    assert scenario_sequences("kitti-pointrcnn", "subval") == list(SUBVAL_SEQUENCES)
    with pytest.raises(ValueError, match="valid splits: subtrain, heldout, all, subval"):
        scenario_sequences("kitti-pointrcnn", "nope")
    held = scenario_windows("kitti-pointrcnn")
    assert sorted(set(held.sequence.tolist())) == [5, 7, 10, 19]
    # the same windows as the kitti-file scenario given the directory and the sequences
    same = scenario_windows("kitti-file", "all", detections=POINTRCNN, sequences=[5, 7, 10, 19])
    np.testing.assert_array_equal(held.meas, same.meas)
    np.testing.assert_array_equal(held.detected, same.detected)
    tr = scenario_windows("kitti-pointrcnn", "subtrain")
    assert set(tr.sequence.tolist()) <= set(POINTRCNN_TRAIN)  # 0017 has no labelled car
    assert 0.85 < tr.detected.mean() < 0.95 and 0.95 < held.detected.mean() < 1.0


def test_compare_scores_shipped_fits_on_another_directory(
    kitti_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--detections OTHER --split subval: windows from OTHER (which holds no training file), the
    shipped kitti-pointrcnn fits; labels written as detections score ARED 0 for raw."""
    other = labels_as_results(kitti_root, tmp_path / "other", list(SUBVAL_SEQUENCES))
    js = tmp_path / "r.json"
    argv = ["compare", "--scenario", "kitti-pointrcnn", "--detections", str(other), "--split", "subval"]
    assert main([*argv, "--agents", "raw,kf-cv-tuned", "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert res["split"] == "subval"
    ds = build_windows("kitti", "file", split="subval", detections=other)
    assert res["n_windows"] == ds.n_windows and ds.detected.all()
    assert res["agents"]["raw"]["ared_pct"] == 0.0 and res["agents"]["raw"]["mederr_deg"] == 0.0
    agent = make_agent("kf-cv-tuned", scenario="kitti-pointrcnn")  # the shipped fit, no train windows
    want = evaluate(agent.estimate(ds), ds.gt, ds.detected, ds.depth, ds.occlusion, "detected")
    assert res["agents"]["kf-cv-tuned"]["ared_pct"] == pytest.approx(want["ared_pct"], rel=1e-12)
    ared = want["ared_pct"]
    assert isinstance(ared, float) and 0.0 < ared < 0.5


def test_detections_directory_errors(
    kitti_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["compare", "--scenario", "kitti-file", "--detections", str(empty)]) == 2
    assert "no KITTI tracking result files (NNNN.txt)" in capsys.readouterr().err.replace("\n", "")
    # the pointrcnn files are the subtrain ones: kitti-file's default split subval has none
    assert main(["compare", "--scenario", "kitti-file", "--detections", str(POINTRCNN)]) == 2
    err = capsys.readouterr().err.replace("\n", "")
    assert "no result file in" in err and "0001, 0004, 0011" in err and "(it has 0000.txt" in err
    assert main(["compare", "--scenario", "kitti-pointrcnn", "--split", "subval"]) == 2
    assert "for sequence(s) 0001" in capsys.readouterr().err.replace("\n", "")
    # files of the right sequences whose detections match no labelled car (100 m off in x)
    far = labels_as_results(kitti_root, tmp_path / "far", [4], shift=100.0)
    assert main(["compare", "--scenario", "kitti-file", "--detections", str(far), "--sequences", "4"]) == 2
    assert "matched a ground-truth car" in capsys.readouterr().err.replace("\n", "")
    fit = ["fit-kf", "kitti-file", "--detections", str(far), "--sequences", "4", "--out", str(tmp_path / "r")]
    assert main(fit) == 2
    assert "matched a ground-truth car" in capsys.readouterr().err.replace("\n", "")
    assert not (tmp_path / "r" / "kf_tuned.json").exists()


def test_fit_kf_out_run_and_compare_debug_weights(
    kitti_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    fit = ["fit-kf", "kitti-file", "--detections", str(POINTRCNN), "--sequences", "0", "2"]
    assert main([*fit, "--out", str(run), "--max-windows", "300", "--maxiter", "15"]) == 0
    assert f"stored the kitti-file fits in {run / 'kf_tuned.json'}" in capsys.readouterr().out
    from agents.kalman.params import read_params

    entry = read_params(run / "kf_tuned.json")["entries"]["kitti-file"]["cv"]
    assert set(entry) == {"ml", "paper-kf", "paper-rts"} and entry["ml"]["n_windows"] == 300
    js = tmp_path / "r.json"
    cmp = ["compare", "--scenario", "kitti-file", "--detections", str(POINTRCNN), "--sequences", "5"]
    assert main([*cmp, "--agents", "rts-cv-tuned", "--weights", str(run), "--json", str(js)]) == 0
    got = json.loads(js.read_text())["agents"]["rts-cv-tuned"]
    ds = scenario_windows("kitti-file", "all", detections=POINTRCNN, sequences=[5])
    agent = make_agent("rts-cv-tuned", scenario="kitti-file", params_path=run / "kf_tuned.json")
    want = evaluate(agent.estimate(ds), ds.gt, ds.detected, ds.depth, ds.occlusion, "detected")
    assert got["ared_pct"] == pytest.approx(want["ared_pct"], rel=1e-12)
    # the shipped kitti-pointrcnn fits are another noise: a different score
    shipped = make_agent("rts-cv-tuned", scenario="kitti-pointrcnn")
    other = evaluate(shipped.estimate(ds), ds.gt, ds.detected, ds.depth, ds.occlusion, "detected")
    assert other["ared_pct"] != pytest.approx(want["ared_pct"], rel=1e-6)
    dbg = ["debug", "--scenario", "kitti-file", "--detections", str(POINTRCNN), "--split", "subtrain"]
    assert main([*dbg, "--agent", "rts-cv-tuned", "--weights", str(run), "--window", "3"]) == 0
    assert "rts-cv-tuned on window 3: kitti sequence" in capsys.readouterr().out
    # a run without a fit of the scenario, a missing run, a run without the learned weights
    pr = ["compare", "--scenario", "kitti-pointrcnn", "--agents", "kf-cv-tuned", "--windows", "20"]
    assert main([*pr, "--weights", str(run)]) == 2
    assert "holds KF fits of kitti-file, not of 'kitti-pointrcnn'" in capsys.readouterr().err.replace(
        "\n", ""
    )
    assert main([*pr, "--weights", str(tmp_path / "nope")]) == 2
    assert "--weights run directory not found" in capsys.readouterr().err.replace("\n", "")
    assert main([*cmp, "--agents", "edlkf-forward", "--weights", str(run)]) == 2
    err = capsys.readouterr().err.replace("\n", "")
    assert "no checkpoint for 'forward'" in err and "kalpose train" in err


def test_shipped_pointrcnn_learned_agents_load() -> None:
    """make_agent(name, scenario="kitti-pointrcnn") loads the shipped seed-0 networks trained on
    the scenario's own subtrain (recorded in their metadata) and their training logs."""
    from agents.deepkalpose import WEIGHTS_DIR
    from agents.edlkf import load_edlkf

    ds = scenario_windows("kitti-pointrcnn").spread(20)
    for name in ("edlkf-forward", "edlkf-backward", "deepkalpose", "deepkalpose-learned-cob"):
        agent = make_agent(name, scenario="kitti-pointrcnn")
        assert agent.train_seeds == [0]
        assert np.isfinite(agent.estimate(ds)).all()
    for role in ("forward", "backward"):
        _, meta = load_edlkf(WEIGHTS_DIR / f"kitti-pointrcnn_{role}")
        assert meta["scenario"] == "kitti-pointrcnn" and meta["training"]["seed"] == 0
