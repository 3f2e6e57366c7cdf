"""VGPD, normalisation scales and baseline feature sets."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.features.baselines import (
    FEATURE_SETS,
    b1_features,
    feature_set_indices,
    select_features,
    vjrd,
)
from kinemetric.features.gpd import BLOCK_OFFSETS, N_GPD_FEATURES, block_slice, compute_gpd
from kinemetric.features.normalize import (
    exact_percentile_range,
    fit_scale,
    per_clip_vgpd,
    scale_from_range,
)
from kinemetric.features.sketch import compute_sketch
from kinemetric.features.vgpd import compute_vgpd

from .helpers import random_poses

# --- VGPD -------------------------------------------------------------------------------------


def test_vgpd_is_the_population_variance_in_float64(rng):
    g = rng.normal(size=(40, 7)).astype(np.float32)
    v = compute_vgpd(g)
    assert v.dtype == np.float64
    g64 = g.astype(np.float64)
    want = ((g64 - g64.mean(axis=0)) ** 2).sum(axis=0) / 40  # 1/T, not 1/(T-1)
    np.testing.assert_allclose(v, want, rtol=1e-13)


def test_vgpd_does_not_lose_digits_to_a_large_offset():
    g = 1e8 + np.array([[0.0], [1.0], [2.0], [3.0]])
    assert compute_vgpd(g)[0] == pytest.approx(1.25, rel=1e-9)


def test_vgpd_of_fewer_than_two_frames_is_zero():
    assert np.all(compute_vgpd(np.ones((1, 5))) == 0.0)
    assert compute_vgpd(np.ones((0, 5))).shape == (5,)


def test_vgpd_of_a_fortran_ordered_gpd_matches_c_order(rng):
    g = compute_gpd(random_poses(rng, 30))
    assert g.flags.f_contiguous
    want = compute_vgpd(np.ascontiguousarray(g))
    np.testing.assert_allclose(compute_vgpd(g), want, rtol=1e-12, atol=1e-25)


# --- fit_scale ---------------------------------------------------------------------------------


def test_scale_is_inverse_squared_range_and_zero_for_flat_features():
    s = scale_from_range(np.array([0.0, 1.0, 2.0]), np.array([2.0, 1.0, 2.0 + 1e-13]))
    np.testing.assert_array_equal(s, [0.25, 0.0, 0.0])


def test_global_robust_scale_normalises_the_variance_of_the_affine_map(rng):
    clips = [compute_gpd(random_poses(rng, n)) for n in (40, 55, 70)]
    sketches = np.stack([compute_sketch(g) for g in clips])
    scale, lo, hi = fit_scale(sketches, [len(g) for g in clips])
    m, big_m = exact_percentile_range(clips)
    live = (big_m - m) > 1e-9
    assert live.sum() > 1600
    pooled = np.concatenate(clips)
    tol = 1e-6 * np.abs(pooled).max(axis=0)  # the sketches are float32
    assert np.all(lo >= pooled.min(axis=0) - tol) and np.all(hi <= pooled.max(axis=0) + tol)
    assert np.all(lo <= hi)
    g = clips[0]
    normalised = (g - lo) / np.where(hi - lo > 1e-12, hi - lo, 1.0)
    np.testing.assert_allclose(
        (compute_vgpd(normalised) * (scale > 0)), compute_vgpd(g) * scale, rtol=1e-9, atol=1e-15
    )


def test_flat_features_get_scale_zero(rng):
    clips = [compute_gpd(rng.normal(size=(20, 15, 3))) for _ in range(2)]  # unstructured poses
    sketches = np.stack([compute_sketch(g) for g in clips])
    scale, lo, hi = fit_scale(sketches, [20, 20])
    # Structural zeros: the root's body-frame x and z (METHOD.md sec 2.5), and the z component
    # of the hip-to-hip direction, whose horizontal part is the body x axis itself.
    flat = np.flatnonzero(scale == 0.0)
    assert flat.tolist() == [0, 2, 150 + 3 * 92 + 2]  # pair (9, 12) is pair 92
    assert lo[0] == hi[0] == 0.0


def test_theoretical_scale_uses_pi_unit_vectors_and_twice_the_body_size():
    scale, lo, hi = fit_scale(None, None, "theoretical")
    for name in ("LL_a", "LP_a", "PP_a"):
        np.testing.assert_allclose(scale[block_slice(name)], 1 / np.pi**2)
    np.testing.assert_allclose(scale[block_slice("JJ_o")], 0.25)
    assert np.all(lo[block_slice("JJ_o")] == -1.0)
    for name in ("J_c", "JJ_d", "JL_d", "JP_d"):
        np.testing.assert_allclose(scale[block_slice(name)], 0.25)
    unscaled, _, hi_m = fit_scale(None, None, "theoretical", body_size=1.7)
    np.testing.assert_allclose(unscaled[block_slice("JJ_d")], 1 / 3.4**2)
    assert np.all(hi_m[block_slice("JL_d")] == 3.4)


def test_none_mode_and_bad_modes():
    scale, _, _ = fit_scale(None, None, "none")
    assert scale.shape == (N_GPD_FEATURES,) and np.all(scale == 1.0)
    with pytest.raises(ValueError, match="per_clip_vgpd"):
        fit_scale(None, None, "per_clip")
    with pytest.raises(ValueError, match="mode="):
        fit_scale(None, None, "minmax")
    with pytest.raises(ValueError, match="sketches"):
        fit_scale(None, None, "global_robust")


def test_per_clip_vgpd_uses_the_clips_own_min_and_max(rng):
    g = rng.normal(size=(50, N_GPD_FEATURES)) * 3.0
    g[:, 7] = 2.0  # flat
    v, s = compute_vgpd(g), compute_sketch(g)
    got = per_clip_vgpd(v, s)
    width = g.max(axis=0) - g.min(axis=0)
    want = np.where(width > 0, v / np.where(width > 0, width, 1) ** 2, 0.0)
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert got[7] == 0.0
    stacked = per_clip_vgpd(np.stack([v, v]), np.stack([s, s]))
    np.testing.assert_allclose(stacked[1], got)


def test_exact_percentile_range_pools_all_frames():
    a, b = np.arange(10.0)[:, None], np.arange(10.0, 20.0)[:, None]
    m, big_m = exact_percentile_range([a, b], 0.0, 100.0)
    assert (m[0], big_m[0]) == (0.0, 19.0)
    m, big_m = exact_percentile_range([a, b], 50.0, 50.0)
    assert m[0] == big_m[0] == 9.5


# --- baselines ---------------------------------------------------------------------------------


def test_vjrd_is_the_jj_d_block_scaled_by_its_slice(rng):
    x = rng.uniform(size=(3, N_GPD_FEATURES))
    scale = rng.uniform(size=N_GPD_FEATURES)
    off, n = BLOCK_OFFSETS["JJ_d"]
    assert vjrd(x).shape == (3, 105)
    np.testing.assert_array_equal(vjrd(x, scale), x[:, off : off + n] * scale[off : off + n])


def test_b1_is_the_joint_plane_and_line_plane_blocks(rng):
    x = rng.uniform(size=N_GPD_FEATURES)
    idx = feature_set_indices("b1")
    assert len(idx) == 390 and idx[0] == 1248 and idx[-1] == 1637
    np.testing.assert_array_equal(b1_features(x), x[1248:1638])
    assert len(feature_set_indices("gpd")) == N_GPD_FEATURES
    assert set(FEATURE_SETS) == {"gpd", "vjrd", "b1"}
    with pytest.raises(ValueError, match="feature set"):
        select_features(x, "b9")
    with pytest.raises(ValueError, match="1683"):
        select_features(x[:100], "vjrd")
