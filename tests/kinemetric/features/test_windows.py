"""Windows of a take (segment search): frames, vectors, IoU and non-maximum suppression."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.features.descriptor import compute_descriptor, get_descriptor
from kinemetric.features.gpd import estimate_body_size
from kinemetric.features.stats import frame_statistics
from kinemetric.features.windows import (
    DEFAULT_WINDOWS,
    WindowSpec,
    compute_clip_and_windows,
    compute_windows,
    non_max_suppression,
    temporal_iou,
    window_frames,
)
from kinemetric.synth import generate

FPS = 30.0


def _take(n_frames: int, seed: int = 3, kind: str = "walk") -> np.ndarray:
    return generate(kind, seed=seed, n_frames=n_frames).canonical_positions()


def _reference(p: np.ndarray, a: int, b: int, body: float, desc: str = "motion") -> np.ndarray:
    """compute_descriptor on the window's frames alone."""
    stats = frame_statistics(p[a:b], length_scale_m=body, with_sketch=False)
    return compute_descriptor(desc, stats, p[a:b], body, FPS)


def _assert_blockwise_close(got: np.ndarray, want: np.ndarray, rtol: float) -> None:
    """Each block within ``rtol`` of the block's largest value (a relative, per-block bound)."""
    desc = get_descriptor("motion")
    for name, cols in desc.block_slices().items():
        ref = np.abs(want[cols]).max()
        err = np.abs(got[cols] - want[cols]).max()
        assert err <= rtol * ref + 1e-300, f"block {name}: error {err:.3g} vs scale {ref:.3g}"


def test_window_frames_cover_the_take_and_stay_inside() -> None:
    for n in (2, 29, 30, 31, 95, 361, 1000):
        starts, stops, scales = window_frames(n, FPS)
        assert (starts >= 0).all() and (stops <= n).all() and (stops > starts).all()
        for scale in np.unique(scales):
            sel = scales == scale
            covered = np.zeros(n, bool)
            for a, b in zip(starts[sel], stops[sel], strict=True):
                covered[a:b] = True
            assert covered.all(), (n, scale)


def test_short_take_gives_one_window_of_the_whole_take() -> None:
    p = _take(20)
    body = estimate_body_size(p)
    w = compute_windows(p, body, FPS)
    assert len(w) == 1
    assert w.start_s[0] == 0.0 and w.end_s[0] == pytest.approx(20 / FPS)
    assert w.scale_s[0] == pytest.approx(20 / FPS)
    _assert_blockwise_close(w.vectors[0], _reference(p, 0, 20, body), 1e-9)


def test_scales_longer_than_the_take_are_left_out() -> None:
    starts, stops, scales = window_frames(90, FPS, WindowSpec((1.0, 2.0, 4.0), 0.25))
    assert set(scales.tolist()) == {1.0, 2.0}
    assert (stops - starts).max() == 60


def test_each_window_is_the_descriptor_of_its_own_frames() -> None:
    p = _take(400, seed=5)
    body = estimate_body_size(p)
    w = compute_windows(p, body, FPS, spec=WindowSpec((1.0, 2.5), 0.3))
    starts = np.rint(w.start_s * FPS).astype(int)
    stops = np.rint(w.end_s * FPS).astype(int)
    rng = np.random.default_rng(0)
    for i in rng.choice(len(w), size=12, replace=False).tolist() + [0, len(w) - 1]:
        want = _reference(p, starts[i], stops[i], body)
        _assert_blockwise_close(w.vectors[i], want, 1e-9)


def test_windows_never_read_frames_outside_their_take() -> None:
    # Two takes glued: the windows of the first take alone never change when frames are added
    # after it, and those of the joined take that lie inside the first equal them.
    a, b = _take(150, seed=1), _take(150, seed=2, kind="squat")
    body = estimate_body_size(a)
    alone = compute_windows(a, body, FPS)
    joined = compute_windows(np.concatenate([a, b]), body, FPS)
    inside = joined.end_s <= 150 / FPS + 1e-12
    keys = {
        (round(s, 9), round(e, 9)): i
        for i, (s, e) in enumerate(zip(alone.start_s, alone.end_s, strict=True))
    }
    matched = 0
    for j in np.flatnonzero(inside):
        i = keys.get((round(joined.start_s[j], 9), round(joined.end_s[j], 9)))
        if i is not None:
            _assert_blockwise_close(joined.vectors[j], alone.vectors[i], 1e-9)
            matched += 1
    assert matched >= 10


def test_temporal_iou() -> None:
    iou = temporal_iou(np.array([0.0, 0.0, 0.0, 5.0]), np.array([2.0, 2.0, 1.0, 5.0]),
                       np.array([1.0, 2.0, 0.0, 5.0]), np.array([3.0, 4.0, 1.0, 6.0]))  # fmt: skip
    np.testing.assert_allclose(iou, [1 / 3, 0.0, 1.0, 0.0])


def _nms_brute(clip, s0, s1, d, k, thr):
    order = sorted((i for i in range(len(d)) if not np.isnan(d[i])), key=lambda i: (d[i], i))
    kept: list[int] = []
    for i in order:
        if len(kept) == k:
            break
        if any(clip[j] == clip[i] and temporal_iou(s0[i], s1[i], s0[j], s1[j]) > thr for j in kept):
            continue
        kept.append(i)
    return kept


@pytest.mark.parametrize("seed", range(8))
def test_nms_matches_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 300))
    clip = rng.integers(0, 4, size=n)
    s0 = rng.uniform(0, 20, size=n).round(1)
    s1 = s0 + rng.choice([1.0, 2.0, 4.0], size=n)
    d = rng.integers(0, 40, size=n).astype(float)  # many ties
    d[rng.random(n) < 0.05] = np.nan
    for k in (0, 1, 5, 50):
        for thr in (0.0, 0.3, 0.5, 1.0):
            got = non_max_suppression(clip, s0, s1, d, k, iou=thr).tolist()
            assert got == _nms_brute(clip, s0, s1, d, k, thr)


def test_nms_refuses_mismatched_inputs() -> None:
    with pytest.raises(ValueError, match="lengths"):
        non_max_suppression(np.zeros(3), np.zeros(3), np.ones(2), np.zeros(3), 2)
    with pytest.raises(ValueError, match="iou"):
        non_max_suppression(np.zeros(1), np.zeros(1), np.ones(1), np.zeros(1), 1, iou=2.0)


def test_window_spec_validation() -> None:
    with pytest.raises(ValueError, match="stride_frac"):
        WindowSpec((1.0,), 0.0)
    with pytest.raises(ValueError, match="scales_s"):
        WindowSpec((), 0.5)
    assert DEFAULT_WINDOWS.scales_s == tuple(sorted(DEFAULT_WINDOWS.scales_s))


def test_windows_across_chunks_equal_their_own_frames() -> None:
    # Small chunks: many windows straddle two chunks (sums merged by Chan's update).
    p = _take(700, seed=8, kind="run")
    body = estimate_body_size(p)
    _, w = compute_clip_and_windows(p, body, FPS, chunk_frames=100, with_sketch=False)
    starts = np.rint(w.start_s * FPS).astype(int)
    stops = np.rint(w.end_s * FPS).astype(int)
    crossing = np.flatnonzero(starts // 120 != (stops - 1) // 120)  # chunk = longest window
    assert crossing.size > 10
    for i in crossing[:: max(1, crossing.size // 10)].tolist():
        _assert_blockwise_close(w.vectors[i], _reference(p, starts[i], stops[i], body), 1e-9)


@pytest.mark.parametrize("n_frames", [150, 900])
def test_take_statistics_equal_frame_statistics(n_frames: int) -> None:
    # One chunk (150) and several (900 frames in chunks of 256, the sketch from sampled frames).
    p = _take(n_frames, seed=4)
    body = estimate_body_size(p)
    stats, _ = compute_clip_and_windows(p, body, FPS, chunk_frames=256, sketch_frames=400)
    want = frame_statistics(p, length_scale_m=body, chunk_frames=256, sketch_frames=400)
    assert stats.n_frames == want.n_frames
    np.testing.assert_allclose(stats.mean, want.mean, rtol=1e-9, atol=1e-12)
    scale = np.abs(want.variance).max()
    assert np.abs(stats.variance - want.variance).max() <= 1e-9 * scale
    np.testing.assert_allclose(stats.segment_means, want.segment_means, rtol=1e-9, atol=1e-12)
    assert stats.sketch is not None and want.sketch is not None
    np.testing.assert_array_equal(stats.sketch, want.sketch)
    got = compute_descriptor("motion", stats, p, body, FPS)
    _assert_blockwise_close(got, compute_descriptor("motion", want, p, body, FPS), 1e-9)


def test_prefix_and_gathered_small_blocks_agree() -> None:
    from kinemetric.features.windows import (
        _small_blocks_gathered,
        _small_blocks_prefix,
        _TakeFrames,
    )

    p = _take(500, seed=6, kind="turn")
    body = estimate_body_size(p)
    stats = frame_statistics(p, length_scale_m=body, with_sketch=False)
    assert stats.n_frames == 500
    from kinemetric.features.gpd import compute_gpd

    take = _TakeFrames.of(p, body, FPS, compute_gpd(p, length_scale_m=body)[:, :45])
    rng = np.random.default_rng(2)
    a = rng.integers(0, 480, size=60)
    b = np.minimum(a + rng.integers(8, 130, size=60), 500)
    names = {"root_motion", "joint_speed", "order"}
    fast = _small_blocks_prefix(names, take, a, b)
    slow = _small_blocks_gathered(names, take, a, b)
    for name in names:
        ref = np.abs(slow[name]).max(axis=1, keepdims=True)
        assert (np.abs(fast[name] - slow[name]) <= 1e-9 * ref + 1e-12).all(), name


def test_nms_over_many_hits_matches_brute_force() -> None:
    # More hits than the first sorted prefix, heavy overlaps: the prefix must grow.
    rng = np.random.default_rng(9)
    n = 3000
    clip = rng.integers(0, 2, size=n)
    s0 = rng.uniform(0, 5, size=n).round(2)
    s1 = s0 + 4.0
    d = rng.integers(0, 500, size=n).astype(float)
    for k in (1, 3, 10):
        got = non_max_suppression(clip, s0, s1, d, k, iou=0.1).tolist()
        assert got == _nms_brute(clip, s0, s1, d, k, 0.1)


def test_scale_mask_keeps_scales_near_the_query_and_never_none() -> None:
    from kinemetric.features.windows import scale_mask

    scales = np.array([1.0, 2.0, 4.0, 8.0, 16.0, 2.0])
    assert scale_mask(scales, 2.0, 1.5).tolist() == [False, True, False, False, False, True]
    assert scale_mask(scales, 3.0, 1.5).tolist() == [False, True, True, False, False, True]
    assert scale_mask(scales, 100.0, 1.5).tolist() == [False] * 4 + [True, False]
    assert scale_mask(scales, 0.1, 1.0).tolist() == [True] + [False] * 5
    with pytest.raises(ValueError, match="query_s"):
        scale_mask(scales, 0.0)


def _plane_valid(p: np.ndarray) -> np.ndarray:
    """Per plane and frame, whether GPD's plane guard accepts the frame's normal (10, n)."""
    from kinemetric.features.gpd import _T, PLANE_MIN_SINE, _cross, _norm

    P = np.ascontiguousarray(p.transpose(2, 1, 0))
    e1 = P[:, _T["plane_b"]] - P[:, _T["plane_a"]]
    e2 = P[:, _T["plane_c"]] - P[:, _T["plane_a"]]
    return _norm(_cross(e1, e2)) >= PLANE_MIN_SINE * _norm(e1) * _norm(e2)


def test_windows_of_a_real_take_equal_their_own_frames(dev_manifest) -> None:
    # Real clips chained: every window equals the descriptor of its own frames, including the
    # windows whose first frame has a degenerate plane (a straight leg: they take the window's own
    # fallback normal, not the take's earlier one).
    from kinemetric.pipeline import canonical_positions
    from kinemetric.synth_takes import chain_clips

    rows = [r for r in dev_manifest if r["format"] == "bvh"][::12][:8]
    clips = [canonical_positions(r["path"]).positions for r in rows]
    take = chain_clips(clips, [r["label"] for r in rows], FPS, seed=0)
    p = take.positions
    body = estimate_body_size(p)
    w = compute_windows(p, body, FPS)
    starts = np.rint(w.start_s * FPS).astype(int)
    stops = np.rint(w.end_s * FPS).astype(int)
    degenerate = ~_plane_valid(p)[:, starts].all(axis=0)
    assert 10 <= degenerate.sum() <= 0.5 * len(w)  # 44 of 345 windows here
    rng = np.random.default_rng(1)
    picked = np.concatenate(
        [np.flatnonzero(degenerate), rng.choice(np.flatnonzero(~degenerate), 30, replace=False)]
    )
    for i in picked.tolist():
        _assert_blockwise_close(w.vectors[i], _reference(p, starts[i], stops[i], body), 1e-9)


def test_windows_starting_on_a_straight_leg_take_their_own_fallback() -> None:
    # The left leg held straight (hip, knee, ankle collinear: plane (9, 10, 11) degenerate) over
    # frames 40-99 and 200-259: windows starting there see the plane's next valid normal, or none
    # at all (normal 0) when the leg stays straight to their end, as the window alone would.
    p = _take(360, seed=12).copy()
    for lo, hi in ((40, 100), (200, 260)):
        p[lo:hi, 10] = 0.5 * (p[lo:hi, 9] + p[lo:hi, 11])
    assert not _plane_valid(p)[2, 40:100].any()
    body = estimate_body_size(p)
    for dtype in (np.float64, np.float32):
        w = compute_windows(p, body, FPS, spec=WindowSpec((1.0, 3.0), 0.25), dtype=dtype)
        starts = np.rint(w.start_s * FPS).astype(int)
        stops = np.rint(w.end_s * FPS).astype(int)
        inside = np.flatnonzero(
            ((starts >= 40) & (starts < 100)) | ((starts >= 200) & (starts < 260))
        )
        never = inside[stops[inside] <= 100]  # the leg straight to the window's end
        assert inside.size >= 10 and never.size >= 2
        rtol = 1e-9 if dtype is np.float64 else 1e-6
        for i in inside.tolist():
            _assert_blockwise_close(
                w.vectors[i].astype(np.float64), _reference(p, starts[i], stops[i], body), rtol
            )


def test_windows_starting_on_two_straight_legs_take_their_own_fallbacks() -> None:
    # Both legs straight over overlapping frames (left 40-99, right 60-129): a window starting at
    # 60-99 has two degenerate planes whose leading runs end apart, so the angle between the two
    # legs' planes takes both windows' normals up to frame 100 and the right leg's alone after it.
    p = _take(300, seed=4).copy()
    for (hip, knee, ankle), (lo, hi) in (((9, 10, 11), (40, 100)), ((12, 13, 14), (60, 130))):
        p[lo:hi, knee] = 0.5 * (p[lo:hi, hip] + p[lo:hi, ankle])
    valid = _plane_valid(p)
    assert not valid[2, 40:100].any() and not valid[3, 60:130].any()
    body = estimate_body_size(p)
    w = compute_windows(p, body, FPS, spec=WindowSpec((1.0, 1.5, 3.0), 0.25))
    starts = np.rint(w.start_s * FPS).astype(int)
    stops = np.rint(w.end_s * FPS).astype(int)
    inside = np.flatnonzero((starts >= 40) & (starts < 130))
    both = inside[(starts[inside] >= 60) & (starts[inside] < 100)]
    assert both.size >= 4 and (stops[both] > 130).any() and (stops[both] <= 130).any()
    for i in inside.tolist():
        _assert_blockwise_close(w.vectors[i], _reference(p, starts[i], stops[i], body), 1e-9)
