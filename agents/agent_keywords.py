"""How :func:`agents.base.make_agent` checks the keywords it knows before any factory runs
(:data:`KEYWORD_CHECKS`): types, ranges, names and existence, by :mod:`kalpose_env.checks`, so a
bad value is refused naming its keyword. None is "not given"; keywords an agent registers that are
not listed are checked by the agent's own factory.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Final

from kalpose_env.checks import check_bool, check_instance, check_int, check_name, check_path
from kalpose_env.windows import WindowsDataset


def _optional(check: Callable[[str, Any], Any]) -> Callable[[str, Any], Any]:
    """``check`` with None passed through (the keyword's "not given")."""

    def run(key: str, value: Any) -> Any:
        return None if value is None else check(key, value)

    return run


#: Scenario names besides :data:`~kalpose_env.scenarios.SCENARIOS` that :func:`make_agent` takes:
#: the key under which a self-fit stores its noise (``agents.selffit.store.SCENARIO_KEY``).
PSEUDO_SCENARIOS: Final[tuple[str, ...]] = ("self-fit",)


def _scenario(key: str, value: Any) -> str:
    from kalpose_env.scenarios import SCENARIOS

    return check_name(key, value, (*SCENARIOS, *PSEUDO_SCENARIOS))


def _windows(key: str, value: Any) -> Any:
    return check_instance(key, value, WindowsDataset, "WindowsDataset (kalpose_env.windows.build_windows)")


def _model(key: str, value: Any) -> Any:
    from kalpose_env.linear_gaussian import LinearGaussianModel

    return check_instance(
        key, value, LinearGaussianModel, "LinearGaussianModel (the linear-gaussian source's)"
    )


def _existing(kind: str | None) -> Callable[[str, Any], Any]:
    def run(key: str, value: Any) -> Any:
        path = check_path(key, value)
        if not path.exists() and kind is not None:
            raise FileNotFoundError(
                f"make_agent: {key}={str(path)!r} does not exist"
                + (
                    " (KF noise fits: make them with `kalpose fit-kf SCENARIO --out RUN`, then "
                    "params_path=RUN/kf_tuned.json)"
                    if key == "params_path"
                    else " (a training run: `kalpose train --out RUN`, then checkpoint=RUN)"
                    if key == "checkpoint"
                    else ""
                )
            )
        if kind == "file" and path.is_dir():
            raise ValueError(f"make_agent: {key}={str(path)!r} is a folder; give the file")
        if kind == "dir" and not path.is_dir():
            raise ValueError(f"make_agent: {key}={str(path)!r} is a file; give the folder")
        return path

    return run


def _flip_mode(key: str, value: Any) -> str:
    from agents.kalman.flip import FLIP_MODES

    return check_name(key, value, FLIP_MODES)


def _objective(key: str, value: Any) -> str:
    from agents.kalman.fit import OBJECTIVES

    return check_name(key, value, OBJECTIVES)


def _motion(key: str, value: Any) -> str:
    from agents.kalman.robust_model import MOTIONS

    return check_name(key, value, MOTIONS)


#: How :func:`make_agent` checks each keyword it knows (before the factory runs): types, ranges and
#: existence, by :mod:`kalpose_env.checks`, so a bad value names its keyword. None is "not given".
#: Keywords an agent registers that are not listed here are checked by the agent's own factory.
KEYWORD_CHECKS: Final[dict[str, Callable[[str, Any], Any]]] = {
    "scenario": _optional(_scenario),
    "train": _optional(_windows),
    "model": _optional(_model),
    "seed": _optional(lambda k, v: check_int(k, v, low=0)),
    "train_seed": _optional(lambda k, v: check_int(k, v, low=0)),
    "checkpoint": _optional(_existing("any")),
    "params_path": _optional(_existing("file")),
    "model_dir": _optional(_existing("dir")),
    "fit_cache": _optional(_existing(None)),
    "wrap_yaw": _optional(check_bool),
    "heading_flip": _optional(check_bool),
    "depth_dependent": _optional(check_bool),
    "flip_mode": _optional(_flip_mode),
    "objective": _optional(_objective),
    "motion": _optional(_motion),
    "yaw_order": _optional(lambda k, v: check_int(k, v, low=0, high=2)),  # MotionModel: 0, 1, 2
    "maxiter": _optional(lambda k, v: check_int(k, v, low=1)),
    "max_windows": _optional(lambda k, v: check_int(k, v, low=1)),
    "ar1": _optional(check_bool),
    "heavy_tail": _optional(check_bool),
    "tail_em": _optional(check_bool),
    "prior_mix": _optional(check_bool),
    "bias": _optional(check_bool),
    "yaw_clean": _optional(check_bool),
}


def check_agent_keywords(kwargs: Mapping[str, Any]) -> None:
    """Check every keyword of ``kwargs`` that :data:`KEYWORD_CHECKS` knows (TypeError / ValueError /
    FileNotFoundError naming it)."""
    for key, value in kwargs.items():
        check = KEYWORD_CHECKS.get(key)
        if check is not None:
            check(key, value)
