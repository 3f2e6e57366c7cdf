from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kinemetric.evaluate.protocol import (
    UNLABELED,
    encode_labels,
    round_half_up,
    split_sizes,
    stratified_split,
)

DEV_CLASS_SIZES = [6] * 11 + [7] + [8] * 9 + [11, 12, 12, 13, 14, 14, 20, 21]  # 29 classes


def _labels(sizes):
    return np.array([f"c{i:02d}" for i, n in enumerate(sizes) for _ in range(n)])


@pytest.mark.parametrize(
    ("n", "expected"),
    [
        (1, (1, 0, 0, 0)),
        (2, (1, 0, 1, 0)),
        (5, (1, 2, 2, 1)),  # round(0.5) = 1 (half up), 0.4 * 2 = 0.8 -> 1
        (6, (1, 2, 3, 1)),
        (15, (2, 6, 7, 3)),  # round(1.5) = 2, 0.4 * 7 = 2.8 -> 3
        (20, (2, 9, 9, 4)),
        (25, (3, 11, 11, 4)),  # round(2.5) = 3 half up (Python's round gives 2)
        (100, (10, 45, 45, 18)),
    ],
)
def test_split_sizes_follow_the_formulas(n, expected):
    assert tuple(split_sizes(n)) == expected


@given(n=st.integers(1, 500))
def test_split_sizes_add_up(n):
    s = split_sizes(n)
    assert s.n_query + s.n_database + s.n_train == n
    assert s.n_query == max(1, math.floor(0.1 * n + 0.5))
    assert s.n_database == (n - s.n_query) // 2
    assert s.n_train >= s.n_database
    assert s.n_labeled == math.floor(0.4 * s.n_train + 0.5)


def test_round_half_up():
    assert [round_half_up(v) for v in (0.49, 0.5, 1.5, 2.5, 2.51)] == [0, 1, 2, 3, 3]


def test_dev_sized_split_is_stratified_and_labels_22_of_29_classes():
    labels = _labels(DEV_CLASS_SIZES)
    split = stratified_split(labels, seed=0)
    assert split.labeled_classes.size == 22
    assert split.unlabeled_only_classes.size == 7
    for part, field in (
        (split.query, "n_query"),
        (split.database, "n_database"),
        (split.train, "n_train"),
    ):
        counts = Counter(labels[part].tolist())
        for cls, n in Counter(labels.tolist()).items():
            assert counts.get(cls, 0) == getattr(split_sizes(n), field)
    lab_counts = Counter(labels[split.labeled].tolist())
    for cls, n in Counter(labels.tolist()).items():
        want = split_sizes(n).n_labeled if cls in split.labeled_classes else 0
        assert lab_counts.get(cls, 0) == want
    assert split.describe()["n_query"] == 31  # one per class, two for the classes of 20 and 21


def test_parts_are_disjoint_and_cover_every_clip():
    labels = _labels(DEV_CLASS_SIZES)
    split = stratified_split(labels, seed=3)
    parts = [split.query, split.database, split.train]
    joined = np.concatenate(parts)
    assert joined.size == labels.size
    np.testing.assert_array_equal(np.sort(joined), np.arange(labels.size))
    assert np.all(np.isin(split.labeled, split.train))
    assert np.intersect1d(split.labeled, split.unlabeled).size == 0
    np.testing.assert_array_equal(np.union1d(split.labeled, split.unlabeled), split.train)


def test_split_is_deterministic_per_seed_and_seeds_differ():
    labels = _labels(DEV_CLASS_SIZES)
    a, b = stratified_split(labels, seed=2), stratified_split(labels, seed=2)
    for field in ("query", "database", "train", "labeled", "labeled_classes"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    draws = [stratified_split(labels, seed=s) for s in range(5)]
    assert len({tuple(d.labeled_classes) for d in draws}) > 1
    assert len({tuple(d.query) for d in draws}) == 5


def test_training_targets_hide_unlabeled_and_database_clips():
    labels = _labels([10, 10, 10])
    classes, codes = encode_labels(labels)
    np.testing.assert_array_equal(classes[codes], labels)
    split = stratified_split(labels, seed=1, labeled_class_fraction=2 / 3)
    y = split.training_targets(codes)
    idx = split.training_indices()
    assert y.shape == idx.shape
    is_lab = np.isin(idx, split.labeled)
    np.testing.assert_array_equal(y[is_lab], codes[idx[is_lab]])
    assert np.all(y[~is_lab] == UNLABELED)
    y_t = split.training_targets(codes, transductive=True)
    idx_t = split.training_indices(transductive=True)
    assert y_t.size == idx_t.size == split.train.size + split.database.size
    assert np.all(y_t[split.train.size :] == UNLABELED)
    np.testing.assert_array_equal(idx_t[split.train.size :], split.database)


def test_query_fraction_is_configurable():
    labels = _labels([20, 20])
    split = stratified_split(labels, seed=0, query_fraction=0.2)
    assert split.query.size == 8


@settings(max_examples=30, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 30), min_size=1, max_size=12),
    seed=st.integers(0, 10_000),
)
def test_any_class_sizes_give_a_valid_split(sizes, seed):
    labels = _labels(sizes)
    split = stratified_split(labels, seed=seed)
    assert split.query.size + split.database.size + split.train.size == labels.size
    assert split.labeled_classes.size == math.floor(40 / 52 * len(sizes) + 0.5)
    assert set(labels[split.query].tolist()) == set(labels.tolist())  # every class has a query


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="non-empty"):
        stratified_split([], seed=0)
    with pytest.raises(ValueError, match="labeled_class_fraction"):
        stratified_split(["a", "b"], seed=0, labeled_class_fraction=1.5)
