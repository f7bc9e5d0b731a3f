"""The track bootstrap of train.intervals against exact enumeration and closed forms, and its use in
``kalpose compare`` (paired differences, detector draws, the interval table)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from kalpose_env.metrics import summarize
from train import report
from train.evaluate import CompareArgs, check_compare_args, format_table, run_compare
from train.intervals import (
    Draw,
    agent_replicates,
    bootstrap_table,
    cluster_index,
    cluster_sums,
    percentile_interval,
    ratio_replicates,
    resample_weights,
)


def _poses(rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth at 10 m depth and estimates whose relative translation error is ``rel`` (N, T)."""
    gt = np.zeros((*rel.shape, 4))
    gt[..., 2] = 10.0
    est = gt.copy()
    est[..., 0] = 10.0 * rel
    return gt, est


def test_cluster_index_groups_windows_by_sequence_and_track() -> None:
    idx, pairs = cluster_index([3, 1, 3, 1, 3], [7, 7, 2, 7, 7])
    assert pairs == [(1, 7), (3, 2), (3, 7)]
    assert idx.tolist() == [2, 0, 1, 0, 2]
    with pytest.raises(ValueError, match="same length"):
        cluster_index([1, 2], [1])


def test_resamples_are_multinomial_counts_and_deterministic_by_seed() -> None:
    w = resample_weights(7, 500, seed=3)
    assert w.shape == (500, 7) and np.all(w.sum(axis=1) == 7) and np.all(w >= 0)
    assert np.array_equal(w, resample_weights(7, 500, seed=3))
    assert not np.array_equal(w, resample_weights(7, 500, seed=4))
    assert abs(w.mean() - 1.0) < 0.02  # each track is drawn once per resample on average
    with pytest.raises(ValueError, match="at least one track"):
        resample_weights(0)


def test_bootstrap_matches_exact_enumeration_of_all_resamples() -> None:
    """Four tracks of unequal length: every one of the 4^4 ordered resamples enumerated gives the
    exact bootstrap distribution of the ratio-of-sums mean; the Monte Carlo one matches its mean,
    std and quantiles."""
    sums = np.array([3.0, 10.0, 1.0, 7.5])
    counts = np.array([2.0, 5.0, 1.0, 3.0])
    exact = []
    for draw in itertools.product(range(4), repeat=4):
        w = np.bincount(draw, minlength=4).astype(float)
        exact.append((w @ sums) / (w @ counts))
    exact_arr = np.array(exact)
    mc = ratio_replicates(sums, counts, resample_weights(4, 40000, seed=1))
    assert abs(mc.mean() - exact_arr.mean()) < 0.01
    assert abs(mc.std() - exact_arr.std()) < 0.01
    for q in (0.1, 0.5, 0.9):
        assert abs(np.quantile(mc, q) - np.quantile(exact_arr, q)) < 0.03
    # w = 1 is the plain mean over frames
    assert ratio_replicates(sums, counts, np.ones((1, 4)))[0] == pytest.approx(sums.sum() / counts.sum())


def test_equal_tracks_give_the_closed_form_bootstrap_variance() -> None:
    """With every track equally long the statistic is the mean of C track means m_c, whose
    bootstrap variance is exactly Σ (m_c − m̄)² / C²."""
    rng = np.random.default_rng(0)
    means = rng.gamma(2.0, 1.5, size=30)
    counts = np.full(30, 8.0)
    reps = ratio_replicates(means * counts, counts, resample_weights(30, 20000, seed=2))
    closed = np.sum((means - means.mean()) ** 2) / 30**2
    assert reps.var() == pytest.approx(closed, rel=0.05)


def test_cluster_sums_and_point_estimate_equal_the_metric() -> None:
    rng = np.random.default_rng(1)
    rel = rng.uniform(0.0, 0.2, size=(12, 5))
    mask = rng.uniform(size=(12, 5)) < 0.7
    gt, est = _poses(rel)
    cl = np.repeat(np.arange(4), 3)
    s, n = cluster_sums(100 * rel, mask, cl, 4)
    assert n.sum() == mask.sum()
    point = ratio_replicates(s, n, np.ones((1, 4)))[0]
    assert point == pytest.approx(summarize(est, gt, mask)["ared_pct"], rel=1e-12)


def test_percentile_interval_drops_empty_resamples() -> None:
    iv = percentile_interval(1.0, np.array([np.nan, *np.linspace(0, 1, 101)]))
    assert iv.low == pytest.approx(0.025) and iv.high == pytest.approx(0.975)
    assert np.isnan(percentile_interval(1.0, np.array([np.nan])).low)
    with pytest.raises(ValueError, match="level"):
        percentile_interval(1.0, np.zeros(3), level=1.5)


def _draw(rel_by_agent: dict[str, list[np.ndarray]], order: np.ndarray | None = None) -> Draw:
    """Six windows of three tracks (two windows each), every agent's estimates given by their
    relative errors; ``order`` permutes the windows."""
    seq = np.array([0, 0, 0, 0, 1, 1])
    trk = np.array([1, 1, 2, 2, 1, 1])
    first = next(iter(rel_by_agent.values()))[0]
    gt, _ = _poses(first)
    o = np.arange(6) if order is None else order
    est = {a: [_poses(r)[1][o] for r in rs] for a, rs in rel_by_agent.items()}
    return Draw(gt[o], np.ones((6, 4), dtype=bool)[o], seq[o], trk[o], est)


def test_paired_difference_of_a_constant_shift_is_exact() -> None:
    """An agent whose every frame is 1 percentage point worse than the reference's: the paired
    difference is exactly +1 with a zero-width interval, while each agent's own interval is wide."""
    rng = np.random.default_rng(2)
    base = rng.uniform(0.0, 0.3, size=(6, 4))
    t = bootstrap_table([_draw({"raw": [base], "worse": [base + 0.01]})], "detected", n_boot=300)
    assert t["n_tracks"] == 3 and t["reference"] == "raw"
    d = t["agents"]["worse"]["delta_ared_pct"]
    assert d == pytest.approx([1.0, 1.0, 1.0])
    own = t["agents"]["worse"]["ared_pct"]
    assert own[2] - own[1] > 1.0
    assert t["agents"]["raw"]["delta_ared_pct"] == pytest.approx([0.0, 0.0, 0.0])
    assert (
        "delta_ared_pct" not in bootstrap_table([_draw({"a": [base]})], "all", reference="raw")["agents"]["a"]
    )


def test_seeds_and_draws_are_averaged_inside_each_resample() -> None:
    """Two training seeds: the estimate and every replicate are the seeds' mean (same resampled
    tracks); a second draw of the same tracks with its windows in another order is matched track
    by track, so two draws average exactly like two seeds."""
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 0.2, size=(2, 6, 4))
    d = _draw({"x": [a, b]})
    clusters = {(0, 1): 0, (0, 2): 1, (1, 1): 2}
    w = resample_weights(3, 200, seed=5)
    two = agent_replicates([d], "x", "detected", ["ared_pct"], clusters, w)["ared_pct"]
    sa = agent_replicates([_draw({"x": [a]})], "x", "detected", ["ared_pct"], clusters, w)["ared_pct"]
    sb = agent_replicates([_draw({"x": [b]})], "x", "detected", ["ared_pct"], clusters, w)["ared_pct"]
    assert two[0] == pytest.approx((sa[0] + sb[0]) / 2)
    assert two[1] == pytest.approx((sa[1] + sb[1]) / 2)
    perm = np.array([5, 2, 0, 4, 1, 3])
    draws = [_draw({"x": [a]}), _draw({"x": [b]}, order=perm)]
    got = bootstrap_table(draws, "detected", None, n_boot=200)["agents"]["x"]["ared_pct"]
    assert got == pytest.approx(bootstrap_table([d], "detected", None, n_boot=200)["agents"]["x"]["ared_pct"])


def test_interval_table_marks_a_difference_that_excludes_zero() -> None:
    rng = np.random.default_rng(4)
    base = rng.uniform(0.0, 0.3, size=(6, 4))
    t = bootstrap_table([_draw({"raw": [base], "hybrid-rts-noise": [base * 0.5]})], "detected", n_boot=300)
    t["detector_seeds"] = [0]
    md = report.table_intervals(t)
    assert "| raw |" in md and "hybrid-rts-noise† |" in md and report.SCORE_NOTE in md
    row = next(line for line in md.splitlines() if line.startswith("| hybrid-rts-noise"))
    assert row.split("|")[3].strip().endswith("*")  # ΔARED vs raw, wholly below 0
    assert "3 tracks" in md and "training seeds' spread" in md


def test_compare_reports_intervals_and_averages_detector_draws() -> None:
    """``run_compare`` with two detector draws: the table's ARED is the mean of the two single-draw
    runs (the second with --seed 1's detector, same scenes: detector seed 1), and the interval
    table is printed with the paired column."""
    kw = {"scenario": "linear-gaussian", "agents": ("raw", "kf-true"), "windows": 60}
    r0 = run_compare(CompareArgs(**kw))  # type: ignore[arg-type]
    both = run_compare(CompareArgs(**kw, detector_seeds=2))  # type: ignore[arg-type]
    assert both["detector_seeds"] == [0, 1]
    assert r0["detector_seeds"] == [0]
    ared0 = r0["agents"]["kf-true"]["ared_pct"]
    assert both["agents"]["kf-true"]["ared_pct"] != ared0
    iv = both["intervals"]["agents"]["kf-true"]
    assert iv["ared_pct"][0] == pytest.approx(both["agents"]["kf-true"]["ared_pct"], rel=1e-9)
    assert iv["delta_ared_pct"][2] < 0  # the true-model filter beats raw on every resample
    assert r0["intervals"]["agents"]["kf-true"]["ared_pct"][0] == pytest.approx(ared0, rel=1e-9)
    text = format_table(both)
    assert "mean of 2 detector draws" in text and "ΔARED vs raw [CI]" in text


def test_compare_refuses_a_missing_reference_and_file_draws() -> None:
    with pytest.raises(ValueError, match="--reference 'kf-true' is not among --agents"):
        check_compare_args(CompareArgs(scenario="linear-gaussian", agents=("raw",), reference="kf-true"))
    with pytest.raises(ValueError, match="--detector-seeds 3: scenario 'kitti-pointrcnn'"):
        check_compare_args(CompareArgs(scenario="kitti-pointrcnn", agents=("raw",), detector_seeds=3))
