"""Unsupervised noise fitting: fit a smoother to a detector from its detection files alone.

* :mod:`agents.selffit.data` — result files → linked tracks → fitting chunks (yaw cleaned);
* :mod:`agents.selffit.likelihood` — the per-axis marginal likelihood (torch, exact gradients);
* :mod:`agents.selffit.fit` — :func:`self_fit`: maximum likelihood, the tail E-step, the safety
  rule, what is not identifiable (its docstring);
* :mod:`agents.selffit.fingerprint` — the fit's fingerprint and :func:`check_fingerprint`;
* :mod:`agents.selffit.agent` — :class:`SelfFitAgent`, the smoothers that run with a fit;
* :mod:`agents.selffit.store` — ``RUN/`` on disk, written atomically;
* :mod:`agents.selffit.files` — :func:`self_fit_files`, what ``kalpose smooth`` calls: files (or
  tracks) in, ``(fit, summary line)``.

The names below are loaded when first used (PEP 562): importing one light submodule
(``agents.selffit.data``, which ``kalpose smooth --link auto`` reads) does not import torch, which
the likelihood and the fit need.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from agents.selffit.agent import SelfFitAgent
    from agents.selffit.data import FitData, choose_link, fit_data, link_directory, tracks_fit_data
    from agents.selffit.files import self_fit_files
    from agents.selffit.fingerprint import check_fingerprint, fingerprint
    from agents.selffit.fit import SelfFit, self_fit
    from agents.selffit.store import read_fit, write_fit

#: Each public name and the submodule that defines it.
_WHERE: dict[str, str] = {
    "SelfFitAgent": "agent",
    "FitData": "data",
    "choose_link": "data",
    "fit_data": "data",
    "link_directory": "data",
    "tracks_fit_data": "data",
    "self_fit_files": "files",
    "check_fingerprint": "fingerprint",
    "fingerprint": "fingerprint",
    "SelfFit": "fit",
    "self_fit": "fit",
    "read_fit": "store",
    "write_fit": "store",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(f"agents.selffit.{_WHERE[name]}"), name)
    raise AttributeError(f"module 'agents.selffit' has no attribute {name!r}")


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
