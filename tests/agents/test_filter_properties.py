"""Property tests on every filter: odd but valid inputs give finite output; bad ones a clear error.

Inputs tried: NaN / inf measurements (treated as missed), all-missed windows, T = 1, long windows,
depth near 0 and beyond 100 m, yaw near ±π and unwrapped (|yaw| up to 20 rad).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents import make_agent

AGENTS = ["raw", "kf-cv", "kf-ca", "rts-cv", "kf-cv-tuned", "edlkf-forward", "deepkalpose"]
_CACHE: dict[str, object] = {}


def agent(name: str):
    if name not in _CACHE:
        _CACHE[name] = make_agent(name, scenario="kitti-mono")
    return _CACHE[name]


@st.composite
def windows(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    n = draw(st.integers(1, 3))
    t = draw(st.sampled_from([1, 2, 5, 20, 60]))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    depth_kind = draw(st.sampled_from(["near0", "normal", "far"]))
    z0 = {"near0": 0.05, "normal": 25.0, "far": 140.0}[depth_kind]
    meas = np.zeros((n, t, 4))
    meas[..., 0] = rng.normal(0, 5, (n, 1)) + np.cumsum(rng.normal(0, 0.3, (n, t)), axis=1)
    meas[..., 1] = 1.6 + rng.normal(0, 0.05, (n, t))
    meas[..., 2] = z0 + np.cumsum(rng.normal(0, 0.5, (n, t)), axis=1) * (z0 / 25.0)
    yaw_kind = draw(st.sampled_from(["pi", "unwrapped", "normal"]))
    base = {"pi": np.pi - 1e-3, "unwrapped": 15.0, "normal": 0.3}[yaw_kind]
    meas[..., 3] = base + rng.normal(0, 0.02, (n, t)) * np.where(rng.random((n, t)) < 0.5, 1, -1)
    if yaw_kind == "pi":
        meas[..., 3] = np.where(rng.random((n, t)) < 0.5, meas[..., 3], -meas[..., 3])
    det_kind = draw(st.sampled_from(["all", "none", "some"]))
    det = {"all": np.ones((n, t), bool), "none": np.zeros((n, t), bool), "some": rng.random((n, t)) < 0.6}[
        det_kind
    ]
    bad = draw(st.sampled_from(["clean", "nan", "inf"]))
    if bad != "clean":
        meas[rng.random((n, t)) < 0.2, rng.integers(0, 4)] = np.nan if bad == "nan" else np.inf
    return meas, det


@pytest.mark.parametrize("name", AGENTS)
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=windows())
def test_filters_give_finite_output(name: str, data: tuple[np.ndarray, np.ndarray]) -> None:
    meas, det = data
    out = agent(name).estimate_arrays(meas, det)
    assert out.shape == meas.shape
    assert np.all(np.isfinite(out)), f"{name} produced non-finite output"


@pytest.mark.parametrize("name", AGENTS)
def test_nan_measurement_equals_missed(name: str) -> None:
    rng = np.random.default_rng(0)
    meas = np.stack(
        [
            rng.normal(0, 1, (2, 20)),
            np.full((2, 20), 1.6),
            20 + rng.normal(0, 1, (2, 20)),
            np.full((2, 20), 0.5),
        ],
        axis=-1,
    )
    det = np.ones((2, 20), bool)
    with_nan = meas.copy()
    with_nan[0, 7] = np.nan
    missed = det.copy()
    missed[0, 7] = False
    a = agent(name).estimate_arrays(with_nan, det)
    b = agent(name).estimate_arrays(np.where(missed[..., None], meas, 0.0), missed)
    np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("name", AGENTS)
@pytest.mark.parametrize(
    "shape_m,shape_d", [((2, 20, 3), (2, 20)), ((2, 20, 4), (2, 19)), ((20, 4), (20,)), ((2, 0, 4), (2, 0))]
)
def test_bad_shapes_raise_value_error(name: str, shape_m: tuple[int, ...], shape_d: tuple[int, ...]) -> None:
    with pytest.raises(ValueError):
        agent(name).estimate_arrays(np.zeros(shape_m), np.ones(shape_d, bool))
