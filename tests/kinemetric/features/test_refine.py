"""Query-time refinement of segment hits: descriptors of arbitrary ranges, the neighbourhood."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.features.gpd import estimate_body_size
from kinemetric.features.refine import RefineGrid, neighbourhood, refine_hit
from kinemetric.features.windows import range_vectors
from kinemetric.synth_takes import synthetic_take
from tests.kinemetric.features.test_windows import FPS, _reference


def _take() -> np.ndarray:
    return synthetic_take(2).positions[:900]


def test_range_vectors_are_the_descriptors_of_the_ranges_alone() -> None:
    p = _take()
    body = estimate_body_size(p)
    rng = np.random.default_rng(0)
    a = rng.integers(0, 800, size=12)
    b = a + rng.integers(4, 100, size=12)  # off any grid, short ones (< 8: gathered) included
    got = range_vectors(p, body, FPS, a, b)
    for i in range(a.size):  # round-off: up to 2e-9 of the root_motion block here
        want = _reference(p, int(a[i]), int(b[i]), body)
        np.testing.assert_allclose(got[i], want, rtol=0, atol=1e-8 * np.abs(want).max())
    # A slice of the take gives the same vectors (what a refinement computes on).
    lo = int(a.min())
    again = range_vectors(p[lo : int(b.max())], body, FPS, a - lo, b - lo)
    np.testing.assert_allclose(again, got, rtol=0, atol=1e-8 * np.abs(got).max())


def test_range_vectors_refuse_bad_ranges() -> None:
    p = _take()
    for a, b in (([5], [6]), ([-1], [10]), ([10], [901]), ([1, 2], [10])):
        with pytest.raises(ValueError):
            range_vectors(p, 1.7, FPS, a, b)


def test_neighbourhood_holds_the_hit_and_stays_inside() -> None:
    a, b = neighbourhood(10, 74, 80, RefineGrid(steps=4))
    assert ((a == 10) & (b == 74)).any()
    assert a.min() >= 0 and b.max() <= 80 and (b - a >= 8).all()
    assert len(set(zip(a.tolist(), b.tolist(), strict=True))) == a.size  # distinct
    step = 4  # 64 / 16
    assert a.max() == 10 + 4 * step and b.min() == 74 - 4 * step  # 4 steps either way
    assert a.min() == 0 and b.max() == 80  # clipped to the take
    a2, b2 = neighbourhood(10, 74, 80, max_frames=64, avoid=(0.0, 9.0))
    assert (b2 - a2 <= 64).all() and (a2 >= 9).all()
    with pytest.raises(ValueError):
        neighbourhood(70, 90, 80)
    with pytest.raises(ValueError):
        RefineGrid(steps=-1)


def test_refine_hit_finds_the_range_a_query_was_cut_from() -> None:
    p = _take()
    body = estimate_body_size(p)
    true = (300, 396)  # the query: frames 300-396 of the take
    target = range_vectors(p, body, FPS, [true[0]], [true[1]])[0]

    def score(raw: np.ndarray) -> np.ndarray:
        return np.linalg.norm(raw - target, axis=1)

    hit = (312, 402)  # a grid window off by 12 and 6 frames (steps of 90 / 16 = 6 frames)
    best = refine_hit(p, body, FPS, *hit, score)
    assert (best.start, best.stop) == true
    assert best.distance == pytest.approx(0.0, abs=1e-6)
    assert best.ranges == 49 and best.frames == 90 + 2 * 18  # 3 steps of 6 frames either way
    assert best.distance < float(score(range_vectors(p, body, FPS, [hit[0]], [hit[1]]))[0])
