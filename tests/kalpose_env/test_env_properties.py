"""Property tests: any action either steps the env or raises a clear ValueError, never a deep crash."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from kalpose_env.env import KalPoseEnv

ENV = KalPoseEnv(source="linear-gaussian", n_tracks=20, context="causal")

finite = st.floats(allow_nan=False, allow_infinity=False)  # huge values are clipped to the box
anything = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arrays(np.float64, 4, elements=finite), st.integers(0, 19))
def test_valid_actions_give_finite_rewards_and_obs(action: np.ndarray, index: int) -> None:
    obs, _ = ENV.reset(options={"index": index})
    done = False
    while not done:
        obs, r, term, trunc, info = ENV.step(action)
        assert np.isfinite(r) and r <= 0.0
        for v in obs.values():
            assert v.dtype == np.float32 and np.all(np.isfinite(v))
            assert ENV.observation_space.contains(obs)
        done = term or trunc
    assert set(info["episode_metrics"]) == {"detected", "all"}


@settings(max_examples=200, deadline=None)
@given(
    st.one_of(
        arrays(np.float64, st.integers(0, 8), elements=anything),
        arrays(np.float32, (4,), elements=st.floats(width=32)),
        arrays(np.int64, (4,), elements=st.integers(-(2**40), 2**40)),
        arrays(np.float64, (2, 2), elements=anything),
        arrays(np.float64, (1, 4), elements=anything),
        st.lists(anything, max_size=6),
    )
)
def test_any_action_steps_or_raises_value_error(action: object) -> None:
    ENV.reset(options={"index": 0})
    a = np.asarray(action, dtype=np.float64)
    ok_shape = a.shape == (4,)  # a (2, 2) or (1, 4) array is refused, never reshaped (issue #16)
    ok_values = ok_shape and bool(np.all(np.isfinite(a)))
    if ok_values:
        _, r, *_ = ENV.step(action)
        assert np.isfinite(r)
    else:
        try:
            ENV.step(action)
        except ValueError as exc:
            assert "action" in str(exc)
        else:  # pragma: no cover - would be a bug
            raise AssertionError(f"action {action!r} was accepted")


@settings(max_examples=30, deadline=None)
@given(st.one_of(st.text(max_size=5), st.none(), st.dictionaries(st.text(max_size=3), st.integers())))
def test_non_numeric_actions_raise_clear_errors(action: object) -> None:
    ENV.reset(options={"index": 0})
    try:
        ENV.step(action)  # type: ignore[arg-type]
    except (ValueError, TypeError) as exc:
        assert str(exc)
