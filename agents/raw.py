"""The ``raw`` agent: returns the detector's measurement (the baseline every filter must beat).

Missed (or non-finite) frames get the paper's mean substitution: the mean of the window's valid measurements
(of the visible part of the window when stepping with causal context).
"""

from __future__ import annotations

from typing import Any

from agents.base import Agent, BoolArray, FloatArray, register_agent
from agents.inputs import check_windows
from kalpose_env.windows import mean_substitute


class RawAgent(Agent):
    """``x̂_k = z_k`` if detected, else the mean of the window's detected ``z``."""

    name = "raw"

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        return mean_substitute(*check_windows(meas, detected))


def _make_raw(**_: Any) -> Agent:
    return RawAgent()


register_agent("raw", _make_raw)
