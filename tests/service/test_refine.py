"""The second stage of segment search (service.core.refine): budget, unreadable clips, cache."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from kinemetric.features.gpd import estimate_body_size
from kinemetric.features.windows import range_vectors
from kinemetric.synth_takes import synthetic_take
from service.core.refine import FramesCache, TakeFrames, refine_hits
from service.core.window_index import WindowHits

FPS = 30.0


def _frames() -> TakeFrames:
    p = synthetic_take(1).positions[:900]
    return TakeFrames(p, FPS, estimate_body_size(p))


def _setup() -> tuple[TakeFrames, WindowHits, Callable[[np.ndarray], np.ndarray]]:
    take = _frames()
    target = range_vectors(take.positions, take.scale, FPS, [300], [396])[0]

    def score(raw: np.ndarray) -> np.ndarray:
        return np.linalg.norm(raw - target, axis=1)

    starts = np.array([10.4, 0.0, 20.0, 25.0])  # the first is 12 frames off the query's range
    ends = starts + 3.0
    first = score(range_vectors(take.positions, take.scale, FPS, starts * FPS, ends * FPS))
    order = np.argsort(first)
    hits = WindowHits(["c_a"] * 4, starts[order], ends[order], first[order])
    return take, hits, score


def test_refined_hit_moves_to_the_range_and_the_answer_stays_sorted() -> None:
    take, hits, score = _setup()
    out = refine_hits(hits, lambda cid: take, score, k=4, candidates=4, descriptor="motion@1",
                      iou=0.5)  # fmt: skip
    assert out.refined == 4 and out.frames > 0
    assert out.hits.start_s[0] == 10.0 and out.hits.end_s[0] == 13.2
    assert out.hits.distances[0] < 1e-6
    assert list(out.hits.distances) == sorted(out.hits.distances)
    assert (out.hits.distances <= np.sort(hits.distances) + 1e-12).all()


def test_budget_and_unreadable_clips_leave_hits_unrefined() -> None:
    take, hits, score = _setup()
    none = refine_hits(hits, lambda cid: None, score, k=4, candidates=4, descriptor="motion@1",
                       iou=0.5)  # fmt: skip
    assert none.refined == 0 and none.frames == 0
    np.testing.assert_array_equal(none.hits.distances, hits.distances)
    one = refine_hits(hits, lambda cid: take, score, k=4, candidates=4, descriptor="motion@1",
                      iou=0.5, frame_budget=130)  # fmt: skip
    assert one.refined == 1 and one.frames <= 130  # one 3 s neighbourhood: 90 + 2 * 18 frames
    assert list(one.hits.distances) == sorted(one.hits.distances)


def test_exclude_keeps_refined_ranges_out_of_the_query_range() -> None:
    take, hits, score = _setup()
    out = refine_hits(hits, lambda cid: take, score, k=4, candidates=4, descriptor="motion@1",
                      iou=0.5, exclude=("c_a", 13.0, 14.0))  # fmt: skip
    for a, b in zip(out.hits.start_s, out.hits.end_s, strict=True):
        assert (
            b <= 13.0 + 1e-9
            or a >= 14.0 - 1e-9
            or (a, b) in set(zip(hits.start_s, hits.end_s, strict=True))
        )


def test_frames_cache_is_bounded_in_bytes() -> None:
    take = _frames()
    cache = FramesCache(max_bytes=2 * take.nbytes)
    loads: list[str] = []

    def load(name: str):
        def run() -> TakeFrames:
            loads.append(name)
            return take

        return run

    for name in ("a", "b", "a", "c", "a", "b"):
        assert cache.get((name,), load(name)) is take
    assert loads == ["a", "b", "c", "b"]  # b was the least recently used when c came


def test_budgets_are_checked_before_a_take_is_parsed() -> None:
    take, hits, score = _setup()
    hits = WindowHits(["c_a", "c_b", "c_c", "c_d"], hits.start_s, hits.end_s, hits.distances)
    parsed: list[str] = []

    def frames_of(cid: str) -> TakeFrames:
        parsed.append(cid)
        return take

    out = refine_hits(hits, frames_of, score, k=4, candidates=4, descriptor="motion@1",
                      iou=0.5, frame_budget=130, fps=FPS)  # fmt: skip
    assert parsed == ["c_a"] and out.refined == 1  # the second hit's 126 frames would pass 130
    parsed.clear()
    out = refine_hits(hits, frames_of, score, k=4, candidates=4, descriptor="motion@1",
                      iou=0.5, parse_cost=lambda cid: 1000, parse_budget=2500)  # fmt: skip
    assert parsed == ["c_a", "c_b"] and out.refined == 2


def test_out_of_memory_leaves_a_hit_unrefined_and_refined_counts_kept_hits() -> None:
    take, hits, score = _setup()

    def scarce(raw: np.ndarray) -> np.ndarray:
        raise MemoryError

    out = refine_hits(hits, lambda cid: take, scarce, k=4, candidates=4, descriptor="motion@1",
                      iou=0.5)  # fmt: skip
    assert out.refined == 0 and out.frames == 0
    np.testing.assert_array_equal(out.hits.distances, hits.distances)
    one = refine_hits(hits, lambda cid: take, score, k=1, candidates=4, descriptor="motion@1",
                      iou=0.5)  # fmt: skip
    assert len(one.hits.clip_ids) == 1 and one.refined == 1  # 4 refined, 1 kept
