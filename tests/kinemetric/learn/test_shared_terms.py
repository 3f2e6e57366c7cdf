"""Sharing the beta-independent work between fits; the caps on the span and the unlabeled clips."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from kinemetric.evaluate.selection import DEFAULT_GRID
from kinemetric.learn import SemiSupervisedTraceRatio, trace_ratio
from kinemetric.learn.trace_ratio import SharedTerms, reduce_to_span

from .helpers import hide_labels, vgpd_like


def _fit(X, y, shared=None, **params):
    return SemiSupervisedTraceRatio(norm="none", **params).fit(X, y, shared=shared)


def _assert_same_model(a, b):
    assert a.n_components_ == b.n_components_ and a.rank_ == b.rank_
    np.testing.assert_allclose(a.ratio_, b.ratio_, rtol=1e-9)
    # the embeddings' distances, which is all a metric is: W is fixed up to round-off
    np.testing.assert_allclose(a.components_, b.components_, atol=1e-7)


def test_every_grid_configuration_fitted_on_shared_terms_equals_its_own_fit(semi_data):
    X, y, _ = semi_data
    shared = SharedTerms()
    for cfg in DEFAULT_GRID:
        _assert_same_model(_fit(X, y, shared, **cfg), _fit(X, y, **cfg))
    # one scale, one span, one group lasso, one sparse coding and one pair scatter in all
    assert len(shared.keys()) == 6  # + the normalised X


def test_shared_terms_compute_each_reconstruction_once(semi_data, monkeypatch):
    tr = importlib.import_module("kinemetric.learn.trace_ratio")  # the package exports a function

    calls = {"group": 0, "sparse": 0}
    real_group, real_sparse = tr.group_lasso_codes, tr.sparse_codes

    def group(*a, **k):
        calls["group"] += 1
        return real_group(*a, **k)

    def sparse(*a, **k):
        calls["sparse"] += 1
        return real_sparse(*a, **k)

    monkeypatch.setattr(tr, "group_lasso_codes", group)
    monkeypatch.setattr(tr, "sparse_codes", sparse)
    X, y, _ = semi_data
    shared = SharedTerms()
    for cfg in DEFAULT_GRID:
        _fit(X, y, shared, **cfg)
    assert calls == {"group": 1, "sparse": 1}


def test_shared_terms_refuse_another_training_set(semi_data):
    X, y, _ = semi_data
    shared = SharedTerms()
    _fit(X, y, shared)
    with pytest.raises(ValueError, match="another training set"):
        _fit(X * 2.0, y, shared)
    with pytest.raises(ValueError, match="SharedTerms"):
        SemiSupervisedTraceRatio(norm="none").fit(X, y, shared={})


def test_cleared_shared_terms_hold_nothing_and_serve_another_training_set(semi_data):
    X, y, _ = semi_data
    shared = SharedTerms()
    _fit(X, y, shared)
    shared.clear()
    assert shared.keys() == [] and not shared.last_ratio
    _assert_same_model(_fit(X * 2.0, y, shared), _fit(X * 2.0, y))


def test_max_rank_caps_the_span_and_keeps_components_in_feature_space():
    X, classes = vgpd_like(n_clips=120, n_features=60, n_classes=6, seed=3)
    y = hide_labels(classes, labeled_classes=[0, 1, 2, 3])
    capped = _fit(X, y, max_rank=20)
    assert capped.rank_ == 20 and capped.n_components_ <= 10
    assert capped.components_.shape == (capped.n_components_, 60)
    np.testing.assert_allclose(
        capped.components_ @ capped.components_.T, np.eye(capped.n_components_), atol=1e-10
    )
    full = _fit(X, y, max_rank=None)
    assert full.rank_ == 60


def test_max_rank_above_the_rank_changes_nothing(semi_data):
    X, y, _ = semi_data  # 90 clips of 40 features: rank 40
    _assert_same_model(_fit(X, y, max_rank=512), _fit(X, y, max_rank=None))


def test_randomized_span_matches_the_leading_singular_directions():
    X, _ = vgpd_like(n_clips=200, n_features=80, seed=1)
    exact, s_exact = reduce_to_span(X)
    approx, s_approx = reduce_to_span(X, max_rank=10)
    # the leading directions, well separated from the noise, exactly; the tail nearly
    np.testing.assert_allclose(s_approx[:5], s_exact[:5], rtol=1e-6)
    np.testing.assert_allclose(s_approx, s_exact[:10], rtol=0.05)
    # same subspace: the projection of the exact leading directions onto it is complete
    overlap = np.linalg.svd(exact[:, :5].T @ approx, compute_uv=False)
    np.testing.assert_allclose(overlap, 1.0, atol=1e-8)


def test_max_unlabeled_caps_the_sparse_coding_targets(semi_data):
    X, y, _ = semi_data
    n_unlabeled = int(np.sum(y == -1))
    capped = _fit(X, y, max_unlabeled=20)
    assert capped.n_nonzero_["sparse_targets"] == 20 < n_unlabeled
    full = _fit(X, y, max_unlabeled=None)
    assert full.n_nonzero_["sparse_targets"] == n_unlabeled
    with pytest.raises(ValueError, match="max_unlabeled"):
        _fit(X, y, max_unlabeled=1)
    with pytest.raises(ValueError, match="max_rank"):
        _fit(X, y, max_rank=0)


def test_warm_start_reaches_the_same_root():
    rng = np.random.default_rng(4)
    G = rng.normal(size=(30, 30))
    A = G @ G.T
    H = rng.normal(size=(30, 30))
    B = H @ H.T + np.eye(30)
    cold = trace_ratio(A, B, 5)
    for start in (0.5 * cold.ratio, 3.0 * cold.ratio):
        warm = trace_ratio(A, B, 5, start=start)
        np.testing.assert_allclose(warm.ratio, cold.ratio, rtol=1e-10)
        np.testing.assert_allclose(warm.components, cold.components, atol=1e-8)
    assert trace_ratio(A, B, 5, start=cold.ratio).n_iter <= 2 < cold.n_iter
