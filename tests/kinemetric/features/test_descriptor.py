"""Clip descriptors: the paper's VGPD kept exact, and what the default ``motion`` descriptor sees.

Invariance tests (issue: a descriptor that sees where the body goes and in what order): under the
default descriptor a clip and its mirror image, and a clip and its time reversal, are far apart,
while under ``vgpd`` they coincide, as the paper defines it; translating a clip or turning it about
the vertical axis changes nothing (GPD measures heights from the floor, y = 0, so the clip moves
on the floor), and resampling it from 120 to 30 fps changes little. Distances
are measured on normalised vectors, relative to the median distance between different clips.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from kinemetric import synth
from kinemetric.errors import ClipTooLongError, MotionParseError
from kinemetric.features.descriptor import (
    DEFAULT_DESCRIPTOR,
    DESCRIPTORS,
    ROOT_MOTION_FEATURES,
    compute_descriptor,
    fit_descriptor_scale,
    get_descriptor,
)
from kinemetric.features.gpd import compute_gpd
from kinemetric.features.normalize import fit_scale
from kinemetric.features.sketch import compute_sketch
from kinemetric.features.stats import frame_statistics, pyramid_edges
from kinemetric.features.vgpd import compute_vgpd
from kinemetric.io import to_canonical
from kinemetric.pipeline import FeatureConfig, features_from_canonical

KINDS = ("walk", "run", "jump", "squat", "kick", "wave", "punch", "bow", "raise_hand", "turn")


def _canonical(kind: str, seed: int, fps: float = 30.0, **kw):
    return to_canonical(synth.generate(kind, seed=seed, fps=fps, **kw).to_motion())


def _with_positions(canonical, positions: np.ndarray):
    return dataclasses.replace(canonical, positions=np.ascontiguousarray(positions))


@pytest.fixture(scope="module")
def library():
    """Canonical clips of every synthetic kind, two seeds each."""
    return [_canonical(kind, seed) for kind in KINDS for seed in (1, 2)]


def _fitted(descriptor: str, clips):
    feats = [features_from_canonical(c, FeatureConfig(descriptor=descriptor)) for c in clips]
    X = np.stack([f.vector for f in feats])
    sketches = np.stack([f.require_sketch() for f in feats])
    counts = np.array([f.n_frames_used for f in feats])
    scale = fit_descriptor_scale(descriptor, X, sketches, counts)
    typical = float(np.median(pdist(X * scale)))
    return scale, typical


def _relative_distance(descriptor, scale, typical, a, b) -> float:
    config = FeatureConfig(descriptor=descriptor)
    xa = features_from_canonical(a, config).vector * scale
    xb = features_from_canonical(b, config).vector * scale
    return float(np.linalg.norm(xa - xb)) / typical


def _mirrored(canonical):
    p = canonical.positions.copy()
    p[..., 0] *= -1.0  # reflect left-right in the world; the joints keep their names
    return _with_positions(canonical, p)


def _reversed(canonical):
    return _with_positions(canonical, canonical.positions[::-1])


def _moved(canonical, angle: float = 1.1, shift=(3.0, 0.0, -5.0)):
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about the vertical axis
    return _with_positions(canonical, canonical.positions @ rot.T + np.asarray(shift))


def test_registry_names_versions_and_sizes():
    assert DEFAULT_DESCRIPTOR == "motion"
    assert get_descriptor("vgpd").key == "vgpd@1"
    motion = get_descriptor("motion@1")
    assert motion.n_features == 1683 + 1683 + len(ROOT_MOTION_FEATURES) + 45 + 225
    slices = motion.block_slices()
    assert list(slices) == ["vgpd", "pose_mean", "root_motion", "joint_speed", "order"]
    assert slices["vgpd"] == slice(0, 1683)
    assert motion.to_dict()["key"] == "motion@1"
    assert set(DESCRIPTORS) == {"vgpd", "motion"}


@pytest.mark.parametrize("bad", ["nope", "motion@2", "vgpd@0", "", 3])
def test_unknown_descriptor_or_version_is_refused(bad):
    with pytest.raises(ValueError, match="descriptor"):
        get_descriptor(bad)
    if isinstance(bad, str):
        with pytest.raises(ValueError):
            FeatureConfig(descriptor=bad)


def test_vgpd_descriptor_is_exactly_the_papers_vgpd(library):
    feats = [features_from_canonical(c, FeatureConfig(descriptor="vgpd")) for c in library[:6]]
    for f in feats:
        assert f.descriptor == "vgpd@1"
        np.testing.assert_array_equal(f.vector, f.vgpd)
    sketches = np.stack([f.sketch for f in feats])
    counts = np.array([f.n_frames_used for f in feats])
    X = np.stack([f.vector for f in feats])
    for norm in ("global_robust", "theoretical", "none"):
        ours = fit_descriptor_scale("vgpd", X, sketches, counts, norm)
        np.testing.assert_array_equal(ours, fit_scale(sketches, counts, norm)[0])


def test_motion_vector_starts_with_the_vgpd(library):
    f = features_from_canonical(library[0])
    assert f.descriptor == "motion@1"
    np.testing.assert_array_equal(f.vector[:1683], f.vgpd)
    assert np.all(np.isfinite(f.vector))


def test_block_weights_set_each_blocks_share_of_the_distance(library):
    desc = get_descriptor("motion")
    feats = [features_from_canonical(c) for c in library]
    X = np.stack([f.vector for f in feats])
    scale = fit_descriptor_scale(
        desc, X, np.stack([f.sketch for f in feats]), np.array([f.n_frames_used for f in feats])
    )
    Z = X * scale
    for block, sl in zip(desc.blocks, desc.block_slices().values(), strict=True):
        part = Z[:, sl] - Z[:, sl].mean(axis=0)
        assert (part**2).sum(axis=1).mean() == pytest.approx(block.weight, rel=1e-9)


def test_mirror_and_time_reversal_are_seen_by_motion_not_by_vgpd(library):
    walk = _canonical("walk", 7)
    wave = _canonical("wave", 7, side="Left")  # one-sided and in place: only the pose tells
    vgpd = _fitted("vgpd", library)
    motion = _fitted("motion", library)
    for clip in (walk, wave):
        for transform in (_mirrored, _reversed):
            assert _relative_distance("vgpd", *vgpd, clip, transform(clip)) < 1e-6
            assert _relative_distance("motion", *motion, clip, transform(clip)) > 0.1


def test_translation_and_turning_about_the_vertical_change_nothing(library):
    scale, typical = _fitted("motion", library)
    for kind in ("walk", "turn", "kick"):
        clip = _canonical(kind, 3)
        assert _relative_distance("motion", scale, typical, clip, _moved(clip)) < 1e-6


def test_resampling_120_to_30_fps_changes_little(library):
    scale, typical = _fitted("motion", library)
    for kind in ("walk", "jump", "wave"):
        fast = _canonical(kind, 4, fps=120.0)
        slow = _canonical(kind, 4, fps=30.0)
        assert _relative_distance("motion", scale, typical, fast, slow) < 0.1


def test_root_motion_tells_the_walking_directions_apart():
    clip = _canonical("walk", 5)
    config = FeatureConfig()
    sl = get_descriptor("motion").block_slices()["root_motion"]
    names = {n: i for i, n in enumerate(ROOT_MOTION_FEATURES)}
    forward = features_from_canonical(clip, config).vector[sl]
    backward = features_from_canonical(_reversed(clip), config).vector[sl]
    assert forward[names["forward_speed_mean"]] > 0.2
    assert backward[names["forward_speed_mean"]] == pytest.approx(
        -forward[names["forward_speed_mean"]], rel=0.05
    )
    assert (
        forward[names["travel_direction_cos"]]
        > 0.9
        > -0.9
        > backward[names["travel_direction_cos"]]
    )


def _root_motion(canonical) -> dict[str, float]:
    sl = get_descriptor("motion").block_slices()["root_motion"]
    values = features_from_canonical(canonical).vector[sl]
    return dict(zip(ROOT_MOTION_FEATURES, values.tolist(), strict=True))


def _chest_turned(canonical, angle: float):
    """The clip with the joints above the root (neck to wrists) turned about the root's vertical."""
    p = canonical.positions.copy()
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about +y
    root = p[:, :1]
    p[:, 1:9] = (p[:, 1:9] - root) @ rot.T + root  # neck, head, shoulders, elbows, wrists
    return _with_positions(canonical, p)


def test_travel_direction_is_relative_to_the_chest_not_the_hips():
    # A walk with the chest kept turned 25 degrees to one side, as actors play a walk to the left:
    # its travel leaves the chest's facing at 25 degrees, while the hips still face the travel.
    walk = _canonical("walk", 5)
    straight = _root_motion(walk)
    assert straight["travel_direction_cos"] > 0.99
    assert abs(straight["travel_direction_sin"]) < 0.05
    for angle in (-0.44, 0.44):  # 25 degrees each way
        turned = _root_motion(_chest_turned(walk, angle))
        # a chest turned by +angle (counter-clockwise from above) sees the travel at -angle
        assert turned["travel_direction_cos"] == pytest.approx(np.cos(angle), abs=0.03)
        assert turned["travel_direction_sin"] == pytest.approx(-np.sin(angle), abs=0.05)
        # the velocities in the hips' frame do not move
        assert turned["lateral_speed_mean"] == pytest.approx(straight["lateral_speed_mean"])
        assert turned["forward_speed_mean"] == pytest.approx(straight["forward_speed_mean"])


def test_an_in_place_motion_drifting_slowly_has_no_travel_direction():
    # 0.1 body sizes / s (about 0.17 m/s) is a shuffle, not a walk: its direction would be noise.
    wave = _canonical("wave", 3)
    body = features_from_canonical(wave).body_size_m
    t = np.arange(wave.n_frames) / wave.fps
    for speed in (0.1, 0.14):
        p = wave.positions.copy()
        p[..., 0] += speed * body * t[:, None]
        rm = _root_motion(_with_positions(wave, p))
        assert rm["horizontal_speed_mean"] > 0.05
        assert rm["travel_direction_cos"] == 0.0 and rm["travel_direction_sin"] == 0.0
    p = wave.positions.copy()
    p[..., 0] += 0.6 * body * t[:, None]  # a walking speed: the full direction
    rm = _root_motion(_with_positions(wave, p))
    assert np.hypot(rm["travel_direction_cos"], rm["travel_direction_sin"]) == pytest.approx(1.0)


def test_chunked_statistics_match_the_whole_clip():
    rng = np.random.default_rng(0)
    clip = _canonical("walk", 6, n_frames=700)
    p = clip.positions + rng.normal(scale=0.01, size=clip.positions.shape)
    whole = frame_statistics(p, 1.7)
    chunked = frame_statistics(p, 1.7, chunk_frames=128, sketch_frames=10_000)
    gpd = compute_gpd(p, length_scale_m=1.7)
    np.testing.assert_allclose(whole.variance, compute_vgpd(gpd), rtol=0, atol=0)
    np.testing.assert_allclose(chunked.variance, whole.variance, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(chunked.mean, whole.mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(chunked.segment_means, whole.segment_means, atol=1e-12)
    np.testing.assert_array_equal(chunked.sketch, compute_sketch(gpd))
    # A longer clip's sketch comes from evenly spaced frames: every second one here.
    sampled = frame_statistics(p, 1.7, chunk_frames=128, sketch_frames=350)
    width = whole.sketch[-1] - whole.sketch[0]
    inner = np.abs(sampled.sketch - whole.sketch)[1:-1]
    assert np.median(inner) < 0.01 * np.median(width)
    relative = inner[:, width > 1e-6] / width[width > 1e-6]
    assert np.quantile(relative, 0.99) < 0.1


@pytest.mark.parametrize("n_frames", [1, 2, 5, 601])
def test_statistics_of_one_piece_are_the_direct_ones(n_frames):
    p = _canonical("walk", 12, n_frames=max(n_frames, 2)).positions[:n_frames]
    gpd = compute_gpd(p, length_scale_m=1.7)
    stats = frame_statistics(p, 1.7)
    np.testing.assert_array_equal(stats.variance, compute_vgpd(gpd))  # the VGPD bit for bit
    np.testing.assert_array_equal(stats.mean, gpd.mean(axis=0))
    direct = np.stack([gpd[a:b].mean(axis=0) for a, b in pyramid_edges(n_frames)])
    np.testing.assert_allclose(stats.segment_means, direct, rtol=1e-13, atol=1e-14)
    np.testing.assert_array_equal(stats.sketch, compute_sketch(gpd))
    bare = frame_statistics(p, 1.7, with_sketch=False)
    assert bare.sketch is None
    np.testing.assert_array_equal(bare.variance, stats.variance)
    np.testing.assert_array_equal(bare.segment_means, stats.segment_means)
    chunked = frame_statistics(p, 1.7, chunk_frames=2, with_sketch=False)
    assert chunked.sketch is None
    np.testing.assert_allclose(chunked.variance, stats.variance, rtol=1e-9, atol=1e-12)


GOLDEN = Path(__file__).resolve().parents[2] / "data" / "walk180_golden.npz"


def test_statistics_and_descriptor_keep_the_values_of_the_reference_implementation():
    # walk180_golden.npz was written by the implementation before the speed-up (commit 13b8bb8:
    # np.arctan2 angles, projection distances, float64 sort for the sketch, one pass per summary)
    # from a 180-frame synthetic walk (seed 0, 30 fps; positions stored as float32): its motion@1
    # vector (whose first 1683 values are the vgpd@1 vector) and every 11th feature's sketch.
    # Only round-off may move them: values of order 1 by a few 1e-16, a float32 sketch value by
    # at most one float32 ulp of its feature's largest value.
    ref = np.load(GOLDEN)
    p = ref["positions"].astype(np.float64)
    body = float(ref["body_size_m"])
    stats = frame_statistics(p, body)
    motion = compute_descriptor("motion", stats, p, body, 30.0)
    np.testing.assert_allclose(motion, ref["motion"], rtol=1e-13, atol=1e-14)
    np.testing.assert_array_equal(compute_descriptor("vgpd", stats, p, body, 30.0), motion[:1683])
    sketch = stats.sketch[:, ref["sketch_columns"]].astype(np.float64)
    want = ref["sketch"].astype(np.float64)
    ulp = np.spacing(np.abs(ref["sketch"]).max(axis=0)).astype(np.float64)
    assert np.all(np.abs(sketch - want) <= ulp)
    np.testing.assert_array_equal(sketch[[0, -1]], want[[0, -1]])  # minimum and maximum exactly


def test_pyramid_edges_cover_the_clip_once_per_level():
    for n in (1, 2, 5, 600, 601):
        edges = pyramid_edges(n)
        assert len(edges) == 5
        halves, thirds = edges[:2], edges[2:]
        assert halves[0][0] == 0 and halves[-1][1] == n
        assert thirds[0][0] == 0 and thirds[-1][1] == n
        assert all(b > a for a, b in edges)


def test_compute_descriptor_matches_the_pipeline(library):
    clip = library[3]
    f = features_from_canonical(clip)
    stats = frame_statistics(clip.positions, f.body_size_m)
    np.testing.assert_array_equal(
        compute_descriptor("motion", stats, clip.positions, f.body_size_m, 30.0), f.vector
    )


def test_scale_is_zero_for_a_block_that_never_varies(library):
    clip = library[0]
    feats = [features_from_canonical(clip) for _ in range(3)]
    X = np.stack([f.vector for f in feats])
    scale = fit_descriptor_scale(
        "motion", X, np.stack([f.sketch for f in feats]), np.array([feats[0].n_frames_used] * 3)
    )
    assert np.all(scale == 0.0)


@pytest.mark.parametrize(
    ("value", "frame"), [(1e25, 17), (1e160, 3), (float("inf"), 40), (float("nan"), 0)]
)
def test_absurd_positions_are_refused_naming_the_frame(value, frame):
    clip = _canonical("walk", 8, fps=120.0)
    p = clip.positions.copy()
    p[frame * 4, 0, 1] = value  # a kept frame of the 120 -> 30 fps decimation
    with pytest.raises(MotionParseError, match="joint position") as info:
        features_from_canonical(_with_positions(clip, p))
    assert info.value.frame == frame * 4


def test_a_still_clip_is_refused_like_a_single_frame():
    clip = _canonical("walk", 9)
    still = np.repeat(clip.positions[:1], 50, axis=0)
    with pytest.raises(MotionParseError, match="same pose"):
        features_from_canonical(_with_positions(clip, still))


def test_max_frames_refuses_a_longer_clip_before_any_work():
    clip = _canonical("walk", 10, fps=120.0, n_frames=1200)  # 300 frames at 30 fps
    assert features_from_canonical(clip, FeatureConfig(max_frames=300)).n_frames_used == 300
    with pytest.raises(ClipTooLongError, match="at most 299"):
        features_from_canonical(clip, FeatureConfig(max_frames=299))
    with pytest.raises(ValueError, match="max_frames"):
        FeatureConfig(max_frames=1)


def test_a_text_file_with_too_many_frames_is_refused_before_parsing(monkeypatch):
    from kinemetric import pipeline
    from kinemetric.pipeline import extract_features, frames_upper_bound

    bvh = synth.generate("walk", seed=11, fps=30.0, n_frames=120).to_bvh().encode()
    assert frames_upper_bound(bvh) == 120
    assert frames_upper_bound(bvh, "c3d") is None

    def no_parse(*args, **kwargs):
        raise AssertionError("the reader must not run")

    monkeypatch.setattr(pipeline, "load_motion", no_parse)
    with pytest.raises(ClipTooLongError, match="up to 120 frames"):
        extract_features(bvh, name="walk.bvh", config=FeatureConfig(max_frames=29))
    monkeypatch.undo()
    assert extract_features(bvh, config=FeatureConfig(max_frames=120)).n_frames_used == 120


def test_an_npz_declaring_too_many_frames_is_refused_before_loading(monkeypatch):
    # A compressed NPZ can declare far more frames than its bytes: the header says how many,
    # and the cap is applied before the array is inflated (an attack sent 1.5 h at 120 fps in
    # 38 MB, refused only after 11.6 s and 820 MB).
    from kinemetric import pipeline
    from kinemetric.io.joints import npz_frame_count, write_joint_array_npz
    from kinemetric.pipeline import extract_features, frames_upper_bound

    motion = synth.generate("walk", seed=11, fps=30.0, n_frames=120).to_motion()
    npz = write_joint_array_npz(motion)
    assert npz_frame_count(npz) == frames_upper_bound(npz) == 120
    assert npz_frame_count(b"PK\x03\x04 not a zip") is None and npz_frame_count(b"{}") is None

    def no_parse(*args, **kwargs):
        raise AssertionError("the reader must not run")

    monkeypatch.setattr(pipeline, "load_motion", no_parse)
    with pytest.raises(ClipTooLongError, match="up to 120 frames"):
        extract_features(npz, name="walk.npz", config=FeatureConfig(max_frames=29))
    monkeypatch.undo()
    assert extract_features(npz, config=FeatureConfig(max_frames=120)).n_frames_used == 120


def test_canonical_positions_applies_the_frame_cap(monkeypatch):
    # What range queries and refinement parse a stored take with: the service's cap holds there
    # too (before, its max_frames reached no reader).
    from kinemetric.pipeline import canonical_positions

    bvh = synth.generate("walk", seed=11, fps=120.0, n_frames=480).to_bvh().encode()
    assert canonical_positions(bvh, max_frames=120).positions.shape[0] == 120  # 4 s at 30 fps
    with pytest.raises(ClipTooLongError, match="at most 119"):
        canonical_positions(bvh, max_frames=119)
    with pytest.raises(ClipTooLongError, match="up to 480 frames"):  # before parsing
        canonical_positions(bvh, max_frames=100)
