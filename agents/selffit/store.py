"""A self-fit on disk: ``RUN/selffit.json`` and ``RUN/kf_tuned.json``, the folder written atomically.

``kalpose fit --out RUN`` writes (:func:`write_fit`):

* ``selffit.json`` — the whole :class:`~agents.selffit.fit.SelfFit` (parameters, tail, raw axes,
  held-out gains, counts, fingerprint), with the command's ``provenance`` (detections folder,
  link gates, sequences);
* ``kf_tuned.json`` — the plain white-noise model as a ``kf-fits`` artefact
  (:mod:`agents.kalman.params`) under the pseudo-scenario :data:`SCENARIO_KEY`, objectives ``ml``,
  ``paper-kf`` and ``paper-rts`` all the same unsupervised values, so that ``rts-cv-tuned``
  loads it (``make_agent("rts-cv-tuned", scenario="self-fit", params_path="RUN/kf_tuned.json")``).

The files are written into a sibling temporary folder that is then renamed to ``RUN`` (an existing
``RUN`` is moved aside first and removed after), so a reader never sees half a fit.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any, Final

from agents.kalman.params import FitResult, store_fit
from agents.selffit.agent import PLAIN_SETTINGS
from agents.selffit.fit import SelfFit
from kalpose_env.atomic import atomic_write_json

FIT_FILE: Final[str] = "selffit.json"
PARAMS_FILE: Final[str] = "kf_tuned.json"
SCENARIO_KEY: Final[str] = "self-fit"
FORMAT: Final[str] = "kalpose-selffit"
FORMAT_VERSION: Final[int] = 1


def write_fit(run: str | os.PathLike[str], fit: SelfFit, provenance: dict[str, Any] | None = None) -> Path:
    """Write ``fit`` to the folder ``run`` atomically (module docstring); returns the folder."""
    out = Path(run)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "provenance": provenance or {},
        **fit.to_dict(),
    }
    atomic_write_json(tmp / FIT_FILE, doc)
    res = FitResult(
        noise=fit.plain_noise(),
        settings=PLAIN_SETTINGS,
        objective="ml",
        value=float(-sum(fit.info.get("loglik_white", [0.0]))),
        n_eval=0,
        n_windows=int(fit.info.get("n_chunks", 0)),
        window=0,
        wall_s=fit.info.get("seconds"),
    )
    for obj in ("ml", "paper-kf", "paper-rts"):
        store_fit(
            SCENARIO_KEY, replace_objective(res, obj), split="unsupervised", seed=0, path=tmp / PARAMS_FILE
        )
    old = out.parent / f".{out.name}.old-{os.getpid()}"
    if out.exists():
        if not out.is_dir():
            shutil.rmtree(tmp)
            raise FileExistsError(f"--out {out} exists and is not a folder")
        out.rename(old)
    tmp.rename(out)
    if old.exists():
        shutil.rmtree(old)
    return out


def replace_objective(res: FitResult, objective: str) -> FitResult:
    from dataclasses import replace

    return replace(res, objective=objective)


def read_fit(run: str | os.PathLike[str]) -> SelfFit:
    """The fit stored in the folder ``run`` (or the ``selffit.json`` file itself).

    Raises:
        FileNotFoundError: no ``selffit.json`` there.  ValueError: the file is not a self-fit.
    """
    p = Path(run)
    path = p / FIT_FILE if p.is_dir() else p
    if not path.is_file():
        raise FileNotFoundError(f"no self-fit at {p} (expected {FIT_FILE}, written by kalpose fit --out RUN)")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise ValueError(f"{path}: not a self-fit file (format {FORMAT!r} expected)")
    return SelfFit.from_dict(doc, source=str(path))
