"""Quantile sketches and their merge (kinemetric.features.sketch)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kinemetric.features.sketch import (
    N_SKETCH_LEVELS,
    SKETCH_LEVELS,
    compute_sketch,
    merge_sketches,
    sketch_levels,
    sketch_quantiles,
)
from tests.kinemetric.features._bisection_reference import bisection_quantiles


def test_levels_run_from_zero_to_one_densely_in_both_tails():
    q = SKETCH_LEVELS
    assert len(q) == N_SKETCH_LEVELS and q[0] == 0.0 and q[-1] == 1.0
    assert np.all(np.diff(q) > 0)
    np.testing.assert_allclose(q, 1.0 - q[::-1], atol=1e-15)  # symmetric
    steps = np.diff(q)
    assert steps[0] < 0.003 and steps[len(steps) // 2] > 10 * steps[0]
    with pytest.raises(ValueError, match="n_levels"):
        sketch_levels(1)


def test_sketch_is_float32_numpy_linear_quantiles_with_exact_extremes(rng):
    g = rng.normal(size=(137, 6)) * [1, 10, 100, 0.1, 1, 1]
    s = compute_sketch(g)
    assert s.shape == (N_SKETCH_LEVELS, 6) and s.dtype == np.float32
    want = np.quantile(g, SKETCH_LEVELS, axis=0)
    np.testing.assert_allclose(s, want, rtol=1e-6)
    np.testing.assert_array_equal(s[0], g.min(axis=0).astype(np.float32))
    np.testing.assert_array_equal(s[-1], g.max(axis=0).astype(np.float32))
    assert np.all(np.diff(s, axis=0) >= 0)


@pytest.mark.parametrize("n_frames", [1, 2, 3, 180, 600, 601])
def test_sketch_is_the_float64_quantile_to_one_float32_ulp_of_its_frames(rng, n_frames):
    # The frames are sorted in float32: each level may differ from the float64 quantile by the
    # rounding of its two frames and of the result, at most one float32 ulp of the larger frame.
    scales = np.logspace(-6, 6, 300)
    g = (rng.normal(size=(n_frames, 300)) + rng.normal(size=300)) * scales
    g[:, :3] = [0.0, 1.0, 3e38]  # constant columns, one near the top of float32's range
    got = compute_sketch(g).astype(np.float64)
    want = np.quantile(g, SKETCH_LEVELS, axis=0)
    pos = SKETCH_LEVELS * (n_frames - 1)
    lo = np.floor(pos).astype(int)
    frames = np.sort(g, axis=0)
    larger = np.maximum(np.abs(frames[lo]), np.abs(frames[np.minimum(lo + 1, n_frames - 1)]))
    assert np.all(np.abs(got - want) <= np.spacing(larger.astype(np.float32)))
    exact = pos == lo  # a level on one frame is that frame rounded to float32
    np.testing.assert_array_equal(got[exact], frames[lo[exact]].astype(np.float32))
    # Blocks of 128 features: any column subset gives the same values.
    np.testing.assert_array_equal(compute_sketch(g[:, 100:237]), got[:, 100:237])


def test_single_frame_sketch_repeats_the_frame():
    s = compute_sketch(np.array([[1.5, -2.0]]))
    assert np.all(s == np.array([1.5, -2.0], dtype=np.float32))


def test_merge_of_one_clip_returns_its_own_quantiles_at_the_levels(rng):
    g = rng.normal(size=(200, 4))
    s = compute_sketch(g)
    got = sketch_quantiles(s[None], [200], SKETCH_LEVELS[[0, 5, 16, 27, 32]])
    np.testing.assert_allclose(got, s[[0, 5, 16, 27, 32]].astype(np.float64), atol=1e-9)


def test_merging_the_sketches_of_a_split_clip_approximates_the_whole_clip(rng):
    g = rng.gamma(2.0, size=(3000, 5)) * [1.0, 3.0, 0.01, 100.0, 1.0]
    cuts = [0, 400, 1100, 1900, 3000]
    parts = [g[a:b] for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
    sketches = np.stack([compute_sketch(part) for part in parts])
    n = [len(part) for part in parts]
    q = [0.001, 0.01, 0.25, 0.5, 0.75, 0.99, 0.999]
    err = np.abs(sketch_quantiles(sketches, n, q) - np.quantile(g, q, axis=0))
    width = g.max(axis=0) - g.min(axis=0)
    assert np.all(err[2:5] <= 0.003 * width)  # where the frames are dense
    assert np.all(err[[1, 5]] <= 0.03 * width)  # the sparse tails of a gamma
    assert np.all(err[[0, 6]] <= 0.06 * width)
    merged, total = merge_sketches(sketches, n)
    assert total == 3000 and merged.dtype == np.float32
    err = np.abs(merged - compute_sketch(g)) / width
    assert err[3:-3].max() < 0.015 and np.median(err) < 0.002 and err.max() < 0.04  # sparse top
    assert np.all(merged[0] == g.min(axis=0).astype(np.float32))
    assert np.all(merged[-1] == g.max(axis=0).astype(np.float32))


def test_merge_is_exact_on_constant_features_and_point_masses():
    a = np.column_stack([np.full(50, 0.25), np.r_[np.zeros(49), 1.0]])
    b = np.column_stack([np.full(70, 0.25), np.zeros(70)])
    sketches = np.stack([compute_sketch(a), compute_sketch(b)])
    q = [0.0, 0.001, 0.5, 0.999, 1.0]
    got = sketch_quantiles(sketches, [50, 70], q)
    assert np.all(got[:, 0] == 0.25)  # the same constant everywhere: exactly it
    assert np.all(got[:3, 1] == 0.0) and got[4, 1] == 1.0  # exact extremes and point mass
    pooled = np.quantile(np.r_[a[:, 1], b[:, 1]], 0.999)  # 0.881: between the mass and 1
    assert got[3, 1] == pytest.approx(pooled, abs=0.01)


def test_merge_weights_clips_by_their_frame_counts():
    lo, hi = np.zeros((10, 1)), np.ones((10, 1))
    sketches = np.stack([compute_sketch(lo), compute_sketch(hi)])
    assert sketch_quantiles(sketches, [90, 10], [0.8])[0, 0] == 0.0
    assert sketch_quantiles(sketches, [10, 90], [0.2])[0, 0] == 1.0


def test_merge_is_associative_over_the_order_of_clips(rng):
    parts = [rng.normal(loc=i, size=(30 + 10 * i, 3)) for i in range(5)]
    sketches = np.stack([compute_sketch(part) for part in parts])
    n = np.array([len(part) for part in parts])
    order = [3, 0, 4, 1, 2]
    a = sketch_quantiles(sketches, n, [0.001, 0.999])
    b = sketch_quantiles(sketches[order], n[order], [0.001, 0.999])
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_merge_rejects_mismatched_inputs(rng):
    s = np.stack([compute_sketch(rng.normal(size=(5, 2)))])
    with pytest.raises(ValueError, match="levels"):
        sketch_quantiles(s[:, :10], [5], [0.5])
    with pytest.raises(ValueError, match="n_frames"):
        sketch_quantiles(s, [5, 6], [0.5])
    with pytest.raises(ValueError, match="positive integer"):
        sketch_quantiles(s, [0], [0.5])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        sketch_quantiles(s, [5], [1.5])
    with pytest.raises(ValueError, match="n_frames >= 1"):
        compute_sketch(np.zeros((0, 3)))


def _pinned(sketches, n, q, *, levels=SKETCH_LEVELS):
    """The merge agrees with the former bisection to its own resolution (2**-30 of the range)."""
    got = sketch_quantiles(sketches, n, q, levels=levels)
    want = bisection_quantiles(sketches, n, q, levels=levels)
    width = sketches[:, -1].max(axis=0).astype(np.float64) - sketches[:, 0].min(axis=0)
    excess = np.abs(got - want) / (4e-9 * width + 1e-12)
    assert excess.max() <= 1.0, f"off by {excess.max():.3g} x the bisection's resolution"
    return got


def _sketches(clips):
    return np.stack([compute_sketch(c) for c in clips]), np.array([len(c) for c in clips])


@pytest.mark.parametrize(
    "q", [[0.001, 0.999], [0.0, 1e-5, 0.01, 0.3, 0.5, 0.7, 0.99, 0.99999, 1.0]]
)
def test_merge_matches_the_bisection_on_random_clips(rng, q):
    scale = rng.uniform(0.01, 100.0, size=12)
    clips = [rng.gamma(2.0, size=(int(rng.integers(2, 300)), 12)) * scale for _ in range(150)]
    _pinned(*_sketches(clips), q)


def test_merge_matches_the_bisection_on_ties_and_point_masses(rng):
    quantised = [
        np.round(rng.normal(size=(int(rng.integers(2, 80)), 8)) * 2) / 2 for _ in range(120)
    ]
    _pinned(*_sketches(quantised), [0.0, 0.001, 0.5, 0.999, 1.0])
    masses = [
        np.column_stack([np.full(m, 0.25), (rng.random(m) < 0.02).astype(float), np.zeros(m)])
        for m in rng.integers(1, 60, size=80)
    ]
    got = _pinned(*_sketches(masses), [0.0, 0.001, 0.5, 0.999, 1.0])
    assert np.all(got[:, 0] == 0.25) and np.all(got[:, 2] == 0.0)  # constants stay exact


def test_merge_matches_the_bisection_on_short_long_and_single_clips(rng):
    _pinned(*_sketches([rng.normal(size=(2, 10)) for _ in range(400)]), [0.001, 0.999])
    _pinned(*_sketches([rng.normal(size=(1, 5)) for _ in range(40)]), [0.0, 0.001, 0.999, 1.0])
    long = [rng.normal(size=(m, 4)) for m in (200_000, 3, 50_000, 10)]
    sketches, n = _sketches(long)
    _pinned(sketches, n, [0.0, 1e-6, 0.001, 0.5, 0.999, 1.0])
    _pinned(sketches, [10**9, 2, 10**7, 5], [0.001, 0.999])  # huge frame counts
    one = _pinned(sketches[:1], n[:1], SKETCH_LEVELS)  # one clip: its own sketch values
    np.testing.assert_allclose(one, sketches[0], rtol=1e-6)
    levels = np.array([0.0, 0.3, 0.9, 1.0])  # other (asymmetric) levels
    few = np.stack([compute_sketch(c, levels) for c in long])
    _pinned(few, n, [0.001, 0.2, 0.95, 0.999], levels=levels)


def test_a_feature_whose_tail_needs_more_breakpoints_is_redone(rng, monkeypatch):
    import kinemetric.features.sketch as sketch_module

    sketches, n = _sketches([rng.gamma(1.0, size=(int(rng.integers(2, 50)), 6)) for _ in range(90)])
    monkeypatch.setattr(sketch_module, "_first_events", lambda n_candidates, target: 1)
    _pinned(sketches, n, [0.001, 0.02, 0.98, 0.999])


def test_merge_works_in_blocks_of_features(rng, monkeypatch):
    import tracemalloc

    import kinemetric.features.sketch as sketch_module

    monkeypatch.setattr(sketch_module, "_MAX_WORK", 1 << 19)  # blocks of 16 features, 2 MB
    sketches = np.sort(rng.random((1000, len(SKETCH_LEVELS), 600), dtype=np.float32), axis=1)
    n = rng.integers(2, 400, size=1000)
    tracemalloc.start()
    try:
        sketch_quantiles(sketches, n, [0.001, 0.999])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 0.2 * sketches.nbytes  # 79 MB of sketches; no full-size temporaries


def test_merge_rejects_unsorted_or_non_finite_sketches(rng):
    s = np.stack([compute_sketch(rng.normal(size=(20, 3))) for _ in range(3)])
    bad = s.copy()
    bad[1, [4, 5], 2] = bad[1, [5, 4], 2] + np.float32([0.0, 1.0])
    with pytest.raises(ValueError, match="must not decrease"):
        sketch_quantiles(bad, [20] * 3, [0.5])
    bad = s.copy()
    bad[2, 7, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        sketch_quantiles(bad, [20] * 3, [0.5])


def test_merge_keeps_count_exact_where_segments_are_ulps_wide():
    """A dev-set GPD feature (262 clips) with values near 1e-9 and segments 1e-12 wide.

    Summing their slopes (1e11 frames per unit) and subtracting them again left whole frames of
    round-off in the running count (the 3.8 % quantile was 6e-4 of the range off); such a
    segment is now a jump.
    """
    data = np.load(Path(__file__).parents[2] / "data" / "sketch_narrow_segments.npz")
    sketches, n = data["sketch"][:, :, None], data["n_frames"]
    _pinned(sketches, n, SKETCH_LEVELS[:9])
