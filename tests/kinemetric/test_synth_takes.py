"""Chained takes: ground truth, alignment and blends; segment search finds each clip in its take."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.features.descriptor import compute_descriptor, fit_descriptor_scale
from kinemetric.features.gpd import estimate_body_size
from kinemetric.features.stats import frame_statistics
from kinemetric.features.windows import (
    WindowSpec,
    compute_windows,
    non_max_suppression,
    temporal_iou,
)
from kinemetric.synth import generate
from kinemetric.synth_takes import chain_clips, synthetic_take

FPS = 30.0


def _clip(kind: str, seed: int, n: int) -> np.ndarray:
    return generate(kind, seed=seed, n_frames=n).canonical_positions()


def test_pieces_tile_the_take_with_their_blends() -> None:
    clips = [_clip("walk", 1, 90), _clip("squat", 2, 60), _clip("wave", 3, 120)]
    take = chain_clips(clips, ["walk", "squat", "wave"], FPS, seed=4)
    pieces = take.pieces
    assert [p.label for p in pieces] == ["walk", "squat", "wave"]
    assert pieces[0].start_s == 0.0 and pieces[-1].end_s == pytest.approx(take.duration_s)
    for p, c in zip(pieces, clips, strict=True):
        assert p.end_s - p.start_s == pytest.approx(c.shape[0] / FPS)  # every frame of the clip
    for a, b in zip(pieces[:-1], pieces[1:], strict=True):
        blend = a.end_s - b.start_s
        assert 0.3 - 1e-9 <= blend <= 0.5 + 1e-9  # the cross-fade
    assert take.n_frames == sum(c.shape[0] for c in clips) - round(
        sum(a.end_s - b.start_s for a, b in zip(pieces[:-1], pieces[1:], strict=True)) * FPS
    )


def test_outside_the_blends_each_piece_is_its_clip_rigidly_moved() -> None:
    clips = [_clip("walk", 1, 90), _clip("jump", 2, 90)]
    take = chain_clips(clips, ["walk", "jump"], FPS, seed=0)
    a, b = take.pieces
    np.testing.assert_array_equal(take.positions[: round(b.start_s * FPS)],
                                  clips[0][: round(b.start_s * FPS)])  # fmt: skip
    # The second clip after the blend: a turn about +Y and a horizontal move, so every
    # pairwise joint distance and every height is kept.
    start, blend = round(b.start_s * FPS), round((a.end_s - b.start_s) * FPS)
    moved = take.positions[start + blend :]
    orig = clips[1][blend:]
    np.testing.assert_allclose(moved[..., 1], orig[..., 1], atol=1e-12)
    d_moved = np.linalg.norm(moved[:, :, None] - moved[:, None], axis=-1)
    d_orig = np.linalg.norm(orig[:, :, None] - orig[:, None], axis=-1)
    np.testing.assert_allclose(d_moved, d_orig, atol=1e-9)
    # Root-aligned: no jump of the root where the new clip takes over.
    step = np.linalg.norm(np.diff(take.positions[:, 0, [0, 2]], axis=0), axis=1)
    assert step.max() < 0.2


def test_synthetic_take_is_seeded() -> None:
    a, b = (
        synthetic_take(3, kinds=("walk", "bow", "kick")),
        synthetic_take(3, kinds=("walk", "bow", "kick")),
    )
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.pieces == b.pieces
    assert sorted(p.label for p in a.pieces) == ["bow", "kick", "walk"]


def test_chain_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="empty"):
        chain_clips([], [], FPS)
    with pytest.raises(ValueError, match="labels"):
        chain_clips([_clip("walk", 1, 30)], ["a", "b"], FPS)
    with pytest.raises(ValueError, match="shape"):
        chain_clips([np.zeros((1, 15, 3))], ["a"], FPS)


def test_each_clip_finds_its_own_range_in_the_take() -> None:
    # Library-level segment search: each clip's own descriptor (computed on the clip alone, before
    # it was moved into the take) must find, as its best hit after suppression, a window of the
    # right piece with IoU >= 0.5 against the piece's range.
    kinds = ("walk", "squat", "wave", "jump", "bow", "kick", "punch", "raise_hand")
    clips = [_clip(kind, 10 + i, 120) for i, kind in enumerate(kinds)]
    take = chain_clips(clips, list(kinds), FPS, seed=1)
    body = estimate_body_size(take.positions)
    spec = WindowSpec((2.0, 4.0), 0.25)
    w = compute_windows(take.positions, body, FPS, spec=spec)
    queries = []
    for c in clips:
        stats = frame_statistics(c, length_scale_m=body, with_sketch=False)
        queries.append(compute_descriptor("motion", stats, c, body, FPS))
    scale = fit_descriptor_scale("motion", np.vstack([w.vectors, queries]), None, None)
    emb = w.vectors * scale
    for piece, q in zip(take.pieces, queries, strict=True):
        d = ((emb - q * scale) ** 2).sum(axis=1)
        best = non_max_suppression(np.zeros(len(w)), w.start_s, w.end_s, d, 1)[0]
        iou = temporal_iou(w.start_s[best], w.end_s[best], piece.start_s, piece.end_s)
        assert iou >= 0.5, (piece.label, w.start_s[best], w.end_s[best], piece)


def test_real_clips_find_their_own_range_in_a_take(dev_manifest) -> None:
    # The same on real dev clips (one BVH clip of each of 8 classes, 2-6 s), with the default
    # windows and the default duration matching of a search.
    from kinemetric.features.windows import DEFAULT_WINDOWS, scale_mask
    from kinemetric.pipeline import canonical_positions

    chosen, clips, labels = set(), [], []
    for row in dev_manifest:
        if row["format"] != "bvh" or row["label"] in chosen:
            continue
        if not 2.0 <= int(row["frames"]) / float(row["fps"]) <= 6.0:
            continue
        chosen.add(row["label"])
        clips.append(canonical_positions(row["path"]).positions)
        labels.append(row["label"])
        if len(clips) == 8:
            break
    take = chain_clips(clips, labels, FPS, seed=2)
    body = estimate_body_size(take.positions)
    w = compute_windows(take.positions, body, FPS, spec=DEFAULT_WINDOWS)
    queries = []
    for c in clips:
        stats = frame_statistics(c, length_scale_m=body, with_sketch=False)
        queries.append(compute_descriptor("motion", stats, c, body, FPS))
    scale = fit_descriptor_scale("motion", np.vstack([w.vectors, queries]), None, None)
    emb = w.vectors * scale
    for piece, q, c in zip(take.pieces, queries, clips, strict=True):
        d = ((emb - q * scale) ** 2).sum(axis=1)
        d[~scale_mask(w.scale_s, c.shape[0] / FPS)] = np.nan
        best = non_max_suppression(np.zeros(len(w)), w.start_s, w.end_s, d, 1)[0]
        iou = temporal_iou(w.start_s[best], w.end_s[best], piece.start_s, piece.end_s)
        assert iou >= 0.5, (piece.label, w.start_s[best], w.end_s[best], piece)


def test_blends_keep_every_bone_between_its_two_lengths() -> None:
    # A linear mix of positions shrinks a limb swinging the other way; the bone-wise blend keeps
    # each bone's length between the two clips' and its direction a unit mix of theirs.
    from kinemetric.io.skeleton import CANONICAL_PARENTS
    from kinemetric.synth_takes import blend_poses

    rng = np.random.default_rng(0)
    a = _clip("walk", 1, 40)
    b = _clip("kick", 2, 40) * 1.1  # another body size
    b[:, 4:6] = 2 * b[:, 3:4] - b[:, 4:6]  # the left arm pointing the other way
    w = np.sort(rng.uniform(size=40))
    out = blend_poses(a, b, w)
    np.testing.assert_allclose(out[:, 0], (1 - w[:, None]) * a[:, 0] + w[:, None] * b[:, 0])
    for j, p in enumerate(CANONICAL_PARENTS):
        if p < 0:
            continue
        la, lb, lo = (np.linalg.norm(x[:, j] - x[:, p], axis=1) for x in (a, b, out))
        np.testing.assert_allclose(lo, (1 - w) * la + w * lb, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(blend_poses(a, b, np.zeros(40)), a, atol=1e-12)
    np.testing.assert_allclose(blend_poses(a, b, np.ones(40)), b, atol=1e-12)
    # In a take: no bone in a blend shorter than that bone ever is in either clip.
    clips = [_clip("walk", 1, 90), _clip("kick", 2, 90)]
    take = chain_clips(clips, ["walk", "kick"], FPS, seed=0)
    blend = slice(round(take.pieces[1].start_s * FPS), round(take.pieces[0].end_s * FPS))
    for j, p in enumerate(CANONICAL_PARENTS):
        if p >= 0:
            shortest = min(np.linalg.norm(c[:, j] - c[:, p], axis=1).min() for c in clips)
            got = np.linalg.norm(take.positions[blend, j] - take.positions[blend, p], axis=1)
            assert got.min() >= shortest - 1e-9, (j, got.min(), shortest)
    # The root travels by mixed steps: never faster than the faster of the two clips (a mix of
    # two positions running apart, one clip standing and one running, would overshoot).
    clips = [_clip("bow", 1, 90), _clip("run", 2, 90)]
    take = chain_clips(clips, ["bow", "run"], FPS, seed=0)
    speed = [np.linalg.norm(np.diff(x[:, 0, ::2], axis=0), axis=1).max() for x in clips]
    steps = np.linalg.norm(np.diff(take.positions[:, 0, ::2], axis=0), axis=1)
    assert steps.max() <= max(speed) + 1e-9
