"""kinemetric.rocchio: the query of several examples."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.rocchio import DEFAULT_NEGATIVE_WEIGHT, combine_examples


def test_one_positive_is_that_vector_bit_for_bit():
    v = np.random.default_rng(0).standard_normal(7).astype(np.float32)
    q = combine_examples(v[None, :])
    assert q.dtype == np.float64
    assert np.array_equal(q.astype(np.float32), v)
    assert np.array_equal(combine_examples(v[None, :], np.empty((0, 7))), v.astype(np.float64))


def test_several_positives_give_their_centroid():
    p = np.random.default_rng(1).standard_normal((5, 3))
    np.testing.assert_allclose(combine_examples(p), p.mean(axis=0), rtol=0, atol=1e-15)


def test_a_negative_moves_the_query_away_from_it_along_the_centroid_line():
    pos = np.array([[1.0, 0.0], [1.0, 2.0]])  # centroid (1, 1)
    neg = np.array([[3.0, 1.0]])
    q = combine_examples(pos, neg, negative_weight=0.5)
    np.testing.assert_allclose(q, [0.0, 1.0])  # (1, 1) + 0.5 * ((1, 1) - (3, 1))
    centroid = pos.mean(axis=0)
    assert np.linalg.norm(q - neg[0]) > np.linalg.norm(centroid - neg[0])
    for w in (0.1, 1.0, 3.0):  # farther from the negative as w grows, never nearer
        nearer = combine_examples(pos, neg, negative_weight=w)
        assert np.linalg.norm(nearer - neg[0]) == pytest.approx(2.0 * (1 + w))


def test_weight_zero_ignores_negatives():
    pos = np.random.default_rng(2).standard_normal((3, 4))
    neg = np.random.default_rng(3).standard_normal((2, 4))
    np.testing.assert_array_equal(combine_examples(pos, neg, negative_weight=0.0), pos.mean(0))


def test_the_combination_moves_with_the_space():
    """Ranking is by Euclidean distance: translating every clip must translate the query."""
    rng = np.random.default_rng(4)
    pos, neg, shift = rng.standard_normal((3, 5)), rng.standard_normal((2, 5)), rng.random(5)
    q = combine_examples(pos, neg, negative_weight=DEFAULT_NEGATIVE_WEIGHT)
    moved = combine_examples(pos + shift, neg + shift, negative_weight=DEFAULT_NEGATIVE_WEIGHT)
    np.testing.assert_allclose(moved, q + shift, atol=1e-12)


@pytest.mark.parametrize(
    ("positives", "negatives", "weight", "message"),
    [
        (np.empty((0, 3)), None, 0.25, "positives must have shape"),
        (np.ones(3), None, 0.25, "positives must have shape"),
        (np.ones((1, 3)), np.ones((1, 4)), 0.25, "negatives must have shape"),
        (np.ones((1, 3)), None, -0.1, "negative_weight=-0.1"),
        (np.ones((1, 3)), None, float("nan"), "negative_weight=nan"),
        (np.array([[1.0, np.inf]]), None, 0.25, "finite"),
        (np.ones((1, 2)), np.array([[np.nan, 0.0]]), 0.25, "finite"),
    ],
)
def test_bad_examples_are_refused(positives, negatives, weight, message):
    with pytest.raises(ValueError, match=message):
        combine_examples(positives, negatives, negative_weight=weight)
