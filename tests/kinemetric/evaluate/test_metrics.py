from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kinemetric.evaluate.metrics import (
    RECALL_LEVELS,
    average_precision,
    breakdown,
    evaluate_retrieval,
    evaluate_within_groups,
    interpolated_pr,
    labeled_groups,
    nearest_neighbor_hits,
    r_precision,
    rank_database,
    relevance_matrix,
)


def _separated_classes(n_classes=5, per_class=8, dims=6, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_classes, dims)) * 100.0
    labels = np.repeat(np.arange(n_classes), per_class)
    X = centres[labels] + rng.normal(scale=0.01, size=(labels.size, dims))
    return X, labels


def test_r_precision_is_one_on_perfectly_separated_classes():
    X, y = _separated_classes()
    scores = evaluate_retrieval(X[::2], y[::2], X[1::2], y[1::2])
    assert scores.r_precision == 1.0
    assert scores.map == 1.0
    assert scores.nn1 == 1.0
    np.testing.assert_array_equal(scores.pr_curve, np.ones(11))


def test_hand_computed_ranking():
    # Query of class "a"; DB labels in rank order: a b a b b a  -> N_q = 3, hits at ranks 1, 3, 6.
    relevant = np.array([[True, False, True, False, False, True]])
    assert r_precision(relevant)[0] == pytest.approx(2 / 3)
    assert average_precision(relevant)[0] == pytest.approx((1 / 1 + 2 / 3 + 3 / 6) / 3)
    assert nearest_neighbor_hits(relevant)[0] == 1.0
    # Recall 0..1/3 -> max precision from rank 1 = 1; (1/3, 2/3] -> from rank 3 = 2/3;
    # (2/3, 1] -> rank 6 = 1/2.
    expected = [1, 1, 1, 1, 2 / 3, 2 / 3, 2 / 3, 0.5, 0.5, 0.5, 0.5]
    np.testing.assert_allclose(interpolated_pr(relevant)[0], expected)


def test_first_hit_late_gives_zero_nn1_and_low_precision():
    relevant = np.array([[False, False, True, False]])  # N_q = 1, hit at rank 3
    assert r_precision(relevant)[0] == 0.0
    assert average_precision(relevant)[0] == pytest.approx(1 / 3)
    assert nearest_neighbor_hits(relevant)[0] == 0.0
    np.testing.assert_allclose(interpolated_pr(relevant)[0], np.full(11, 1 / 3))


def test_recall_levels_do_not_suffer_round_off():
    # N_q = 10: recall 0.3 is reached exactly at the 3rd hit; float ceil(0.3 * 10) would ask for 4.
    relevant = np.zeros((1, 40), dtype=bool)
    relevant[0, [0, 1, 2, 20, 21, 22, 23, 24, 25, 26]] = True
    curve = interpolated_pr(relevant)[0]
    assert curve[3] == 1.0  # 3 hits at ranks 1-3 reach recall 0.3 with precision 1
    assert curve[4] == pytest.approx(10 / 27)  # the best precision from the 4th hit on


def test_ties_are_broken_by_database_index():
    D = np.array([[1.0], [1.0], [-1.0], [1.0]])  # three equidistant clips at +-1
    ranking = rank_database(np.array([[0.0]]), D)
    np.testing.assert_array_equal(ranking, [[0, 1, 2, 3]])
    # The tie order decides the score: the relevant clip is index 2, behind indices 0 and 1.
    scores = evaluate_retrieval([[0.0]], ["a"], D, ["b", "b", "a", "b"])
    assert scores.nn1 == 0.0
    assert scores.r_precision == 0.0
    assert scores.map == pytest.approx(1 / 3)


def test_identical_database_rows_tie_exactly_in_high_dimensions():
    rng = np.random.default_rng(3)
    row = rng.normal(size=1683)
    D = np.vstack([rng.normal(size=1683), row, row, row])
    ranking = rank_database(row[None] + 1e-3, D)
    np.testing.assert_array_equal(ranking[0, :3], [1, 2, 3])


def test_queries_without_relevant_clips_are_skipped():
    Q = np.array([[0.0], [10.0], [20.0]])
    D = np.array([[0.5], [10.5]])
    scores = evaluate_retrieval(Q, ["a", "b", "z"], D, ["a", "b"])
    assert scores.n_queries == 3
    assert scores.n_scored == 2
    np.testing.assert_array_equal(scores.scored, [True, True, False])
    assert np.isnan(scores.query_r_precision[2])
    assert np.all(np.isnan(scores.query_pr[2]))
    assert scores.r_precision == 1.0  # the skipped query does not count as a zero


def test_all_queries_skipped_gives_nan_means():
    scores = evaluate_retrieval([[0.0]], ["z"], [[1.0]], ["a"])
    assert scores.n_scored == 0
    assert np.isnan(scores.r_precision) and np.isnan(scores.map) and np.isnan(scores.nn1)
    assert np.all(np.isnan(scores.pr_curve))


def test_precomputed_distances_are_used_instead_of_vectors():
    dist = np.array([[3.0, 1.0, 2.0]])
    scores = evaluate_retrieval(None, ["a"], None, ["b", "a", "b"], distances=dist)
    assert scores.nn1 == 1.0
    np.testing.assert_array_equal(rank_database(distances=dist), [[1, 2, 0]])


def test_nan_distances_are_refused():
    with pytest.raises(ValueError, match="NaN"):
        evaluate_retrieval(None, ["a"], None, ["a"], distances=[[np.nan]])


def test_shape_mismatch_is_refused():
    with pytest.raises(ValueError, match="labels"):
        evaluate_retrieval([[0.0]], ["a", "b"], [[1.0]], ["a"])


@settings(max_examples=60, deadline=None)
@given(
    n_db=st.integers(1, 30),
    n_queries=st.integers(1, 5),
    n_classes=st.integers(1, 4),
    seed=st.integers(0, 2**31 - 1),
)
def test_metrics_match_a_direct_loop_and_curve_is_non_increasing(n_db, n_queries, n_classes, seed):
    rng = np.random.default_rng(seed)
    q_labels = rng.integers(0, n_classes, n_queries)
    d_labels = rng.integers(0, n_classes, n_db)
    dist = rng.integers(0, 4, size=(n_queries, n_db)).astype(float)  # many ties
    scores = evaluate_retrieval(None, q_labels, None, d_labels, distances=dist)
    for i in range(n_queries):
        order = sorted(range(n_db), key=lambda j: (dist[i, j], j))
        rel = [d_labels[j] == q_labels[i] for j in order]
        n_rel = sum(rel)
        if n_rel == 0:
            assert np.isnan(scores.query_r_precision[i])
            continue
        hits = np.cumsum(rel)
        prec = hits / np.arange(1, n_db + 1)
        rec = hits / n_rel
        assert scores.query_r_precision[i] == pytest.approx(hits[n_rel - 1] / n_rel)
        assert scores.query_average_precision[i] == pytest.approx(np.sum(prec * rel) / n_rel)
        assert scores.query_nn1[i] == float(rel[0])
        for level, value in zip(RECALL_LEVELS, scores.query_pr[i], strict=True):
            reached = rec >= level - 1e-12
            assert value == pytest.approx(prec[reached].max())
        assert np.all(np.diff(scores.query_pr[i]) <= 1e-15)
    finite = scores.pr_curve[np.isfinite(scores.pr_curve)]
    assert np.all(np.diff(finite) <= 1e-15)


def test_relevance_matrix_follows_ranking():
    rel = relevance_matrix([[2, 0, 1]], ["a"], ["a", "b", "a"])
    np.testing.assert_array_equal(rel, [[True, True, False]])


def test_breakdown_and_labeled_groups():
    X, y = _separated_classes(n_classes=3, per_class=4)
    # Make class 2 confusable with class 0 so the groups differ.
    X[y == 2] = X[y == 0]
    scores = evaluate_retrieval(X[::2], y[::2], X[1::2], y[1::2])
    groups = labeled_groups(y[::2], labeled_classes=[1])
    parts = breakdown(scores, groups)
    assert set(parts) == {"labeled", "unlabeled_only"}
    assert parts["labeled"].r_precision == 1.0
    assert parts["unlabeled_only"].r_precision < 1.0
    assert parts["labeled"].n_queries + parts["unlabeled_only"].n_queries == scores.n_queries
    per_class = breakdown(scores, y[::2])
    assert sorted(per_class) == [0, 1, 2]
    weighted = sum(p.r_precision * p.n_scored for p in per_class.values()) / scores.n_scored
    assert weighted == pytest.approx(scores.r_precision)


def test_within_groups_restricts_the_database_to_the_group():
    # Source "s1" DB holds a near copy of the query under the wrong class; within s2 it is absent.
    Q = np.array([[0.0]])
    D = np.array([[0.01], [1.0]])
    within = evaluate_within_groups(Q, ["a"], ["s2"], D, ["b", "a"], ["s1", "s2"])
    assert within.nn1 == 1.0
    assert set(breakdown(within, ["s2"])) == {"s2"}
    overall = evaluate_retrieval(Q, ["a"], D, ["b", "a"])
    assert overall.nn1 == 0.0


def test_within_groups_keeps_query_order_and_counts_relevant_clips_per_group():
    Q = np.array([[0.0], [0.0], [0.0]])
    D = np.array([[1.0], [2.0], [3.0], [4.0]])
    within = evaluate_within_groups(
        Q, ["a", "a", "b"], ["s1", "s2", "s1"], D, ["a", "a", "b", "a"], ["s1", "s2", "s2", "s2"]
    )
    np.testing.assert_array_equal(within.n_relevant, [1, 2, 0])
    np.testing.assert_array_equal(within.query_nn1[:2], [1.0, 1.0])
    assert np.isnan(within.query_nn1[2])
    assert within.n_scored == 2


def test_summary_is_plain_json():
    scores = evaluate_retrieval([[0.0]], ["a"], [[1.0]], ["a"])
    summary = scores.summary()
    assert summary["r_precision"] == 1.0 and isinstance(summary["pr_curve"], list)
    assert summary["n_queries"] == 1 and summary["n_scored"] == 1
