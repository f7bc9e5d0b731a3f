"""``kalpose compare``: JSON schema, same windows for every agent, clear errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from kalpose_env.metrics import DEPTH_BINS, METRIC_KEYS, OCCLUSION_LEVELS
from train.cli import main


def test_compare_writes_schema(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r.json"
    rc = main(
        ["compare", "--scenario", "linear-gaussian", "--agents", "raw", "--windows", "50", "--json", str(out)]
    )
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| raw |" in printed and "ARED %" in printed
    res = json.loads(out.read_text())
    assert set(res) == {"scenario", "protocol", "split", "n_windows", "detector_seeds", "intervals", "agents"}
    assert res["scenario"] == "linear-gaussian" and res["n_windows"] == 50
    raw = res["agents"]["raw"]
    for key in METRIC_KEYS:
        assert key in raw
    assert raw["n_frames"] == 50 * 20
    assert set(raw["by_depth"]) == set(DEPTH_BINS)
    assert set(raw["by_occlusion"]) == set(OCCLUSION_LEVELS)
    for key in METRIC_KEYS:
        assert key in raw["by_depth"]["0-40m"]


def test_compare_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", "--scenario", "nope"]) == 2
    assert "valid: synthetic-mono" in capsys.readouterr().err.replace("\n", " ")
    assert main(["compare", "--scenario", "linear-gaussian", "--agents", "raw,zzz"]) == 2
    assert "valid agents" in capsys.readouterr().err
    assert main(["compare", "--scenario", "kitti-file", "--agents", "raw"]) == 2
    assert "--detections" in capsys.readouterr().err
    assert main(["compare", "--scenario", "linear-gaussian", "--protocol", "x"]) == 2


def test_compare_out_runs_each_agent_once_and_prints_the_report_table(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """``compare --out`` printed training seed 0's numbers but wrote mean ± std to results.md, and ran
    every agent twice. Now: one run, and the console table is results.md's Table 2."""
    from collections import Counter

    import train.agent_runs
    import train.evaluate
    import train.report
    from agents import make_agent

    calls: Counter[str] = Counter()

    def counting(name: str, **kw: object) -> object:
        calls[name] += 1
        return make_agent(name, **kw)  # type: ignore[arg-type]

    for module in (train.evaluate, train.report, train.agent_runs):
        monkeypatch.setattr(module, "make_agent", counting)
    out, js = tmp_path / "rep", tmp_path / "r.json"
    argv = ["compare", "--scenario", "linear-gaussian", "--agents", "raw,kf-cv", "--windows", "30"]
    assert main([*argv, "--out", str(out), "--no-figures", "--json", str(js)]) == 0
    assert calls == {"raw": 1, "kf-cv": 1}
    printed = capsys.readouterr().out
    md = (out / "results.md").read_text()
    table = (
        md.split("## Table 2 — all agents, detected frames (paper protocol)\n\n")[1].split("\n## ")[0].strip()
    )
    assert table.count("\n") >= 3 and table in printed
    full = json.loads((out / "results.json").read_text())
    res = json.loads(js.read_text())
    assert res["protocol"] == "detected" and res["n_windows"] == 30
    for name in ("raw", "kf-cv"):
        assert res["agents"][name]["ared_pct"] == full["protocols"]["detected"][name]["ared_pct"]
        assert f"{res['agents'][name]['ared_pct']:.2f}" in printed


def test_compare_bad_sequences_and_true_model_agent_fail_cleanly(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["compare", "--scenario", "synthetic-mono", "--sequences", "99", "--agents", "raw"]) == 2
    err = " ".join(capsys.readouterr().err.split())  # however the console wraps it
    assert "no sequence 99 in the synthetic source (valid indices: 0 … 20)" in err
    assert main(["compare", "--scenario", "synthetic-mono", "--agents", "kf-true", "--windows", "10"]) == 2
    assert "only the linear-gaussian scenario has one" in " ".join(capsys.readouterr().err.split())
