"""What ``kalpose smooth`` and ``kalpose fit`` call: result files (or linked tracks) in, a fit out."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from agents.selffit.data import choose_link, link_directory, tracks_fit_data
from agents.selffit.fit import SelfFit, self_fit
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
