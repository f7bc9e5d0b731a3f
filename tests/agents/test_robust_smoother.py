"""The robust smoother (agents.kalman.robust*): plain when every switch is off, AR(1) states and the
window likelihood against closed forms, heavy-tail weights reject an outlier, the yaw clean-up
fixes flips, the tail EM and the prior-scale mixture pay on kitti-mono."""

from __future__ import annotations

import numpy as np
import pytest

from agents import make_agent
from agents.kalman.params import load_tuned
from agents.kalman.robust import TailModel, axis_filter, clean_yaw, motion_blocks
from agents.kalman.robust_fit import RobustSwitches, estimate_robust, fit_robust
from kalpose_env.geometry import POSE_DIM
from kalpose_env.windows import build_windows

OFF = RobustSwitches(ar1=False, heavy_tail=False, motion="cv", prior_mix=False, bias=False, yaw_clean=False)


@pytest.fixture(scope="module")
def mono():  # type: ignore[no-untyped-def]
    return build_windows("kitti", "mono", split="subval", seed=0).spread(300)


@pytest.mark.parametrize("smoother", [True, False])
def test_every_switch_off_is_the_plain_tuned_filter(mono, smoother):  # type: ignore[no-untyped-def]
    plain, _ = load_tuned("kitti-mono", "cv", "paper-rts" if smoother else "paper-kf")  # type: ignore[misc]
    model = fit_robust(mono.meas, mono.detected, mono.gt, OFF, plain=plain)
    got = estimate_robust(model, mono.meas, mono.detected, smoother=smoother)
    ref = make_agent(
        "rts-cv-tuned" if smoother else "kf-cv-tuned", scenario="kitti-mono", frame="camera"
    ).estimate(mono)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-10)


def _ar1_dense(z, c, r, rho, q, dt, p_var0):  # type: ignore[no-untyped-def]
    """Closed form: the Gaussian posterior mean of a CV trajectory + unit AR(1) error by one
    dense GLS solve over the whole window (state [p_0, v_0, u_0 … u_{T-1}] plus process noise)."""
    t = len(z)
    # stack the joint Gaussian of (p_k, v_k, u_k) for all k from the state-space recursion
    d = 3
    F = np.array([[1, dt, 0], [0, 1, 0], [0, 0, rho]])
    g = np.array([dt**2 / 2, dt])
    Q = np.zeros((3, 3))
    Q[:2, :2] = q**2 * np.outer(g, g)
    Q[2, 2] = 1 - rho**2
    P0 = np.diag([p_var0, 10.0**2, 1.0])
    cov = np.zeros((t * d, t * d))
    blocks = [P0]
    for _ in range(1, t):
        blocks.append(F @ blocks[-1] @ F.T + Q)
    for i in range(t):
        for j in range(i, t):
            cij = np.linalg.matrix_power(F, j - i) @ blocks[i]
            cov[j * d : (j + 1) * d, i * d : (i + 1) * d] = cij
            cov[i * d : (i + 1) * d, j * d : (j + 1) * d] = cij.T
    H = np.zeros((t, t * d))
    for k in range(t):
        H[k, k * d] = 1.0
        H[k, k * d + 2] = c[k]
    mean = np.zeros(t * d)
    mean[0::d] = z[0]  # F^k m0 with m0 = [z_0, 0, 0]
    S = H @ cov @ H.T + np.diag(r)
    post = mean + cov @ H.T @ np.linalg.solve(S, z - H @ mean)
    return post[0::d]


def test_ar1_smoother_equals_the_dense_gaussian_posterior() -> None:
    rng = np.random.default_rng(3)
    t, rho, q, dt = 15, 0.7, 0.8, 0.1
    z = np.cumsum(rng.normal(0, 0.2, t)) + 5.0
    c = rng.uniform(0.2, 0.6, t)
    r = rng.uniform(0.01, 0.05, t)
    orders = (1, 1, 1, 1)
    F, Q, s = motion_blocks(orders, np.full(POSE_DIM, q), np.full(POSE_DIM, rho), dt)
    iv = np.ones((POSE_DIM, s))
    iv[:, 1] = 10.0**2
    Z = np.repeat(z[None, :, None], POSE_DIM, axis=2)
    res = axis_filter(
        Z,
        np.ones((1, t, POSE_DIM), bool),
        F,
        Q,
        iv,
        c=np.repeat(c[None, :, None], POSE_DIM, 2),
        r=np.repeat(r[None, :, None], POSE_DIM, 2),
        ar=True,
        pos_var0=1e4,
    )
    assert res.xs is not None
    ref = _ar1_dense(z, c, r, rho, q, dt, 1e4)
    np.testing.assert_allclose(res.xs[0, :, 0, 0], ref, rtol=0, atol=1e-7)


def test_heavy_tail_weights_reject_an_injected_outlier() -> None:
    rng = np.random.default_rng(0)
    n, t = 200, 20
    truth = np.linspace(10, 12, t)
    z = truth[None, :, None] + rng.normal(0, 0.1, (n, t, POSE_DIM))
    z[:, 10, :3] += 2.0  # an outlier frame on x, y, z of every window
    F, Q, s = motion_blocks((1, 1, 1, 1), np.full(POSE_DIM, 0.5), None)
    iv = np.ones((POSE_DIM, s))
    iv[:, 1] = 4.0
    common = dict(r=np.full((n, t, POSE_DIM), 0.01), pos_var0=1e4)
    v = np.ones((n, t, POSE_DIM), bool)
    plain = axis_filter(z, v, F, Q, iv, **common)  # type: ignore[arg-type]
    robust = axis_filter(z, v, F, Q, iv, tail=TailModel(0.05, 10.0, 0.3), **common)  # type: ignore[arg-type]
    assert plain.xs is not None and robust.xs is not None
    e_plain = np.abs(plain.xs[:, 10, 0, 0] - truth[10]).mean()
    e_rob = np.abs(robust.xs[:, 10, 0, 0] - truth[10]).mean()
    assert robust.mult[:, 10].mean() > 5.0  # the outlier frame is recognised as a tail frame
    assert e_rob < 0.25 * e_plain


def test_yaw_clean_fixes_injected_flips_and_drops_outliers() -> None:
    rng = np.random.default_rng(1)
    n, t = 500, 20
    heading = rng.uniform(-np.pi, np.pi, n)[:, None] + np.linspace(0, 0.3, t)[None, :]
    meas = heading + rng.normal(0, 0.02, (n, t))
    flips = rng.random((n, t)) < 0.08
    outl = ~flips & (rng.random((n, t)) < 0.03)
    meas = np.where(flips, meas + np.pi, meas)
    meas = np.where(outl, meas + rng.choice([-1, 1], (n, t)) * rng.uniform(0.6, 2.5, (n, t)), meas)
    meas = np.mod(meas + np.pi, 2 * np.pi) - np.pi
    valid = np.ones((n, t), bool)
    cont, good, flipped = clean_yaw(meas, valid)
    err = np.abs(np.mod(cont - heading + np.pi, 2 * np.pi) - np.pi)
    assert np.mean(flipped[flips]) > 0.99 and np.mean(flipped[~flips]) < 0.005
    assert np.mean(~good[outl]) > 0.9 and np.mean(~good[~outl]) < 0.01
    assert np.max(err[good]) < 0.2


def test_loglik_is_the_dense_gaussian_density_of_the_window() -> None:
    """Σ −½ (y²/S + log S) over the updates = log N(z; H m, H Σ Hᵀ + R) + (T/2) log 2π (the
    prediction-error decomposition), the same joint Gaussian as :func:`_ar1_dense`."""
    rng = np.random.default_rng(5)
    t, rho, q, dt, p_var0 = 12, 0.6, 0.5, 0.1, 1e4
    z = np.cumsum(rng.normal(0, 0.2, t)) + 3.0
    c = rng.uniform(0.2, 0.6, t)
    r = rng.uniform(0.01, 0.05, t)
    F, Q, s = motion_blocks((1, 1, 1, 1), np.full(POSE_DIM, q), np.full(POSE_DIM, rho), dt)
    iv = np.ones((POSE_DIM, s))
    iv[:, 1] = 10.0**2
    res = axis_filter(
        np.repeat(z[None, :, None], POSE_DIM, axis=2),
        np.ones((1, t, POSE_DIM), bool),
        F,
        Q,
        iv,
        c=np.repeat(c[None, :, None], POSE_DIM, 2),
        r=np.repeat(r[None, :, None], POSE_DIM, 2),
        ar=True,
        pos_var0=p_var0,
    )
    d = 3
    Fd = np.array([[1, dt, 0], [0, 1, 0], [0, 0, rho]])
    g = np.array([dt**2 / 2, dt])
    Qd = np.zeros((3, 3))
    Qd[:2, :2] = q**2 * np.outer(g, g)
    Qd[2, 2] = 1 - rho**2
    blocks = [np.diag([p_var0, 10.0**2, 1.0])]
    for _ in range(1, t):
        blocks.append(Fd @ blocks[-1] @ Fd.T + Qd)
    cov = np.zeros((t * d, t * d))
    for i in range(t):
        for j in range(i, t):
            cij = np.linalg.matrix_power(Fd, j - i) @ blocks[i]
            cov[j * d : (j + 1) * d, i * d : (i + 1) * d] = cij
            cov[i * d : (i + 1) * d, j * d : (j + 1) * d] = cij.T
    H = np.zeros((t, t * d))
    for k in range(t):
        H[k, k * d] = 1.0
        H[k, k * d + 2] = c[k]
    mean = np.zeros(t * d)
    mean[0::d] = z[0]
    S = H @ cov @ H.T + np.diag(r)
    y = z - H @ mean
    dense = -0.5 * (y @ np.linalg.solve(S, y) + np.linalg.slogdet(S)[1])
    np.testing.assert_allclose(res.loglik[0], dense, rtol=1e-9)


def test_tail_em_and_prior_mix_beat_the_forward_weights(mono):  # type: ignore[no-untyped-def]
    """On kitti-mono (fitted on subtrain): the smoother's EM over the tail state beats the forward
    in-loop weights and no tail model (by about 8 %), the mixture over prior scales helps the yaw
    most (Mederr −18 %)."""
    from dataclasses import replace

    from kalpose_env.metrics import evaluate

    train = build_windows("kitti", "mono", split="subtrain", seed=0).spread(500)
    plain, _ = load_tuned("kitti-mono", "cv", "paper-rts")  # type: ignore[misc]
    scores: dict[tuple[str, bool], dict[str, float]] = {}
    for name, sw in (
        ("em", RobustSwitches()),
        ("forward", RobustSwitches(tail_em=False)),
        ("none", RobustSwitches(heavy_tail=False)),
    ):
        model = fit_robust(train.meas, train.detected, train.gt, sw, plain=plain)
        for mix in (True, False):
            m = model if mix else replace(model, q_spread=1.0)
            est = estimate_robust(m, mono.meas, mono.detected)
            res = evaluate(est, mono.gt, mono.detected, mono.depth, mono.occlusion, "detected")
            scores[name, mix] = {k: float(res[k]) for k in ("ared_pct", "mederr_deg")}  # type: ignore[arg-type]
        assert np.all(np.isin(model.white, (0.05, 0.1, 0.2, 0.3, 0.5)))
        assert np.all(np.isin(model.q_spread, (1.0, 2.0, 4.0)))
    assert scores["em", True]["ared_pct"] < 0.96 * scores["forward", True]["ared_pct"]
    assert scores["em", False]["ared_pct"] < 0.96 * scores["none", False]["ared_pct"]
    assert scores["em", True]["mederr_deg"] < 0.95 * scores["em", False]["mederr_deg"]


def test_world_frame_with_identity_poses_is_the_camera_frame(mono):  # type: ignore[no-untyped-def]
    from agents.kalman.robust_fit import WorldMap
    from kalpose_env.ego import identity_poses

    train = build_windows("kitti", "mono", split="subtrain", seed=0).spread(300)
    model = fit_robust(train.meas, train.detected, train.gt, RobustSwitches(), grid=np.array([1.0]))
    ds = mono.spread(100)
    cam = estimate_robust(model, ds.meas, ds.detected)
    world = estimate_robust(model, ds.meas, ds.detected, T_world_cam=identity_poses(ds.n_windows, ds.window))
    np.testing.assert_allclose(world, cam, rtol=0, atol=1e-12)
    # the map and its inverse; the world std of a rotated camera-frame std
    wm = WorldMap.from_poses(ds.T_world_cam, np.asarray(ds.meas[..., 3]), np.asarray(ds.detected))
    p = np.asarray(ds.gt)
    np.testing.assert_allclose(wm.to_camera(wm.to_world(p)), p, rtol=0, atol=1e-9)
    sig = np.abs(np.random.default_rng(0).normal(size=p.shape)) + 0.1
    cov = np.einsum("ntij,ntj,ntkj->ntik", wm.A, sig[..., :3] ** 2, wm.A)
    np.testing.assert_allclose(wm.std(sig)[..., :3] ** 2, np.diagonal(cov, axis1=-2, axis2=-1), rtol=1e-12)
