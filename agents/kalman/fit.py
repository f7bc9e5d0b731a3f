"""Noise fitting for the model-based KF / RTS on training windows, and the stored fitted values.

Two objectives over the log noise scales θ = log([q_std, r_std, (r_depth), init_vel_std]):

* ``"ml"`` — maximum likelihood: maximise the summed innovation log-likelihood
  ``Σ_k ℓ_k`` of the filter (a direct search, L-BFGS-B with finite-difference gradients). The
  first valid measurement of a track initialises it, so this is the likelihood of the rest of
  the track given it (exact for a diffuse position prior).
* ``"paper-kf"`` / ``"paper-rts"`` — minimise the mean paper loss (``metrics.paper_loss``:
  ``|Δx|+|Δy|+|Δz|+1−cos Δyaw``) of the filter / smoother output against ground truth over the
  detected frames (Nelder–Mead, started from the ML solution, r_std held at the ML value:
  the estimates depend only on the noise ratios per axis).

Stored values live in ``agents/params/kf_tuned.json``::

    {"format": 1, "entries": {SCENARIO: {MODEL: {OBJECTIVE: {"noise": {...}, "settings": {...},
                                                           "value": float, "n_windows": int,
                                                           "split": "subtrain", "seed": int}}}}}

Regenerate with ``python -m agents.kalman linear-gaussian --models cv ca`` (or
:func:`fit_and_store`); files are written atomically (temp file + ``os.replace``).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
from scipy import optimize

from agents.kalman.core import FlipMode, KFSpec, kf_filter
from agents.kalman.models import KFNoise, MotionModel, make_spec
from kalpose_env.geometry import POSE_DIM
from kalpose_env.metrics import paper_loss

FloatArray = npt.NDArray[np.float64]
PARAMS_DIR: Final[Path] = Path(__file__).resolve().parent.parent / "params"
PARAMS_PATH: Final[Path] = PARAMS_DIR / "kf_tuned.json"
OBJECTIVES: Final[tuple[str, ...]] = ("ml", "paper-kf", "paper-rts")
FORMAT: Final[int] = 1
_LOG_LO, _LOG_HI = np.log(1e-5), np.log(1e3)


@dataclass(frozen=True)
class FitSettings:
    """The non-fitted choices a fit was made with (stored next to the noise values)."""

    model: str = "cv"
    yaw_order: int = 0
    depth_dependent: bool = False
    wrap_yaw: bool = False
    heading_flip: bool = False
    flip_mode: FlipMode = "prediction"

    def motion(self) -> MotionModel:
        return MotionModel.named(self.model, self.yaw_order)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FitSettings:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


@dataclass(frozen=True)
class FitResult:
    """A fitted :class:`KFNoise` with the objective value reached and evaluations used."""

    noise: KFNoise
    settings: FitSettings
    objective: str
    value: float
    n_eval: int
    n_windows: int
    window: int = 20
    """Frames per window T of the fitting windows."""
    wall_s: float | None = None
    """Seconds the fit took (for a paper objective started without ``init``: with its ML fit)."""
    maxiter: int | None = None
    """The optimiser iteration budget it ran with (reproducing a fit needs the same)."""


def _n_vel(settings: FitSettings) -> int:
    return 3 if settings.yaw_order == 0 else POSE_DIM


def noise_to_theta(noise: KFNoise, settings: FitSettings, *, fit_r: bool = True) -> FloatArray:
    """Log of the free noise scales (q_std, [r_std], [r_depth], init_vel_std).

    ``fit_r=False`` keeps r_std fixed: the estimates (means) of a filter are invariant under
    scaling Q, R and the initial covariance of one axis together, so a loss on the estimates
    alone (the paper loss) identifies only their ratios; fixing r_std at the ML value removes
    that redundant direction per axis.
    """
    parts = [noise.q_std] + ([noise.r_std] if fit_r else [])
    if settings.depth_dependent:
        parts.append(tuple(max(b, 1e-4) for b in noise.r_depth))
    parts.append(noise.init_vel_std[: _n_vel(settings)])
    return np.log(np.concatenate([np.asarray(p, dtype=np.float64) for p in parts]))


def theta_to_noise(theta: FloatArray, settings: FitSettings, base: KFNoise, *, fit_r: bool = True) -> KFNoise:
    """Inverse of :func:`noise_to_theta` (the rest taken from ``base``)."""
    v = np.exp(np.clip(theta, _LOG_LO, _LOG_HI))
    q = v[:4]
    r, i = (v[4:8], 8) if fit_r else (np.asarray(base.r_std), 4)
    rd = base.r_depth
    if settings.depth_dependent:
        rd = tuple(v[i : i + 4])
        i += 4
    nv = _n_vel(settings)
    vel = (*v[i : i + nv], *base.init_vel_std[nv:])
    return KFNoise(
        q_std=tuple(q),
        r_std=tuple(r),
        r_depth=rd if settings.depth_dependent else (0.0,) * POSE_DIM,
        init_vel_std=tuple(vel),
        init_acc_std=base.init_acc_std,
    )


def spec_for(noise: KFNoise, settings: FitSettings) -> KFSpec:
    """The filter spec of ``noise`` under ``settings`` (motion model, wrap / flip / depth options)."""
    return make_spec(
        settings.motion(),
        noise,
        wrap_yaw=settings.wrap_yaw,
        heading_flip=settings.heading_flip,
        flip_mode=settings.flip_mode,
        depth_dependent=settings.depth_dependent,
    )


def negative_loglik(
    noise: KFNoise, settings: FitSettings, meas: FloatArray, detected: npt.NDArray[np.bool_]
) -> float:
    """Mean negative innovation log-likelihood per updated frame."""
    r = kf_filter(meas, detected, spec_for(noise, settings))
    n = max(int(r.updated.sum()), 1)
    return float(-r.loglik.sum() / n)


def mean_paper_loss(
    noise: KFNoise,
    settings: FitSettings,
    meas: FloatArray,
    detected: npt.NDArray[np.bool_],
    gt: FloatArray,
    *,
    smoother: bool,
    mask: npt.NDArray[np.bool_] | None = None,
) -> float:
    """Mean paper loss of the filter (or smoother) output over ``mask`` (default: detected)."""
    from agents.kalman.agent import KalmanAgent

    agent = KalmanAgent(spec_for(noise, settings), smoother=smoother)
    est = agent.estimate_arrays(meas, detected)
    loss = paper_loss(est, gt)
    sel = np.asarray(detected, dtype=bool) if mask is None else mask
    return float(loss[sel].mean()) if sel.any() else float(loss.mean())


def fit_noise(
    meas: npt.ArrayLike,
    detected: npt.ArrayLike,
    gt: npt.ArrayLike | None,
    settings: FitSettings,
    *,
    objective: str = "ml",
    init: KFNoise | None = None,
    maxiter: int = 200,
) -> FitResult:
    """Fit the noise scales of a model-based KF on training windows.

    Args:
        meas, detected, gt: training windows (N, T, 4), (N, T), (N, T, 4) (gt unused by "ml").
        settings: model and angle options (:class:`FitSettings`).
        objective: ``"ml"``, ``"paper-kf"`` or ``"paper-rts"`` (module docstring).
        init: starting noise (default: the generic defaults; paper objectives start from an ML
            fit when not given).
        maxiter: optimiser iterations.
    """
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; valid: {', '.join(OBJECTIVES)}")
    t0 = time.perf_counter()
    z = np.asarray(meas, dtype=np.float64)
    det = np.asarray(detected, dtype=bool)
    from agents.kalman.models import FIXED_NOISE, MONO_NOISE

    base = init or (MONO_NOISE if settings.depth_dependent else FIXED_NOISE)
    if objective == "ml":

        def f(theta: FloatArray) -> float:
            return negative_loglik(theta_to_noise(theta, settings, base), settings, z, det)

        th0 = noise_to_theta(base, settings)
        res = optimize.minimize(
            f,
            th0,
            method="L-BFGS-B",
            bounds=[(_LOG_LO, _LOG_HI)] * len(th0),
            options={"maxiter": maxiter, "eps": 1e-5},
        )
    else:
        if gt is None:
            raise ValueError(f"objective {objective!r} needs the ground truth gt")
        g = np.asarray(gt, dtype=np.float64)
        if init is None:
            base = fit_noise(z, det, None, settings, objective="ml", maxiter=maxiter).noise
        smoother = objective == "paper-rts"

        def f(theta: FloatArray) -> float:
            noise = theta_to_noise(theta, settings, base, fit_r=False)
            return mean_paper_loss(noise, settings, z, det, g, smoother=smoother)

        th0 = noise_to_theta(base, settings, fit_r=False)
        res = optimize.minimize(
            f,
            th0,
            method="Nelder-Mead",
            options={"maxiter": maxiter * 4, "xatol": 1e-3, "fatol": 1e-7, "adaptive": True},
        )
    noise = theta_to_noise(np.asarray(res.x), settings, base, fit_r=objective == "ml")
    wall = time.perf_counter() - t0
    return FitResult(
        noise, settings, objective, float(res.fun), int(res.nfev), len(z), z.shape[1], wall, maxiter
    )


# --------------------------------------------------------------------------------------------
# storage
# --------------------------------------------------------------------------------------------


def read_params(path: str | os.PathLike[str] = PARAMS_PATH) -> dict[str, Any]:
    """The stored fits (empty structure if the file does not exist)."""
    p = Path(path)
    if not p.exists():
        return {"format": FORMAT, "entries": {}}
    with p.open() as fh:
        data: dict[str, Any] = json.load(fh)
    if data.get("format") != FORMAT:
        raise ValueError(f"{p}: unknown params format {data.get('format')!r}")
    return data


def write_params(data: dict[str, Any], path: str | os.PathLike[str] = PARAMS_PATH) -> None:
    """Write ``data`` as JSON atomically (temp file in the same directory + ``os.replace``)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=p.name + ".", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(data, fh, indent=2, sort_keys=True)
            fh.write("\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_tuned(
    scenario: str | None,
    model: str,
    objective: str,
    path: str | os.PathLike[str] = PARAMS_PATH,
) -> tuple[KFNoise, FitSettings] | None:
    """Stored ``(noise, settings)`` of ``scenario/model/objective``, or None if not stored."""
    if scenario is None:
        return None
    entry = read_params(path)["entries"].get(scenario, {}).get(model, {}).get(objective)
    if entry is None:
        return None
    return KFNoise.from_dict(entry["noise"]), FitSettings.from_dict(entry["settings"])


def fit_cost(
    scenario: str, model: str, objective: str, path: str | os.PathLike[str] = PARAMS_PATH
) -> dict[str, Any] | None:
    """What the stored fit of ``scenario/model/objective`` cost: its own entry plus the ML fit a
    paper objective starts from. ``frames`` = objective evaluations × windows × T (each
    evaluation filters every fitting window); ``wall_s`` None where the entry predates timing."""
    entries = read_params(path)["entries"].get(scenario, {}).get(model, {})
    names = ["ml"] if objective == "ml" else ["ml", objective]
    if any(n not in entries for n in names):
        return None
    parts: dict[str, dict[str, Any]] = {}
    for n in names:
        e = entries[n]
        frames = int(e["n_eval"]) * int(e["n_windows"]) * int(e.get("window", 20))
        wall = e.get("wall_s")
        parts[f"{model}/{n}"] = {
            "frames": frames,
            "env_steps": 0,
            "wall_s": None if wall is None else float(wall),
        }
    walls = [p["wall_s"] for p in parts.values()]
    return {
        "wall_s": None if any(w is None for w in walls) else float(sum(walls)),
        "frames": sum(p["frames"] for p in parts.values()),
        "env_steps": 0,
        "parts": parts,
    }


def store_fit(
    scenario: str,
    fit: FitResult,
    *,
    split: str,
    seed: int,
    path: str | os.PathLike[str] = PARAMS_PATH,
) -> None:
    """Merge one fit into the params file (read, update, atomic write)."""
    data = read_params(path)
    ent = data["entries"].setdefault(scenario, {}).setdefault(fit.settings.model, {})
    ent[fit.objective] = {
        "noise": fit.noise.to_dict(),
        "settings": fit.settings.to_dict(),
        "value": fit.value,
        "n_eval": fit.n_eval,
        "n_windows": fit.n_windows,
        "window": fit.window,
        "wall_s": fit.wall_s,
        "maxiter": fit.maxiter,
        "split": split,
        "seed": seed,
    }
    write_params(data, path)


def default_settings(scenario: str | None, model: str = "cv", yaw_order: int = 0) -> FitSettings:
    """Angle and R options for a scenario: linear-gaussian keeps yaw unwrapped, no flips, fixed
    R; real detectors (synthetic/kitti mono, detection files) wrap, correct flips and use a
    depth-dependent R."""
    real = scenario != "linear-gaussian"
    return FitSettings(
        model=model,
        yaw_order=yaw_order,
        depth_dependent=real,
        wrap_yaw=real,
        heading_flip=real,
        flip_mode="prediction",
    )


def fit_and_store(
    scenario: str,
    models: Sequence[str] = ("cv",),
    objectives: Sequence[str] = OBJECTIVES,
    *,
    seed: int = 0,
    max_windows: int | None = 2000,
    maxiter: int = 200,
    path: str | os.PathLike[str] = PARAMS_PATH,
    **options: Any,
) -> dict[str, dict[str, FitResult]]:
    """Fit the noise of each model × objective on the scenario's ``subtrain`` split and store it.

    ``max_windows`` subsamples the training windows (evenly, deterministic) to bound the time;
    ``options`` go to ``build_windows``.
    """
    from kalpose_env.windows import scenario_windows

    ds = scenario_windows(scenario, "subtrain", seed=seed, **options).spread(max_windows)
    meas, det, gt = ds.meas, ds.detected, ds.gt
    out: dict[str, dict[str, FitResult]] = {}
    for model in models:
        settings = default_settings(scenario, model)
        ml = fit_noise(meas, det, gt, settings, objective="ml", maxiter=maxiter)
        out[model] = {}
        for obj in objectives:
            fit = (
                ml
                if obj == "ml"
                else fit_noise(meas, det, gt, settings, objective=obj, init=ml.noise, maxiter=maxiter)
            )
            store_fit(scenario, fit, split="subtrain", seed=seed, path=path)
            out[model][obj] = fit
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """CLI: ``python -m agents.kalman SCENARIO [--models cv ca] [--objectives ...]``."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("scenario")
    ap.add_argument("--models", nargs="+", default=["cv"])
    ap.add_argument("--objectives", nargs="+", default=list(OBJECTIVES))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-windows", type=int, default=2000)
    ap.add_argument("--maxiter", type=int, default=200)
    ap.add_argument("--path", default=str(PARAMS_PATH))
    a = ap.parse_args(argv)
    res = fit_and_store(
        a.scenario,
        a.models,
        a.objectives,
        seed=a.seed,
        max_windows=a.max_windows,
        maxiter=a.maxiter,
        path=a.path,
    )
    for model, fits in res.items():
        for obj, fit in fits.items():
            print(
                json.dumps(
                    {
                        "model": model,
                        "objective": obj,
                        "value": fit.value,
                        "n_eval": fit.n_eval,
                        "noise": fit.noise.to_dict(),
                    }
                )
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
