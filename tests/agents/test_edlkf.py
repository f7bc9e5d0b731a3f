"""The EDLKF network: shapes, step equals batched, gradients, ablation switches, overfitting."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from agents.edlkf import EDLKF, EDLKFConfig, Normalisation, paper_loss, run_batched
from kalpose_env.windows import build_windows

TINY = {"hidden": 8, "sfem_hidden": 8, "stfem_channels": 8, "stfem_dilations": (1, 2), "sem_hidden": 4}


def tiny(seed: int = 0, **kw: object) -> EDLKF:
    ds = lg()
    model = EDLKF(EDLKFConfig(**{**TINY, **kw}), Normalisation.fit(ds.meas, ds.detected))  # type: ignore[arg-type]
    model.reset_parameters(torch.Generator().manual_seed(seed))
    return model


def lg(n: int = 24):
    return build_windows("linear-gaussian", split="subtrain", n_tracks=n)


def data(n: int = 6, seed: int = 0, p_miss: float = 0.3) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    ds = lg()
    rng = np.random.default_rng(seed)
    det = rng.random((n, ds.window)) > p_miss
    det[0] = False  # a window with no detection at all
    det[1, 0] = False  # a missed first frame
    meas = np.where(det[..., None], ds.meas[:n], 0.0)
    return (
        torch.as_tensor(meas, dtype=torch.float32),
        torch.as_tensor(det),
        torch.tensor(ds.gt[:n], dtype=torch.float32),
    )


def test_shapes_and_finite() -> None:
    model = tiny()
    meas, det, _ = data()
    out = model(meas, det)
    assert out.shape == meas.shape
    assert torch.isfinite(out).all()
    assert (out[..., 3] >= -np.pi).all() and (out[..., 3] < np.pi).all()


@pytest.mark.parametrize(
    ("context", "missed", "init", "use_stfem"),
    [
        *itertools.product(["window", "causal"], ["mean", "skip"], ["zero", "first"], [True]),
        ("window", "mean", "zero", False),
    ],
)
def test_step_equals_batched(context: str, missed: str, init: str, use_stfem: bool) -> None:
    model = tiny(context=context, missed=missed, init=init, use_stfem=use_stfem)
    meas, det, _ = data()
    with torch.no_grad():
        batched = model(meas, det)
        carry = None
        b, t, _ = meas.shape
        for k in range(t):
            w, m = meas.clone(), det.clone()
            if context == "causal":  # the env reveals frames 0..k only
                w[:, k + 1 :] = 0.0
                m[:, k + 1 :] = False
            x, carry = model.step_window(carry, w, m, torch.full((b,), k), torch.full((b,), k == 0))
            torch.testing.assert_close(x, batched[:, k], atol=1e-5, rtol=1e-5)


def test_causal_output_ignores_the_future() -> None:
    model = tiny(context="causal")
    meas, det, _ = data()
    with torch.no_grad():
        a = model(meas, det)
        meas2 = meas.clone()
        meas2[:, 10:] += 5.0
        b = model(meas2, det)
    torch.testing.assert_close(a[:, :10], b[:, :10])
    assert not torch.allclose(a[:, 10:], b[:, 10:])


def test_window_context_sees_the_future() -> None:
    model = tiny(context="window")
    meas, det, _ = data()
    with torch.no_grad():
        a = model(meas, det)
        meas2 = meas.clone()
        meas2[:, 10:] += 5.0
        b = model(meas2, det)
    assert not torch.allclose(a[:, :10], b[:, :10])


def test_gradients_reach_gain_and_fsp() -> None:
    model = tiny()
    meas, det, gt = data()
    paper_loss(model(meas, det), gt).backward()
    for name in ("sfem", "stfem", "sem1", "sem1_p", "sem2", "gru_a", "gru_b", "gain"):
        grads = [p.grad for p in getattr(model, name).parameters()]
        assert all(g is not None for g in grads), name
        assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0, name


def test_ablation_switches_change_the_model() -> None:
    meas, det, _ = data()
    full, no_stfem = tiny(), tiny(use_stfem=False)
    assert full.stfem is not None and no_stfem.stfem is None
    assert sum(p.numel() for p in no_stfem.parameters()) < sum(p.numel() for p in full.parameters())
    with torch.no_grad():
        outs = {
            name: tiny(**kw)(meas, det)
            for name, kw in {
                "full": {},
                "skip": {"missed": "skip"},
                "first": {"init": "first"},
                "novel": {"sfem_velocity": False},
            }.items()
        }
    for a, b in itertools.combinations(outs, 2):
        assert not torch.allclose(outs[a], outs[b]), (a, b)


def test_overfits_a_tiny_dataset() -> None:
    ds = lg(8)
    meas = torch.tensor(ds.meas, dtype=torch.float32)
    det = torch.tensor(ds.detected)
    gt = torch.tensor(ds.gt, dtype=torch.float32)
    model = tiny(init="first")
    opt = torch.optim.Adam(model.parameters(), lr=2e-2)
    with torch.no_grad():
        first = float(paper_loss(model(meas, det), gt))
    raw = float(paper_loss(meas, gt))
    for _ in range(80):
        loss = paper_loss(model(meas, det), gt)
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert torch.isfinite(loss)
    with torch.no_grad():
        final = float(paper_loss(model(meas, det), gt))
    assert final < 0.5 * first
    assert final < raw  # better than the measurements it was given


def test_nan_measurements_count_as_missed_and_bad_shapes_raise() -> None:
    model = tiny()
    meas, det, _ = data()
    m = meas.double().numpy().copy()
    d = det.numpy().copy()
    m[2, 5, 1] = np.nan
    out = run_batched(model, m, d)
    d2 = d.copy()
    d2[2, 5] = False
    np.testing.assert_allclose(out, run_batched(model, np.nan_to_num(m), d2))
    with pytest.raises(ValueError, match="meas must have shape"):
        run_batched(model, m[..., :3], d)
    with pytest.raises(ValueError, match="detected must have shape"):
        run_batched(model, m, d[:, :5])


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="context"):
        EDLKFConfig(context="future")
    with pytest.raises(ValueError, match="missed"):
        EDLKFConfig(missed="drop")
    cfg = EDLKFConfig(init="first")
    assert EDLKFConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown EDLKF config keys"):
        EDLKFConfig.from_dict({"hiden": 3})


def test_same_seed_same_weights() -> None:
    a, b, c = tiny(3), tiny(3), tiny(4)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_nan_normalisation_in_a_checkpoint_is_refused(tmp_path) -> None:
    """A NaN typed into the JSON (outside the weights) used to load and give NaN estimates."""
    import json

    from agents.checkpoint import CheckpointError
    from agents.edlkf import load_edlkf, save_edlkf

    ds = build_windows("linear-gaussian", split="subval", n_tracks=10)
    model = EDLKF(EDLKFConfig(hidden=8), Normalisation.fit(ds.meas, ds.detected))
    js = save_edlkf(tmp_path / "net", model)
    assert load_edlkf(js)[0].norm == model.norm
    doc = json.loads(js.read_text())
    doc["normalisation"]["std"][1] = float("nan")
    js.write_text(json.dumps(doc))  # json writes NaN as the bare token NaN
    with pytest.raises(CheckpointError, match=r"net\.json.*non-finite"):
        load_edlkf(js)
    with pytest.raises(ValueError, match=r"Normalisation\.std\[1\]: nan is not finite"):
        Normalisation.from_dict({"std": [1.0, float("nan"), 1.0]})
    with pytest.raises(ValueError, match="finite and positive"):
        Normalisation.from_dict({"std": [1.0, -1.0, 1.0]})
