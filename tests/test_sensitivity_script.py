"""benchmarks/sensitivity.py without its fits: the detector family (one field changed per setting,
the tail persistences it states), that ``detector_kwargs`` reach the detector (same tracks, other
errors), the worst-case choice and the paper table, on hand-made rows."""

from __future__ import annotations

import importlib.util
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from kalpose_env.detectors import MonoDetector
from kalpose_env.score_calibration import assumed_values

ROOT = Path(__file__).resolve().parent.parent


def _module() -> Any:  # benchmarks/ is not a package
    spec = importlib.util.spec_from_file_location("sensitivity", ROOT / "benchmarks" / "sensitivity.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, mod)  # its dataclass resolves its annotations there
    spec.loader.exec_module(sys.modules[spec.name])
    return sys.modules[spec.name]


def test_every_setting_changes_one_field_of_the_default_detector() -> None:
    mod = _module()
    default = MonoDetector()
    for name, setting in mod.SETTINGS.items():
        det = setting.detector()
        changed = [f.name for f in fields(det) if getattr(det, f.name) != getattr(default, f.name)]
        assert len(changed) <= 1, (name, changed)
        assert changed == [k for k, v in setting.kwargs.items() if getattr(default, k) != v], name
    assert mod.SETTINGS["rho0.7"].kwargs == {}  # the default: exactly the scenario's windows


def test_tail_persistences_are_the_stated_ones() -> None:
    mod = _module()
    tail = {n: assumed_values(s.detector())["tail_persistence"] for n, s in mod.SETTINGS.items()}
    assert tail["rho0.7"] == pytest.approx(0.7 + 0.3 * 0.07)
    assert tail["tail-low"] == pytest.approx(0.07)
    assert tail["tail-high"] == pytest.approx(mod.TAIL_HIGH, abs=1e-4)
    assert mod.SETTINGS["tail-high"].detector().error_correlation == 0.7


def test_detector_kwargs_reach_the_detector() -> None:
    mod = _module()
    base = mod.windows(mod.SETTINGS["rho0.7"], "subval")
    white = mod.windows(mod.SETTINGS["rho0"], "subval")
    assert np.array_equal(base.gt, white.gt)
    assert np.array_equal(base.detected, white.detected)  # the detection chain is not ρ's
    assert not np.allclose(base.meas[base.detected], white.meas[white.detected])


def _res(ared: dict[str, dict[str, float]]) -> dict[str, dict[str, Any]]:
    """Settings → rows with the given ARED per agent (the other metrics fixed)."""
    out = {}
    for s, per_agent in ared.items():
        rows = {}
        for a, v in per_agent.items():
            rows[a] = {
                "ared_pct": v,
                "ared_x_raw": v / per_agent["raw"],
                "ared_x_kf": v / per_agent["kf-cv-tuned"],
                "acc_gain": 1.0,
            }
        out[s] = {"label": s, "rows": rows}
    return out


def test_worst_case_is_the_minimax_agent() -> None:
    mod = _module()
    a = dict.fromkeys(mod.AGENTS, 3.0)
    # hybrid-rts best at rho0.7 but worst of all at rho0.9; rts-robust-tuned never above 2.6
    res = _res(
        {
            "rho0.7": a | {"raw": 4.0, "rts-robust-tuned": 2.5, "hybrid-rts": 2.4},
            "rho0.9": a | {"raw": 6.0, "rts-robust-tuned": 2.6, "hybrid-rts": 5.0},
        }
    )
    w = mod.worst_case(res)
    assert w["best_worst_ared"] == "rts-robust-tuned"
    assert w["per_agent"]["hybrid-rts"]["ared_pct"] == [5.0, "rho0.9"]
    # as a ratio to raw: rts-robust-tuned 2.5/4 = 0.625 at rho0.7 is its worst (2.6/6 = 0.43)
    assert w["per_agent"]["rts-robust-tuned"]["ared_x_raw"] == [pytest.approx(0.625), "rho0.7"]
    assert w["best_worst_ratio"] == "rts-robust-tuned"


def test_paper_table_sets_deepkalpose_beside_the_paper() -> None:
    mod = _module()
    a = dict.fromkeys(mod.AGENTS, 3.0)
    res = _res({"rho0": a | {"raw": 4.0, "deepkalpose": 3.0, "kf-cv-tuned": 3.75}})
    text = mod.paper_table(res)
    assert "| 0.73 | 0.79 | +4.5 |" in text
    assert "| here, rho0 | 0.750 | 0.800 | +1.00 |" in text
    assert mod.paper_table(_res({"rho0.9": a})) is None
