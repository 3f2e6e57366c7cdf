"""kinemetric.pipeline: from a file to the stored per-clip features."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.errors import MotionParseError
from kinemetric.features.gpd import N_GPD_FEATURES, block_slice, compute_gpd, estimate_body_size
from kinemetric.features.sketch import SKETCH_LEVELS, compute_sketch
from kinemetric.features.vgpd import compute_vgpd
from kinemetric.io import CanonicalMotion, Motion
from kinemetric.pipeline import (
    FeatureConfig,
    canonical_positions,
    extract_features,
    features_and_windows,
    features_from_canonical,
    resample_indices,
    window_features,
)
from kinemetric.synth import generate

LENGTHS = ("J_c", "JJ_d", "JL_d", "JP_d")


@pytest.fixture(scope="module")
def walk120():
    """A synthetic 120 fps walk and its BVH text."""
    motion = generate("walk", seed=3, fps=120.0, n_frames=97)
    return motion, motion.to_bvh().encode()


def canonical_of(positions: np.ndarray, fps: float = 30.0) -> CanonicalMotion:
    n = positions.shape[1]
    source = Motion(positions, tuple(f"j{i}" for i in range(n)), (-1,) * n, fps, "joints")
    return CanonicalMotion(positions=positions, fps=fps, mapping={}, source=source)


# --- resampling -------------------------------------------------------------------------------


def test_120_fps_keeps_every_fourth_frame():
    np.testing.assert_array_equal(resample_indices(13, 120.0), [0, 4, 8, 12])
    np.testing.assert_array_equal(resample_indices(12, 120.0), [0, 4, 8])
    np.testing.assert_array_equal(resample_indices(7, 60.0), [0, 2, 4, 6])


def test_at_or_below_the_target_rate_every_frame_is_kept():
    np.testing.assert_array_equal(resample_indices(5, 30.0), np.arange(5))
    np.testing.assert_array_equal(resample_indices(5, 24.0), np.arange(5))
    assert resample_indices(0, 120.0).shape == (0,)


def test_non_integer_ratio_takes_the_frame_nearest_to_each_30_fps_instant():
    idx = resample_indices(101, 100.0)  # 1 s at 100 fps -> 31 instants k/30 s
    want = [int(np.floor(k * 100 / 30 + 0.5)) for k in range(31)]
    np.testing.assert_array_equal(idx, want)
    assert idx[-1] == 100 and np.all(np.diff(idx) >= 3)
    np.testing.assert_array_equal(resample_indices(10, 75.0), [0, 3, 5, 8])  # ties go later


def test_resampling_rejects_bad_rates():
    with pytest.raises(ValueError, match="fps"):
        resample_indices(10, 0.0)
    with pytest.raises(ValueError, match="target_fps"):
        resample_indices(10, 30.0, float("nan"))
    with pytest.raises(ValueError, match="fps"):
        FeatureConfig(fps=-1.0)


# --- extract_features -------------------------------------------------------------------------


def test_extract_features_decimates_body_scales_and_sketches(walk120):
    motion, bvh = walk120
    f = extract_features(bvh, name="walk.bvh")
    assert (f.frames, f.fps, f.format, f.source_joints) == (97, 120.0, "bvh", 24)
    assert f.n_frames_used == 25 and len(f.mapping) == 15
    kept = motion.canonical_positions()[::4]  # (25, 15, 3)
    body = estimate_body_size(kept)
    assert f.body_size_m == pytest.approx(body, rel=1e-6)
    gpd = compute_gpd(kept, length_scale_m=body)
    assert f.vgpd.shape == (N_GPD_FEATURES,) and f.vgpd.dtype == np.float64
    np.testing.assert_allclose(f.vgpd, compute_vgpd(gpd), rtol=1e-5, atol=1e-10)
    assert f.sketch.shape == (len(SKETCH_LEVELS), N_GPD_FEATURES) and f.sketch.dtype == np.float32
    np.testing.assert_allclose(f.sketch, compute_sketch(gpd), rtol=1e-4, atol=1e-6)


def test_a_query_skips_the_sketch_and_keeps_every_other_value(walk120):
    _, bvh = walk120
    stored = extract_features(bvh)
    query = extract_features(bvh, with_sketch=False)
    assert query.sketch is None and stored.sketch is not None
    np.testing.assert_array_equal(query.vector, stored.vector)
    np.testing.assert_array_equal(query.vgpd, stored.vgpd)
    assert (query.n_frames_used, query.body_size_m) == (stored.n_frames_used, stored.body_size_m)
    assert stored.require_sketch() is stored.sketch
    with pytest.raises(ValueError, match="with_sketch=False"):
        query.require_sketch()


def test_the_same_clip_as_asf_amc_gives_the_same_features(walk120):
    motion, bvh = walk120
    asf, amc = motion.to_asf_amc()
    from_bvh = extract_features(bvh)
    from_amc = extract_features(amc.encode(), skeleton=asf.encode(), fps=120.0)
    assert from_amc.format == "amc" and from_amc.n_frames_used == from_bvh.n_frames_used
    np.testing.assert_allclose(from_amc.vgpd, from_bvh.vgpd, rtol=1e-4, atol=1e-9)


def test_body_scaling_divides_length_variances_by_h_squared(walk120):
    _, bvh = walk120
    on = extract_features(bvh)
    off = extract_features(bvh, config=FeatureConfig(body_scale=False))
    h2 = on.body_size_m**2
    for name in ("J_c", "JJ_d", "JJ_o", "JL_d", "LL_a", "JP_d", "LP_a", "PP_a"):
        factor = h2 if name in LENGTHS else 1.0
        np.testing.assert_allclose(
            off.vgpd[block_slice(name)], on.vgpd[block_slice(name)] * factor, rtol=1e-9, atol=1e-14
        )


def test_body_scaling_removes_the_actors_size(walk120):
    motion, _ = walk120
    p = motion.canonical_positions()
    small, big = (
        features_from_canonical(canonical_of(p)),
        features_from_canonical(canonical_of(1.3 * p)),
    )
    assert big.body_size_m == pytest.approx(1.3 * small.body_size_m)
    np.testing.assert_allclose(big.vgpd, small.vgpd, rtol=1e-9, atol=1e-15)
    raw = FeatureConfig(body_scale=False)
    big_raw = features_from_canonical(canonical_of(1.3 * p), raw).vgpd
    small_raw = features_from_canonical(canonical_of(p), raw).vgpd
    sl = block_slice("JJ_d")
    np.testing.assert_allclose(big_raw[sl], 1.69 * small_raw[sl], rtol=1e-9, atol=1e-15)


def test_clip_without_frames_or_body_is_refused():
    with pytest.raises(MotionParseError, match="no frames"):
        features_from_canonical(canonical_of(np.zeros((0, 15, 3))))
    with pytest.raises(MotionParseError, match="1 after resampling"):
        features_from_canonical(canonical_of(np.ones((3, 15, 3)), fps=120.0))  # keeps frame 0
    with pytest.raises(MotionParseError, match="body size"):
        features_from_canonical(canonical_of(np.ones((4, 15, 3))))
    # Without body scaling a collapsed clip is a clip whose pose features are all constant; it is
    # refused only when it does not move at all (a still clip, like a single frame).
    with pytest.raises(MotionParseError, match="same pose"):
        features_from_canonical(canonical_of(np.ones((4, 15, 3))), FeatureConfig(body_scale=False))
    gliding = np.ones((4, 15, 3)) + np.arange(4.0)[:, None, None] * [0.1, 0.0, 0.0]
    f = features_from_canonical(canonical_of(gliding), FeatureConfig(body_scale=False))
    assert np.all(f.vgpd == 0.0)


def test_canonical_positions_decimate_to_the_viewer_rate(walk120):
    motion, bvh = walk120
    c = canonical_positions(bvh)
    assert c.fps == 30.0 and c.positions.shape == (25, 15, 3)
    np.testing.assert_allclose(c.positions, motion.canonical_positions()[::4], atol=1e-6)
    full = canonical_positions(bvh, fps=240.0)
    assert full.fps == 120.0 and full.positions.shape == (97, 15, 3)


# --- real data --------------------------------------------------------------------------------


@pytest.mark.realdata
@pytest.mark.slow
def test_every_dev_clip_yields_finite_features(dev_manifest):
    body_sizes = []
    for row in dev_manifest:
        f = extract_features(row["path"], skeleton=row["skeleton"] or None)
        where = row["path"]
        assert f.vgpd.shape == (N_GPD_FEATURES,) and np.isfinite(f.vgpd).all(), where
        assert np.all(f.vgpd >= 0), where
        assert np.isfinite(f.sketch).all() and np.all(np.diff(f.sketch, axis=0) >= 0), where
        assert f.frames == int(row["frames"]) and f.fps == pytest.approx(float(row["fps"]))
        assert f.n_frames_used == len(resample_indices(f.frames, f.fps)), where
        assert f.vgpd.max() > 0, where
        body_sizes.append(f.body_size_m)
    assert len(body_sizes) == len(dev_manifest) == 262
    assert min(body_sizes) > 0.9 and max(body_sizes) < 2.0  # people, in metres


@pytest.mark.realdata
@pytest.mark.parametrize("fmt", ["amc", "bvh"])
def test_real_clips_have_the_left_hip_on_plus_x_of_the_body_frame(dev_manifest, fmt):
    row = next(r for r in dev_manifest if r["format"] == fmt)
    c = canonical_positions(row["path"], skeleton=row["skeleton"] or None)
    jc = compute_gpd(c.positions)[:, block_slice("J_c")].reshape(-1, 15, 3)
    assert np.all(jc[:, 9, 0] > 0) and np.all(jc[:, 12, 0] < 0)  # lhip +x, rhip -x
    assert np.all(jc[:, 2, 1] > jc[:, 0, 1])  # the head above the root


def test_features_and_windows_match_the_separate_entry_points() -> None:
    data = generate("wave", seed=11, n_frames=200).to_bvh().encode()
    clip, windows = features_and_windows(data, format="bvh", name="take.bvh")
    alone = extract_features(data, format="bvh", name="take.bvh")
    scale = np.abs(alone.vector).max()
    assert np.abs(clip.vector - alone.vector).max() <= 1e-9 * scale
    np.testing.assert_array_equal(clip.sketch, alone.sketch)
    only = window_features(data, format="bvh", name="take.bvh")
    np.testing.assert_allclose(windows.vectors, only.vectors, rtol=0, atol=1e-12 * scale)
    assert windows.end_s.max() <= clip.n_frames_used / 30.0 + 1e-12


def test_window_features_honour_the_frame_budget() -> None:
    from kinemetric.errors import ClipTooLongError

    data = generate("walk", seed=2, n_frames=120).to_bvh().encode()
    with pytest.raises(ClipTooLongError, match="at most 100"):
        window_features(data, format="bvh", config=FeatureConfig(max_frames=100))
