"""Quantile sketches and their merge (kinemetric.features.sketch)."""

from __future__ import annotations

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
