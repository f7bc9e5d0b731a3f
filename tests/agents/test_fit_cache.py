"""The disk cache of fits (agents/fit_cache.py): keys change with every input, a hit returns the
exact fit without running it, a damaged entry is refitted, and the robust agents reuse it."""

from __future__ import annotations

import logging
import pickle
from dataclasses import dataclass

import numpy as np
import pytest

from agents import fit_cache
from agents.fit_cache import cache_root, cached_fit, entry_path, fingerprint


@dataclass(frozen=True)
class _Cfg:
    a: float
    b: tuple[int, ...]


def test_fingerprint_is_stable_and_changes_with_every_input() -> None:
    x = np.arange(6.0).reshape(2, 3)
    base = fingerprint("k", x, _Cfg(1.0, (1, 2)), None, code=("agents.fit_cache",))
    assert base == fingerprint("k", x.copy(), _Cfg(1.0, (1, 2)), None, code=("agents.fit_cache",))
    y = x.copy()
    y[1, 2] = np.nextafter(y[1, 2], 10.0)  # one ulp
    others = [
        fingerprint("k", y, _Cfg(1.0, (1, 2)), None, code=("agents.fit_cache",)),
        fingerprint("k", x.astype(np.float32), _Cfg(1.0, (1, 2)), None, code=("agents.fit_cache",)),
        fingerprint("k", x.reshape(3, 2), _Cfg(1.0, (1, 2)), None, code=("agents.fit_cache",)),
        fingerprint("k", x, _Cfg(1.0, (1, 3)), None, code=("agents.fit_cache",)),
        fingerprint("k", x, _Cfg(1.0, (1, 2)), 0, code=("agents.fit_cache",)),
        fingerprint("other", x, _Cfg(1.0, (1, 2)), None, code=("agents.fit_cache",)),
        fingerprint("k", x, _Cfg(1.0, (1, 2)), None, code=("agents.base",)),
        fingerprint("k", x, _Cfg(1.0, (1, 2)), None),
    ]
    assert len({base, *others}) == len(others) + 1


def test_code_digest_refuses_an_unknown_module() -> None:
    with pytest.raises(ModuleNotFoundError, match="no_such_module"):
        fingerprint("k", code=("agents.no_such_module",))


def test_a_hit_returns_the_stored_fit_without_fitting(tmp_path, monkeypatch, caplog) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("KALPOSE_CACHE", str(tmp_path))
    calls: list[int] = []

    def make() -> dict[str, np.ndarray]:
        calls.append(1)
        return {"q": np.array([0.1, 1 / 3])}

    caplog.set_level(logging.INFO, logger="agents.fit_cache")
    first = cached_fit("demo", "abc", make)
    assert calls == [1] and "made the demo fit" in caplog.text
    assert entry_path("demo", "abc", tmp_path).is_file()
    caplog.clear()
    again = cached_fit("demo", "abc", make)
    assert calls == [1] and "used the demo fit" in caplog.text
    assert again["q"].tobytes() == first["q"].tobytes()
    cached_fit("demo", "abd", make)  # another key is another fit
    assert calls == [1, 1]


def test_a_damaged_entry_is_refitted_and_off_disables(tmp_path, monkeypatch, caplog) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("KALPOSE_CACHE", str(tmp_path))
    path = entry_path("demo", "k1", tmp_path)
    path.parent.mkdir(parents=True)
    path.write_bytes(pickle.dumps([1, 2, 3])[:5])  # truncated
    with caplog.at_level(logging.WARNING, logger="agents.fit_cache"):
        assert cached_fit("demo", "k1", lambda: 7) == 7
    assert "cannot read" in caplog.text
    assert cached_fit("demo", "k1", lambda: 8) == 7  # rewritten whole
    monkeypatch.setenv("KALPOSE_CACHE", "off")
    assert cache_root() is None
    assert cached_fit("demo", "k1", lambda: 9) == 9


def test_default_root_is_the_user_cache(monkeypatch, tmp_path) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.delenv("KALPOSE_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_root() == tmp_path / "kalpose"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_root() == tmp_path / "home" / ".cache" / "kalpose"
    with pytest.raises(ValueError, match="plain name"):
        entry_path("../x", "k", tmp_path)


def test_robust_agent_reuses_the_disk_fit_exactly(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """A fresh process (the per-process fits cleared) gets the robust fit from disk, not by fitting,
    and smooths to the same bytes."""
    from agents.kalman import robust_agent
    from kalpose_env.windows import build_windows

    monkeypatch.setenv("KALPOSE_CACHE", str(tmp_path))
    monkeypatch.setattr(robust_agent, "_FITS", {})
    train = build_windows("kitti", "mono", split="subtrain", seed=0).spread(150)
    test = build_windows("kitti", "mono", split="subval", seed=0).spread(40)
    agent = robust_agent.make_robust(smoother=True, scenario="kitti-mono", train=train, max_windows=150)
    first = agent.estimate_arrays(test.meas, test.detected)
    assert len(list((tmp_path / "fits" / "robust").glob("*.pkl"))) == 1

    monkeypatch.setattr(robust_agent, "_FITS", {})

    def no_fit(*args: object, **kwargs: object) -> None:
        raise AssertionError("refitted although the fit is cached")

    monkeypatch.setattr("agents.kalman.robust_fit.fit_robust", no_fit)
    again = robust_agent.make_robust(smoother=True, scenario="kitti-mono", train=train, max_windows=150)
    assert again.estimate_arrays(test.meas, test.detected).tobytes() == first.tobytes()
    assert fit_cache.ROBUST_FIT_CODE[0] == "agents.kalman"
