"""Unsupervised noise fitting: fit a smoother to a detector from its detection files alone.

* :mod:`agents.selffit.data` — result files → linked tracks → fitting chunks (yaw cleaned);
* :mod:`agents.selffit.likelihood` — the per-axis marginal likelihood (torch, exact gradients);
* :mod:`agents.selffit.fit` — :func:`self_fit`: maximum likelihood, the tail E-step, the safety
  rule, what is not identifiable (its docstring);
* :mod:`agents.selffit.fingerprint` — the fit's fingerprint and :func:`check_fingerprint`;
* :mod:`agents.selffit.agent` — :class:`SelfFitAgent`, the smoothers that run with a fit;
* :mod:`agents.selffit.store` — ``RUN/`` on disk, written atomically;
* :func:`self_fit_files` — what ``kalpose smooth`` calls: files (or tracks) in, ``(fit, summary line)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agents.selffit.agent import SelfFitAgent
from agents.selffit.data import FitData, choose_link, fit_data, link_directory, tracks_fit_data
from agents.selffit.fingerprint import check_fingerprint, fingerprint
from agents.selffit.fit import SelfFit, self_fit
from agents.selffit.store import read_fit, write_fit
from kalpose_env.linking import LinkedTrack


def self_fit_files(
    source: str | Path | Sequence[LinkedTrack],
    *,
    link: str = "auto",
    sequences: Sequence[int] | None = None,
    scores: npt.NDArray[np.float64] | None = None,
) -> tuple[SelfFit, str]:
    """Fit on a detections folder (linked as ``kalpose smooth`` links it; ``link="auto"``: the gates
    from the data, :func:`choose_link`) or on already linked tracks; returns the fit and its one-line
    summary."""
    if isinstance(source, (str, Path)):
        gates = choose_link(source, sequences) if link == "auto" else link
        tracks, sc = link_directory(source, gates, sequences)
        fit = self_fit(tracks_fit_data(tracks, sc))
        fit = SelfFit(**{**fit.__dict__, "info": {**fit.info, "link": gates}})
    else:
        fit = self_fit(tracks_fit_data(list(source), scores))
    return fit, fit.summary()


__all__ = [
    "FitData",
    "SelfFit",
    "SelfFitAgent",
    "check_fingerprint",
    "choose_link",
    "fingerprint",
    "fit_data",
    "link_directory",
    "read_fit",
    "self_fit",
    "self_fit_files",
    "tracks_fit_data",
    "write_fit",
]
