"""The ``raw`` agent: returns the detector's measurement (the baseline every filter must beat).

Missed (or non-finite) frames get the paper's mean substitution: the mean of the window's valid measurements
(of the visible part of the window when stepping with causal context).
"""

from __future__ import annotations

from typing import Any

from agents.base import Agent, BoolArray, FloatArray, check_measurements, register_agent
from kalpose_env.windows import mean_substitute


class RawAgent(Agent):
    """``x̂_k = z_k`` if detected, else the mean of the window's detected ``z``."""

    name = "raw"

    def estimate_arrays(self, meas: FloatArray, detected: BoolArray) -> FloatArray:
        return mean_substitute(*check_measurements(meas, detected))


def _make_raw(**_: Any) -> Agent:
    return RawAgent()


register_agent("raw", _make_raw)
