from __future__ import annotations

import numpy as np
import pytest

from kinemetric.evaluate._prescale import ScaleCache
from kinemetric.features.sketch import SKETCH_LEVELS
from kinemetric.learn import make_learner


@pytest.mark.parametrize("learner", ["euclidean", "supervised", "semi_supervised", "vjrd_afs"])
def test_prescaled_fit_embeds_exactly_like_the_learners_own_normalisation(learner):
    rng = np.random.default_rng(0)
    n_clips, n_features = 24, 1683
    X = rng.random((n_clips, n_features)) * rng.random(n_features) * 5
    sketches = np.sort(rng.random((n_clips, len(SKETCH_LEVELS), n_features)), axis=1) * 3
    counts = rng.integers(20, 200, n_clips)
    y = np.repeat(np.arange(4), 6)
    y[1::3] = -1
    params = {"n_components": 5} if learner in ("supervised", "semi_supervised") else {}
    own = make_learner(learner, **params).fit(X, y, frame_sketches=sketches, frame_counts=counts)
    fit_in = ScaleCache(X, sketches, counts).fit_inputs(learner, params)
    assert fit_in.params["norm"] == "none" and fit_in.frame_sketches is None
    shared = make_learner(learner, **fit_in.params).fit(fit_in.X, y)
    Q = rng.random((5, n_features))
    if learner == "vjrd_afs":
        a = own.pairwise_distances(Q, X)
        b = shared.pairwise_distances(fit_in.prepare(Q), fit_in.prepare(X))
    else:
        a, b = own.transform(Q), shared.transform(fit_in.prepare(Q))
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_scale_is_computed_once_per_norm():
    rng = np.random.default_rng(1)
    X = rng.random((6, 1683))
    sketches = np.sort(rng.random((6, len(SKETCH_LEVELS), 1683)), axis=1)
    cache = ScaleCache(X, sketches, np.full(6, 50))
    assert cache.scale("global_robust") is cache.scale("global_robust")


def _cache_of_8(seed):
    rng = np.random.default_rng(seed)
    X = rng.random((8, 1683))
    sketches = np.sort(rng.random((8, len(SKETCH_LEVELS), 1683)), axis=1)
    return X, ScaleCache(X, sketches, np.full(8, 50))


def test_a_subset_uses_the_scale_of_every_clip_and_copies_no_sketch():
    X, cache = _cache_of_8(2)
    part = cache.subset(np.array([0, 2, 5]))
    assert part.frame_sketches is None
    assert part.scale("global_robust") is cache.scale("global_robust")
    fit_in = part.fit_inputs("semi_supervised", {})
    np.testing.assert_array_equal(fit_in.X, X[[0, 2, 5]] * cache.scale("global_robust"))
    assert part.fit_inputs("semi_supervised", {}).X is fit_in.X  # one scaled array per norm


def test_a_cleared_cache_drops_its_arrays_and_keeps_its_scales():
    _, cache = _cache_of_8(3)
    part = cache.subset(np.array([1, 3, 4]))
    scale = part.fit_inputs("semi_supervised", {}).scale
    part.clear()
    cache.clear()
    assert part.X.size == 0 and cache.X.size == 0 and cache.frame_sketches is None
    assert part.scale("global_robust") is scale
