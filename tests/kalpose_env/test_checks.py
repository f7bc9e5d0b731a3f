"""The one argument checker (:mod:`kalpose_env.checks`) and every public keyword it guards (issue #29
item 7): ``KalPoseEnv(...)``, ``build_windows(...)`` and ``make_agent(name, ...)`` refuse a wrong type
or value with a ``TypeError`` / ``ValueError`` whose message names the keyword, before any work.

1. Unit tests of the checkers, one per rule of the module docstring.
2. Hypothesis: for each keyword of the three calls, wrong values (bools for ints, floats for ints,
   digit strings, NaN/inf, out-of-range numbers, unknown names, None where not allowed, lists, ...)
   are refused naming it. The base calls are tiny (4 linear-gaussian tracks of 5 frames: ms each).
3. ``estimate`` / ``predict`` of three agents refuse what is not a dataset or an observation.

The cases this file found unchecked (``UNCHECKED``) are checked by the library now; a case found
later goes there as ``xfail(strict=True)`` until the library checks it (then its test says so).
"""

from __future__ import annotations

import inspect
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import agents  # noqa: F401  (registers the agents and the frame hook)
from agents.agent_keywords import KEYWORD_CHECKS
from agents.base import COMMON_KEYWORDS, agent_keywords, agent_names, make_agent
from kalpose_env.checks import (
    check_bool,
    check_float,
    check_instance,
    check_int,
    check_name,
    check_optional_name,
    check_path,
    check_pose_array,
    is_int,
)
from kalpose_env.env import CONTEXTS, DIRECTIONS, SAMPLINGS, KalPoseEnv
from kalpose_env.metrics import REWARDS
from kalpose_env.scenarios import SCENARIOS, SPLITS
from kalpose_env.window_options import BUILD_OPTIONS, DETECTORS, SOURCES
from kalpose_env.windows import build_windows

HERE = Path(__file__)
MISSING = Path("no-such-folder-kalpose-29")  # relative: never created by anything
NAN, INF = float("nan"), float("inf")

# ---------------------------------------------------------------------------------------------
# 1. The checkers
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "value, error, words",
    [
        (True, TypeError, "got True (bool)"),
        (False, TypeError, "(bool)"),
        (np.bool_(True), TypeError, "bool"),
        (1.0, TypeError, "got 1.0 (float)"),  # whole, still refused
        (1.9, TypeError, "got 1.9 (float)"),
        (np.float64(3.0), TypeError, "float64"),
        ("20", TypeError, "got '20' (str)"),
        (NAN, TypeError, "got nan (float)"),
        (INF, TypeError, "got inf"),
        (None, TypeError, "got None"),
        ([3], TypeError, "(list)"),
        (3 + 0j, TypeError, "(complex)"),
    ],
)
def test_check_int_refuses_what_is_not_an_integer(value: Any, error: type, words: str) -> None:
    with pytest.raises(error, match=r"^window must be an integer") as exc:
        check_int("window", value)
    assert words in str(exc.value)


@pytest.mark.parametrize("value", [3, np.int8(3), np.int64(3), np.uint16(3), np.intp(3)])
def test_check_int_takes_numpy_integers_as_plain_int(value: Any) -> None:
    out = check_int("stride", value, low=1)
    assert out == 3 and type(out) is int
    assert is_int(value) and not is_int(True) and not is_int(np.bool_(False)) and not is_int(3.0)


def test_check_int_ranges() -> None:
    assert check_int("stride", 1, low=1) == 1 and check_int("stride", 5, low=1, high=5) == 5
    assert check_int("seed", -(2**70)) == -(2**70)  # no bound: any int
    with pytest.raises(ValueError, match=r"^stride must be >= 1, got 0$"):
        check_int("stride", 0, low=1)
    with pytest.raises(ValueError, match=r"^data_seed must be >= 0, got -1$"):
        check_int("data_seed", np.int64(-1), low=0)
    with pytest.raises(ValueError, match=r"^yaw_order must be <= 2, got 3$"):
        check_int("yaw_order", 3, low=0, high=2)


@pytest.mark.parametrize(
    "value, error",
    [
        (True, TypeError),
        (np.bool_(False), TypeError),
        ("0.5", TypeError),
        (None, TypeError),
        ([0.5], TypeError),
        (1j, TypeError),
        (np.array([0.5]), TypeError),
        (NAN, ValueError),
        (INF, ValueError),
        (-INF, ValueError),
        (np.float32("nan"), ValueError),
    ],
)
def test_check_float_refuses(value: Any, error: type) -> None:
    with pytest.raises(error, match=r"^score_threshold must be") as exc:
        check_float("score_threshold", value)
    if error is ValueError:
        assert "nan" in str(exc.value) or "finite" in str(exc.value)


@pytest.mark.parametrize("value", [2, 2.5, np.int32(2), np.float32(2.5), np.float64(-1e300)])
def test_check_float_takes_real_numbers_as_plain_float(value: Any) -> None:
    out = check_float("rate", value)
    assert out == float(value) and type(out) is float


def test_check_float_finite_false_and_ranges() -> None:
    assert check_float("scale", INF, finite=False) == INF
    assert check_float("scale", -INF, finite=False) == -INF
    assert math.isnan(check_float("scale", NAN, finite=False))
    with pytest.raises(ValueError, match=r"^scale must be a number, got nan$"):  # NaN never passes a bound
        check_float("scale", NAN, finite=False, low=0.0)
    with pytest.raises(ValueError, match=r"^scale must be a number, got nan$"):
        check_float("scale", NAN, finite=False, high=1.0)
    assert check_float("scale", INF, finite=False, low=0.0) == INF
    assert check_float("scale", 0.0, low=0.0) == 0.0  # closed
    with pytest.raises(ValueError, match=r"^scale must be > 0, got 0$"):
        check_float("scale", 0.0, low=0.0, open_low=True)
    with pytest.raises(ValueError, match=r"^scale must be >= 0.5, got 0.25$"):
        check_float("scale", 0.25, low=0.5)
    with pytest.raises(ValueError, match=r"^scale must be <= 1, got 1.5$"):
        check_float("scale", 1.5, high=1.0)
    assert check_float("scale", 1.0, low=0.0, high=1.0) == 1.0


@pytest.mark.parametrize("value", ["no", "False", "", 0, 1, 0.0, None, [True], np.int64(1)])
def test_check_bool_refuses_truthy_things(value: Any) -> None:
    with pytest.raises(TypeError, match=r"^ego_pose must be True or False, got "):
        check_bool("ego_pose", value)


def test_check_bool_takes_bools() -> None:
    for value in (True, False, np.bool_(True), np.bool_(False)):
        out = check_bool("ego_pose", value)
        assert out == bool(value) and type(out) is bool


def test_check_name_lists_the_valid_names() -> None:
    valid = ("forward", "backward")
    assert check_name("direction", "forward", valid) == "forward"
    assert check_name("direction", "backward", iter(valid)) == "backward"  # any iterable
    with pytest.raises(
        ValueError, match=r"^unknown direction 'Forward'; valid directions: forward, backward$"
    ):
        check_name("direction", "Forward", valid)
    for bad in (1, None, b"forward", ["forward"], True):
        with pytest.raises(TypeError, match=r"^direction must be a string, one of forward, backward; got "):
            check_name("direction", bad, valid)
    assert check_optional_name("render_mode", None, ("ansi",)) is None
    assert check_optional_name("render_mode", "ansi", ("ansi",)) == "ansi"
    with pytest.raises(ValueError, match=r"valid render_modes: ansi"):
        check_optional_name("render_mode", "human", ("ansi",))


def test_check_path(tmp_path: Path) -> None:
    f = tmp_path / "a.json"
    f.write_text("{}", encoding="utf-8")
    assert check_path("params_path", str(f)) == f and check_path("params_path", f, kind="file") == f
    assert check_path("model_dir", tmp_path, kind="dir") == tmp_path
    assert check_path("out", tmp_path / "new") == tmp_path / "new"  # kind None: need not exist
    for bad in (3, 1.5, None, b"/tmp", [str(f)], True):
        with pytest.raises(TypeError, match=r"^kitti_root must be a path \(str or os.PathLike\), got "):
            check_path("kitti_root", bad)
    for empty in ("", "  ", "\t\n"):
        with pytest.raises(ValueError, match=r"^kitti_root must be a path, got an empty string$"):
            check_path("kitti_root", empty)
    with pytest.raises(FileNotFoundError, match=r"^params_path: .*missing.json does not exist$"):
        check_path("params_path", tmp_path / "missing.json", kind="file")
    with pytest.raises(FileNotFoundError, match=r"^params_path: .* is a folder, not a file$"):
        check_path("params_path", tmp_path, kind="file")
    with pytest.raises(FileNotFoundError, match=r"^model_dir: .*nope does not exist$"):
        check_path("model_dir", tmp_path / "nope", kind="dir")
    with pytest.raises(FileNotFoundError, match=r"^model_dir: .* is a file, not a folder$"):
        check_path("model_dir", f, kind="dir")


def test_check_instance_and_pose_array() -> None:
    assert check_instance("x", 3, int) == 3
    with pytest.raises(TypeError, match=r"^dataset must be a WindowsDataset, got 'foo' \(str\)$"):
        check_instance("dataset", "foo", KalPoseEnv, "WindowsDataset")
    with pytest.raises(TypeError, match=r"^x must be a int, got"):
        check_instance("x", 3.0, int)
    long = "x" * 200
    with pytest.raises(TypeError) as exc:
        check_instance("x", long, int)
    assert "..." in str(exc.value) and len(str(exc.value)) < 120  # the repr is cut to 80 characters
    out = check_pose_array("meas", [[1, 2, 3, 4]], ndim=2, last=4)
    assert out.dtype == np.float64 and out.shape == (1, 4)
    assert np.isnan(check_pose_array("meas", [NAN], ndim=1, allow_nan=True)).all()
    for bad, error, words in [
        ("1234", TypeError, "array of numbers"),
        (None, TypeError, "array of numbers"),
        ({"a": 1}, TypeError, "array of numbers"),
        (np.array(["a"]), TypeError, "real numbers"),
        (np.zeros(4, complex), TypeError, "real numbers"),
        ([[1, 2], [3]], TypeError, "array of numbers"),  # ragged
        (np.zeros(4), ValueError, "2 dimensions"),
        (np.zeros((2, 3)), ValueError, "4 entries on its last axis"),
        (np.full((1, 4), INF), ValueError, "finite"),
    ]:
        with pytest.raises(error, match=r"^meas must") as exc_info:
            check_pose_array("meas", bad, ndim=2, last=4)
        assert words in str(exc_info.value)


# ---------------------------------------------------------------------------------------------
# 2. Every keyword of the three public calls, with hypothesis
# ---------------------------------------------------------------------------------------------

EXAMPLES = 40
HYPOTHESIS = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow])

#: The cheapest valid windows: 4 linear-gaussian tracks of 5 frames (a few ms, then cached).
TINY: dict[str, Any] = {"source": "linear-gaussian", "n_tracks": 4, "window": 5}
#: ``sequences`` is refused on the linear-gaussian source whatever it is: its own checks need synthetic.
TINY_SYNTHETIC: dict[str, Any] = {"source": "synthetic", "detector": "gaussian", "window": 5}
DS = build_windows(**TINY)
ENV_WINDOWS = KalPoseEnv(**TINY).dataset.n_windows

LISTS = st.lists(st.integers(-3, 3), max_size=3)
TEXT = st.text(max_size=6)
JUNK = st.one_of(TEXT, st.integers(), st.floats(), st.booleans(), LISTS, st.dictionaries(TEXT, st.integers()))


def ints(low: int, none_ok: bool) -> st.SearchStrategy[Any]:
    """Not an integer >= ``low``: bools, floats (whole ones too, NaN, inf), digit strings, lists,
    numbers below the range (Python and numpy), None unless it means "not given"."""
    bad = [
        st.booleans(),
        st.sampled_from([np.bool_(True), np.bool_(False)]),
        st.floats(allow_nan=True, allow_infinity=True),
        st.integers(-(10**6), 10**6).map(float),
        st.integers(-(10**6), 10**6).map(np.float64),
        st.integers(0, 10**6).map(str),
        st.integers(-(10**9), low - 1),
        st.integers(-(10**9), low - 1).map(np.int64),
        LISTS,
        TEXT,
    ]
    return st.one_of(*bad, *([] if none_ok else [st.none()]))


def numbers(none_ok: bool) -> st.SearchStrategy[Any]:
    """Not a finite real number: NaN, ±inf, bools, numeric strings, lists, complex."""
    bad = [
        st.sampled_from([NAN, INF, -INF, np.float32("nan"), np.float64("-inf")]),
        st.booleans(),
        st.floats(allow_nan=False).map(str),
        LISTS,
        st.complex_numbers(min_magnitude=1e-3),
        TEXT,
    ]
    return st.one_of(*bad, *([] if none_ok else [st.none()]))


def flags(none_ok: bool) -> st.SearchStrategy[Any]:
    """Not True/False: integers (0 and 1 too), floats, strings ("no" is truthy), lists."""
    bad = [st.integers(), st.floats(), st.sampled_from(["no", "False", "0", "yes", ""]), TEXT, LISTS]
    return st.one_of(*bad, *([] if none_ok else [st.none()]))


def names(valid: tuple[str, ...], none_ok: bool, listed: bool = True) -> st.SearchStrategy[Any]:
    """Not one of ``valid``: unknown strings, near misses (case, spaces), numbers, lists of a name."""
    near = st.sampled_from(valid).flatmap(
        lambda v: st.sampled_from([v.upper(), v.title(), f" {v}", f"{v} ", v[:-1], v.replace("-", "_")])
    )
    bad = [
        TEXT.filter(lambda s: s not in valid),
        near.filter(lambda s: s not in valid),
        st.integers(),
        st.floats(),
        st.booleans(),
        *([st.sampled_from(valid).map(lambda v: [v])] if listed else []),
    ]
    return st.one_of(*bad, *([] if none_ok else [st.none()]))


def paths(exists: str | None) -> st.SearchStrategy[Any]:
    """Not a usable path: numbers, bytes, lists, empty or blank strings; with ``exists`` ("any",
    "file", "dir") also a missing path, and a folder for a file or a file for a folder."""
    bad = [
        st.integers(),
        st.floats(),
        st.booleans(),
        st.binary(max_size=4),
        st.lists(st.just("data"), min_size=1, max_size=2),
        st.text(alphabet=" \t\n", max_size=3),
    ]
    if exists is not None:
        bad.append(st.text(alphabet="abcxyz", min_size=1, max_size=5).map(lambda s: str(MISSING / s)))
    if exists == "file":
        bad.append(st.sampled_from([HERE.parent, str(HERE.parent)]))
    if exists == "dir":
        bad.append(st.sampled_from([HERE, str(HERE)]))
    return st.one_of(*bad)


def dicts() -> st.SearchStrategy[Any]:
    """Not a dict of keyword arguments."""
    return st.one_of(TEXT, st.integers(), st.floats(), st.booleans(), LISTS, st.just([("std", 1.0)]))


def instances(*wrong: Any) -> st.SearchStrategy[Any]:
    """Not the expected object: strings, numbers, lists, dicts, arrays, the other objects given."""
    arrays = st.sampled_from([np.zeros((2, 5, 4)), np.zeros(4)])
    return st.one_of(JUNK, arrays, *[st.just(w) for w in wrong])


def sequences() -> st.SearchStrategy[Any]:
    """Not a list of sequence indices: a string, a number, an empty list, or a list of valid indices
    followed by a non-integer (bool, float, string, None)."""
    head = st.lists(st.integers(0, 20), max_size=3, unique=True)
    tail = st.one_of(st.booleans(), st.floats(), st.integers(0, 20).map(str), st.none())
    listed = st.tuples(head, tail).map(lambda ht: [*ht[0], ht[1]])
    return st.one_of(TEXT, st.integers(), st.floats(), st.booleans(), st.just([]), st.just(()), listed)


BUILD_OPTION_VALUES: dict[str, st.SearchStrategy[Any]] = {
    "kitti_root": paths(None),
    "sequences": sequences(),
    "detections": paths(None),
    "score_threshold": numbers(none_ok=True),
    "detector_kwargs": dicts(),
    "n_tracks": ints(1, none_ok=True),
    "track_length": ints(1, none_ok=True),
    "detector_seed": ints(0, none_ok=True),
    "score_model": dicts(),
}

#: Wrong values of every keyword of ``KalPoseEnv(...)`` (its signature and the build options).
ENV_VALUES: dict[str, st.SearchStrategy[Any]] = {
    "source": names(SOURCES, none_ok=False),
    "detector": names(DETECTORS, none_ok=True),
    "window": ints(1, none_ok=False),
    "stride": ints(1, none_ok=False),
    "split": names(SPLITS, none_ok=False),
    "data_seed": ints(0, none_ok=False),
    "direction": names(DIRECTIONS, none_ok=False),
    "context": names(CONTEXTS, none_ok=False),
    "sampling": names(SAMPLINGS, none_ok=False),
    "render_mode": names(("ansi", "rgb_array"), none_ok=True),
    "dataset": instances(DS.model, DS.gt),
    "shards": st.one_of(ints(1, none_ok=False), st.integers(ENV_WINDOWS + 1, 10**4)),
    "ego_pose": flags(none_ok=False),
    "reward": names(REWARDS, none_ok=False),
    **BUILD_OPTION_VALUES,
}

#: Wrong values of every keyword of ``build_windows(...)``.
BUILD_VALUES: dict[str, st.SearchStrategy[Any]] = {
    "source": names(SOURCES, none_ok=False),
    "detector": names(DETECTORS, none_ok=True),
    "window": ints(1, none_ok=False),
    "stride": ints(1, none_ok=False),
    "split": names(SPLITS, none_ok=False),
    "seed": ints(0, none_ok=False),
    **BUILD_OPTION_VALUES,
}

#: Wrong values of every keyword :func:`make_agent` checks itself (``COMMON_KEYWORDS`` and the rest of
#: ``KEYWORD_CHECKS``), with ``frame``; None is "not given" for all of them.
AGENT_VALUES: dict[str, st.SearchStrategy[Any]] = {
    "frame": names(("camera", "world"), none_ok=True),
    "scenario": names((*SCENARIOS, "self-fit"), none_ok=True),
    "train": instances(DS.model),
    "model": instances(DS),
    "seed": ints(0, none_ok=True),
    "train_seed": ints(0, none_ok=True),
    "checkpoint": paths("any"),
    "params_path": paths("file"),
    "model_dir": paths("dir"),
    "fit_cache": paths(None),  # a cache to be made: it need not exist yet
    "wrap_yaw": flags(none_ok=True),
    "heading_flip": flags(none_ok=True),
    "depth_dependent": flags(none_ok=True),
    "flip_mode": st.one_of(st.integers(), st.floats(), st.booleans(), LISTS),
    "objective": st.one_of(st.integers(), st.floats(), st.booleans(), LISTS),
    "motion": st.one_of(st.integers(), st.floats(), st.booleans(), LISTS),
    "yaw_order": ints(0, none_ok=True),
    "maxiter": ints(1, none_ok=True),
    "max_windows": ints(1, none_ok=True),
    "ar1": flags(none_ok=True),
    "heavy_tail": flags(none_ok=True),
    "tail_em": flags(none_ok=True),
    "prior_mix": flags(none_ok=True),
    "bias": flags(none_ok=True),
    "yaw_clean": flags(none_ok=True),
}
#: Path keywords may also answer a missing path with ``FileNotFoundError`` (it names them too).
PATH_KEYWORDS = {"kitti_root", "detections", "checkpoint", "params_path", "model_dir", "fit_cache"}


def _refused(call: Any, keyword: str, value: Any, words: tuple[str, ...] | None = None) -> None:
    errors: tuple[type[Exception], ...] = (TypeError, ValueError)
    if keyword in PATH_KEYWORDS:
        errors = (*errors, FileNotFoundError)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a value refused is refused before anything warns
        try:
            out = call()
        except errors as exc:
            message = f"{type(exc).__name__}: {exc}"
        else:
            raise AssertionError(f"{keyword}={value!r} was accepted: {type(out).__name__}")
    for word in words or (keyword,):
        assert word in message, f"{keyword}={value!r}: {message}"


def test_every_keyword_is_driven() -> None:
    env = set(inspect.signature(KalPoseEnv.__init__).parameters) - {"self", "options"}
    assert set(ENV_VALUES) == env | set(BUILD_OPTIONS)
    build = set(inspect.signature(build_windows).parameters) - {"options"}
    assert set(BUILD_VALUES) == build | set(BUILD_OPTIONS)
    assert set(AGENT_VALUES) == {"frame", *COMMON_KEYWORDS, *KEYWORD_CHECKS}


def _base(keyword: str, base: dict[str, Any]) -> dict[str, Any]:
    return dict(TINY_SYNTHETIC) if keyword == "sequences" else dict(base)


@HYPOTHESIS
@given(data=st.data())
@pytest.mark.parametrize("keyword", sorted(ENV_VALUES))
def test_env_keywords_are_refused_by_name(keyword: str, data: st.DataObject) -> None:
    value = data.draw(ENV_VALUES[keyword], label=keyword)
    kwargs = {**_base(keyword, TINY), keyword: value}
    _refused(lambda: KalPoseEnv(**kwargs), keyword, value)


@HYPOTHESIS
@given(data=st.data())
@pytest.mark.parametrize("keyword", sorted(BUILD_VALUES))
def test_build_windows_keywords_are_refused_by_name(keyword: str, data: st.DataObject) -> None:
    value = data.draw(BUILD_VALUES[keyword], label=keyword)
    kwargs = {**_base(keyword, TINY), keyword: value}
    _refused(lambda: build_windows(**kwargs), keyword, value)


def _agent_for(keyword: str) -> str:
    """The cheapest agent that takes ``keyword`` (make_agent refuses keywords an agent does not take)."""
    if keyword == "frame":
        return "raw"
    return next(a for a in ("raw", "kf-cv-tuned", "rts-robust-tuned") if keyword in agent_keywords(a))


@HYPOTHESIS
@given(data=st.data())
@pytest.mark.parametrize("keyword", sorted(AGENT_VALUES))
def test_make_agent_keywords_are_refused_by_name(keyword: str, data: st.DataObject) -> None:
    value = data.draw(AGENT_VALUES[keyword], label=keyword)
    name = _agent_for(keyword)
    _refused(lambda: make_agent(name, **{keyword: value}), keyword, value)


@HYPOTHESIS
@given(name=names(tuple(agent_names()), none_ok=False, listed=False))  # a list: in UNCHECKED
def test_unknown_agent_names_list_the_agents(name: Any) -> None:
    # the positional ``name`` is named "agent" in the message, which lists the valid ones
    _refused(lambda: make_agent(name), "name", name, words=("unknown agent", "valid agents: ", "raw"))


#: The keywords this file found unchecked (accepted silently, or failing inside numpy / torch / a dict
#: without naming the keyword), now checked by the library: options without effect on the source /
#: detector refused as ``KalPoseEnv(dataset=)`` refuses its build arguments, ``detector_kwargs`` and
#: ``score_model`` key by key, ``sequences`` before the cache key, the agents' names and options.
UNCHECKED = [
    pytest.param(
        build_windows,
        {**TINY, "kitti_root": str(MISSING)},
        "kitti_root",
        id="kitti_root-missing-linear-gaussian",
    ),
    pytest.param(
        build_windows,
        {**TINY, "detections": str(MISSING)},
        "detections",
        id="detections-missing-gaussian-detector",
    ),
    pytest.param(
        build_windows,
        {**TINY, "score_threshold": 0.5},
        "score_threshold",
        id="score_threshold-gaussian-detector",
    ),
    pytest.param(
        build_windows,
        {**TINY_SYNTHETIC, "sequences": [0], "n_tracks": 3},
        "n_tracks",
        id="n_tracks-synthetic",
    ),
    pytest.param(
        build_windows,
        {**TINY_SYNTHETIC, "sequences": [0], "track_length": 30},
        "track_length",
        id="track_length-synthetic",
    ),
    pytest.param(
        build_windows,
        {**TINY, "track_length": 2},
        "track_length",
        id="track_length-below-window",
    ),
    pytest.param(
        build_windows,
        {**TINY_SYNTHETIC, "sequences": [0], "window": 5000},
        "window",
        id="build_windows-window-longer-than-tracks",
    ),
    pytest.param(
        KalPoseEnv,
        {**TINY_SYNTHETIC, "sequences": [0], "window": 5000},
        "window",
        id="env-window-longer-than-tracks",
    ),
    pytest.param(
        build_windows,
        {**TINY, "detector_kwargs": {"foo": 1}},
        "detector_kwargs",
        id="detector_kwargs-unknown-key",
    ),
    pytest.param(
        build_windows,
        {**TINY, "detector_kwargs": {"std": "x"}},
        "detector_kwargs",
        id="detector_kwargs-std-string",
    ),
    pytest.param(
        build_windows,
        {
            "source": "synthetic",
            "detector": "mono",
            "window": 5,
            "sequences": [0],
            "score_model": {"score_error": NAN},
        },
        "score_model",
        id="score_model-nan-field",
    ),
    pytest.param(
        build_windows,
        {**TINY_SYNTHETIC, "sequences": [25]},
        "sequences",
        id="sequences-index-25",
    ),
    pytest.param(
        build_windows,
        {**TINY_SYNTHETIC, "sequences": [-1]},
        "sequences",
        id="sequences-index-negative",
    ),
    pytest.param(
        build_windows,
        {**TINY_SYNTHETIC, "sequences": [0, 0]},
        "sequences",
        id="sequences-duplicate",
    ),
    pytest.param(
        build_windows,
        {**TINY_SYNTHETIC, "sequences": {0}},
        "sequences",
        id="sequences-set",
    ),
    pytest.param(
        build_windows,
        {**TINY_SYNTHETIC, "sequences": np.array([0.5])},
        "sequences",
        id="sequences-numpy-array",
    ),
    pytest.param(
        make_agent,
        {"name": ["raw"]},
        "name",
        id="make_agent-name-list",
    ),
    pytest.param(
        make_agent,
        {"name": "kf-cv", "noise": "foo"},
        "noise",
        id="kf-cv-noise-string",
    ),
    pytest.param(
        make_agent,
        {"name": "kf-cv", "noise": 3},
        "noise",
        id="kf-cv-noise-int",
    ),
    pytest.param(
        make_agent,
        {"name": "kf-cv", "yaw_order": 3},
        "yaw_order",
        id="kf-cv-yaw_order-3",
    ),
    pytest.param(
        make_agent,
        {"name": "kf-cv-tuned", "scenario": "synthetic-mono", "yaw_order": 3},
        "yaw_order",
        id="kf-cv-tuned-yaw_order-3",
    ),
    pytest.param(
        make_agent,
        {"name": "kf-cv-tuned", "scenario": "synthetic-mono", "objective": "bogus"},
        "objective",
        id="kf-cv-tuned-objective-unknown",
    ),
    pytest.param(
        make_agent,
        {"name": "rts-robust-tuned", "scenario": "synthetic-mono", "motion": "bogus"},
        "motion",
        id="rts-robust-tuned-motion-unknown",
    ),
    # checked with the cases above (the same rules), not found unchecked by this file's first run
    pytest.param(
        build_windows,
        {**TINY, "score_model": {"score_error": 1.0}},
        "score_model",
        id="score_model-gaussian-detector",
    ),
    pytest.param(
        build_windows,
        {**TINY_SYNTHETIC, "detector": "mono", "detector_kwargs": {"tail_prob": 2.0}},
        "detector_kwargs",
        id="detector_kwargs-mono-out-of-range",
    ),
    pytest.param(
        build_windows,
        {**TINY, "detector_kwargs": {"std": [0.3, 0.1, 1.0]}},
        "detector_kwargs",
        id="detector_kwargs-std-three-values",
    ),
    pytest.param(
        make_agent,
        {"name": "kf-cv-tuned", "scenario": "synthetic-mono", "yaw_order": 1},
        "yaw_order",
        id="kf-cv-tuned-yaw_order-1-stored-fit",
    ),
    pytest.param(
        make_agent,
        {"name": "kf-cv", "noise": {"q_std": [1.0, 2.0, 3.0]}},
        "noise",
        id="kf-cv-noise-three-values",
    ),
]


@pytest.mark.parametrize("call, kwargs, keyword", UNCHECKED)
def test_unchecked_keywords(call: Any, kwargs: dict[str, Any], keyword: str) -> None:
    _refused(lambda: call(**kwargs), keyword, kwargs.get(keyword))


# ---------------------------------------------------------------------------------------------
# 3. estimate / predict of a few agents
# ---------------------------------------------------------------------------------------------

AGENTS = {
    "raw": {},
    "kf-cv-tuned": {"scenario": "synthetic-mono"},
    "rts-cv-tuned": {"scenario": "synthetic-mono"},
}


@pytest.fixture(scope="module", params=sorted(AGENTS))
def agent(request: pytest.FixtureRequest) -> Any:
    return make_agent(request.param, **AGENTS[request.param])


@pytest.fixture(scope="module")
def observation() -> dict[str, np.ndarray]:
    obs, _ = KalPoseEnv(dataset=DS, ego_pose=True).reset(options={"index": 0})
    return obs


def test_estimate_refuses_what_is_not_a_dataset(agent: Any) -> None:
    assert agent.estimate(DS).shape == DS.gt.shape
    for bad in ("foo", None, DS.meas, np.zeros((2, 5, 4)), [DS], DS.model):
        with pytest.raises(TypeError, match=r"^ds must be a WindowsDataset"):
            agent.estimate(bad)
    with pytest.raises(
        ValueError, match=r"unknown direction 'sideways'; valid directions: forward, backward"
    ):
        agent.estimate(DS, "sideways")
    with pytest.raises(TypeError, match=r"^direction must be a string"):
        agent.estimate(DS, 1)


@pytest.mark.parametrize(
    "meas, detected, words",
    [
        ((2, 5, 3), (2, 5), "meas must have shape (N, T, 4)"),
        ((5, 4), (5,), "meas must have shape (N, T, 4)"),
        ((2, 0, 4), (2, 0), "meas must have shape (N, T, 4)"),
        ((2, 5, 4), (2, 4), "detected must have shape (2, 5)"),
    ],
)
def test_estimate_arrays_refuses_wrong_shapes(agent: Any, meas: tuple, detected: tuple, words: str) -> None:
    with pytest.raises(ValueError) as exc:
        agent.estimate_arrays(np.zeros(meas), np.ones(detected, bool))
    assert words in str(exc.value)


def test_predict_refuses_what_is_not_an_observation(agent: Any, observation: dict[str, np.ndarray]) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the camera-frame agents do not use the ego poses
        action, _ = agent.predict(observation)
    assert action.shape == (4,)
    for bad in (np.zeros(4), "foo", None, [observation]):
        with pytest.raises(TypeError, match=r"^observation must be a KalPose-v0 observation dict"):
            agent.predict(bad)
    with pytest.raises(ValueError, match=r"observation has neither 'window' nor 'measurement'"):
        agent.predict({"obs": np.zeros(4)})
    for key, value, error, words in [
        ("window", np.zeros((5, 3)), ValueError, "observation['window'] must have 4 entries"),
        ("window", np.full((5, 4), NAN), ValueError, "observation['window'] must be finite"),
        ("measurement", np.zeros(3), ValueError, "observation['measurement'] must have 4 entries"),
        ("measurement", np.array([0, 0, INF, 0]), ValueError, "observation['measurement'] must be finite"),
        ("window_mask", "abc", TypeError, "observation['window_mask'] must be an array of numbers"),
        ("detected", np.array(["x"]), TypeError, "observation['detected'] must hold real numbers"),
        ("step", np.array([99.0]), ValueError, "step"),
    ]:
        with pytest.raises(error) as exc:
            agent.predict({**observation, key: value})
        assert words in str(exc.value), (key, str(exc.value))


def test_filter_predict_of_a_window_only_observation_names_measurement() -> None:
    obs = {"window": np.zeros((5, 4)), "window_mask": np.ones(5), "step": np.array([1.0])}
    agent = make_agent("kf-cv-tuned", **AGENTS["kf-cv-tuned"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            agent.predict(obs)
        except (TypeError, ValueError) as exc:
            assert "measurement" in str(exc)
