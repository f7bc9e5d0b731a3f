"""The shipped robust fits (agents.kalman.robust_shipped): exact JSON round trip, the shipped layer in
front of the disk cache, refusal of damaged entries, and (slow) that a fresh fit of a shipped entry
equals the stored one bit for bit (the file is stale otherwise: remake it with
``python -m agents.kalman.robust_shipped``)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from agents.kalman import robust_shipped
from agents.kalman.models import KFNoise
from agents.kalman.robust import TailModel
from agents.kalman.robust_model import RobustModel, RobustSwitches


def _model(plain: bool = True) -> RobustModel:
    """A model with awkward floats (whose shortest repr needs all 17 digits) in every field."""
    rng = np.random.default_rng(0)
    b = 8

    def odd(*shape: int) -> np.ndarray:
        return rng.uniform(0.01, 3.0, shape) + 1 / 3

    return RobustModel(
        switches=RobustSwitches(ar1=True, heavy_tail=False, bias=False),
        centres=np.linspace(5.0, 100.0, b) + 1e-13,
        sigma=odd(4, b),
        bias=odd(b) - 1.7,
        rho=rng.uniform(0, 0.9, 4),
        q=odd(4),
        init_var=odd(4, 2),
        tail=TailModel(prob=0.1 + 1e-17, scale=float(np.nextafter(2.0, 3.0)), persistence=1 / 7),
        plain=KFNoise(q_std=(1 / 3, 0.1, 2.0, 0.05), r_depth=(0.01, 0.0, 1 / 70, 0.0)) if plain else None,
        info={"n": 12, "loss": 1 / 9, "grid": [1, 2]},
        white=odd(4),
        q_spread=odd(4),
    )


def _same(a: RobustModel, b: RobustModel, skip: tuple[str, ...] = ()) -> None:
    for k, v in a.__dict__.items():
        if k in skip:
            continue
        w = b.__dict__[k]
        if isinstance(v, np.ndarray):
            assert v.dtype == w.dtype and v.shape == w.shape, k
            assert np.array_equal(v, w), k  # bit for bit (no tolerance)
        elif isinstance(v, KFNoise):
            assert v.to_dict() == w.to_dict(), k
        else:
            assert v == w, k


@pytest.mark.parametrize("plain", [True, False])
def test_json_round_trip_is_bit_exact(plain: bool) -> None:
    model = _model(plain)
    text = json.dumps(robust_shipped.model_to_dict(model), allow_nan=False)
    _same(model, robust_shipped.model_from_dict(json.loads(text)))


def test_damaged_entry_is_refused_naming_the_source() -> None:
    d = robust_shipped.model_to_dict(_model())
    del d["tail"]
    with pytest.raises(ValueError, match=r"fits\.json\[abc\].*fields"):
        robust_shipped.model_from_dict(d, "fits.json[abc]")
    with pytest.raises(ValueError, match="got list"):
        robust_shipped.model_from_dict([], "x")  # type: ignore[arg-type]


def test_shipped_file_holds_the_default_entries() -> None:
    doc = json.loads(robust_shipped.SHIPPED_PATH.read_text(encoding="utf-8"))
    assert doc["format"] == robust_shipped.FORMAT
    labels = {e["label"] for e in doc["fits"].values()}
    assert labels == {" ".join(e) for e in robust_shipped.DEFAULT_ENTRIES}
    for key, entry in doc["fits"].items():
        robust_shipped.model_from_dict(entry["model"], key)  # every entry reads


def test_shipped_layer_is_used_before_the_cache_and_says_so(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from agents import fit_cache

    calls: list[int] = []
    model = _model()

    def fake_fit(*args: object, **kwargs: object) -> RobustModel:
        calls.append(1)
        return model

    monkeypatch.setattr("agents.kalman.robust_fit.fit_robust", fake_fit)
    monkeypatch.setenv("KALPOSE_CACHE", str(tmp_path))
    rng = np.random.default_rng(1)
    meas = rng.normal(size=(3, 5, 4))
    det = np.ones((3, 5), bool)
    gt = rng.normal(size=(3, 5, 4))
    sw = RobustSwitches()
    # nothing shipped under this key: fitted (once), then read from the disk cache
    first = fit_cache.fit_robust_cached(meas, det, gt, sw)
    again = fit_cache.fit_robust_cached(meas, det, gt, sw)
    assert len(calls) == 1
    _same(first, again)
    # shipped under this key: the shipped model, with one log line, no fit
    key = fit_cache.fingerprint("robust", meas, det, gt, sw, None, True, None)
    shipped = _model(plain=False)
    monkeypatch.setattr(
        robust_shipped,
        "_LOADED",
        {key: {"label": "test entry", "model": robust_shipped.model_to_dict(shipped)}},
    )
    monkeypatch.setattr(fit_cache, "cached_fit", lambda *a, **k: pytest.fail("the cache was read"))
    with caplog.at_level(logging.INFO, logger=robust_shipped.LOG.name):
        got = fit_cache.fit_robust_cached(meas, det, gt, sw)
    _same(shipped, got)
    assert [r.getMessage() for r in caplog.records] == [
        f"robust fit: the shipped fit of test entry ({robust_shipped.SHIPPED_PATH.name})"
    ]
    # KALPOSE_SHIPPED_FITS=off ignores the shipped layer
    monkeypatch.setenv(robust_shipped.SHIPPED_ENV, "off")
    assert robust_shipped.shipped_fit(key) is None


@pytest.mark.slow
def test_fresh_fit_equals_the_shipped_one(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """The kitti-pointrcnn entry (the smallest) refitted from scratch equals the shipped model bit for
    bit: the file is not stale for the current fitting code."""
    from agents import make_agent

    monkeypatch.setenv("KALPOSE_CACHE", str(tmp_path))
    monkeypatch.setenv(robust_shipped.SHIPPED_ENV, "off")
    robust_shipped._SEEN.clear()
    agent = make_agent("rts-robust-tuned", scenario="kitti-pointrcnn", frame="camera")
    inner = getattr(agent, "inner", agent)
    _ = inner.model
    doc = json.loads(robust_shipped.SHIPPED_PATH.read_text(encoding="utf-8"))
    assert robust_shipped._SEEN, "no robust fit was made"
    for key, model in robust_shipped._SEEN.items():
        assert key in doc["fits"], "the fit's data key is not shipped (inputs changed)"
        stored = robust_shipped.model_from_dict(doc["fits"][key]["model"])
        _same(model, stored, skip=("info",))  # info: what the fit logged (its run time among it)
        assert set(model.info) == set(stored.info)
