"""kinemetric.labeling: suggestions, their margin score, Platt calibration, the labeling queue."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.labeling import (
    Calibration,
    fit_calibration,
    knn,
    labeling_priority,
    propagate_labels,
    suggest_labels,
)


def _blobs(seed: int = 0, n: int = 30, spread: float = 0.3):
    """Three well-separated 2-D classes, every third clip labeled."""
    rng = np.random.default_rng(seed)
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    truth = np.repeat(np.arange(3), n)
    Z = centres[truth] + spread * rng.normal(size=(truth.size, 2))
    codes = np.where(np.arange(truth.size) % 3 == 0, truth, -1)
    return Z, codes, truth


def test_suggestions_recover_separated_classes():
    Z, codes, truth = _blobs()
    s = suggest_labels(Z, codes)
    assert np.array_equal(s.index, np.flatnonzero(codes < 0))
    assert np.array_equal(s.code, truth[s.index])
    assert np.all(s.score > 0.8)  # far from every other class


def test_score_is_the_distance_margin_between_classes():
    Z = np.array([[0.0], [4.0], [1.0]])
    codes = np.array([0, 1, -1])
    s = suggest_labels(Z, codes, k=1)
    assert s.code.tolist() == [0]
    assert s.score[0] == pytest.approx(3.0 / (1.0 + 3.0))  # d_other / (d_same + d_other)


def test_a_clip_midway_scores_one_half_and_one_class_scores_one():
    s = suggest_labels(np.array([[0.0], [2.0], [1.0]]), np.array([0, 1, -1]), k=1)
    assert s.score[0] == pytest.approx(0.5)
    one = suggest_labels(np.array([[0.0], [1.0]]), np.array([0, -1]))
    assert one.code.tolist() == [0] and one.score.tolist() == [1.0]


def test_vote_outweighs_one_stray_neighbour():
    # the nearest labeled clip is class 1, but four class-0 clips are almost as near
    Z = np.array([[0.9], [1.1], [1.2], [1.25], [1.3], [0.0]])
    codes = np.array([1, 0, 0, 0, 0, -1])
    assert suggest_labels(Z, codes, k=5).code.tolist() == [0]
    assert suggest_labels(Z, codes, k=1).code.tolist() == [1]


def test_nothing_to_suggest_gives_empty_arrays():
    Z = np.zeros((3, 2))
    assert suggest_labels(Z, np.array([-1, -1, -1])).index.size == 0
    assert suggest_labels(Z, np.array([0, 1, 0])).index.size == 0
    with pytest.raises(ValueError, match="k=0"):
        suggest_labels(Z, np.array([0, 1, -1]), k=0)
    with pytest.raises(ValueError, match="shape"):
        suggest_labels(Z, np.array([0, 1]))


def test_blocks_give_the_same_answer_as_one_pass(monkeypatch):
    import kinemetric.labeling as labeling

    Z, codes, _ = _blobs(seed=2, n=200, spread=3.0)  # overlapping: some wrong, varied scores
    whole = suggest_labels(Z, codes)
    monkeypatch.setattr(labeling, "_BLOCK_ROWS", 7)
    parts = suggest_labels(Z, codes)
    assert np.array_equal(whole.code, parts.code)
    np.testing.assert_allclose(whole.score, parts.score)


def test_knn_matches_brute_force_and_excludes_self():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(40, 3))
    idx, dist = knn(X, X, 4, exclude_self=True)
    full = np.linalg.norm(X[:, None] - X[None], axis=2)
    np.fill_diagonal(full, np.inf)
    np.testing.assert_array_equal(idx, np.argsort(full, axis=1, kind="stable")[:, :4])
    np.testing.assert_allclose(dist, np.sort(full, axis=1)[:, :4], rtol=1e-5)


def test_label_spreading_recovers_separated_classes():
    Z, codes, truth = _blobs()
    s = propagate_labels(Z, codes)
    assert np.array_equal(s.code, truth[s.index])


def test_platt_fit_recovers_a_known_sigmoid():
    rng = np.random.default_rng(0)
    score = rng.uniform(0.5, 1.0, 20000)
    truth = Calibration(a=3.0, b=-0.5)
    right = rng.random(score.size) < truth(score)
    fitted = fit_calibration(score, right, ridge=0.0)
    assert fitted.a == pytest.approx(3.0, abs=0.15) and fitted.b == pytest.approx(-0.5, abs=0.1)
    assert fitted.n_fitted == score.size
    assert np.all(np.diff(fitted(np.linspace(0, 1, 11))) >= 0)  # monotone


def test_platt_fit_stays_finite_when_every_suggestion_is_right():
    fitted = fit_calibration(np.full(50, 0.9), np.ones(50))
    assert np.isfinite(fitted.a) and np.isfinite(fitted.b) and fitted(np.array([0.9]))[0] > 0.9
    assert fit_calibration([], []) == Calibration()


def test_priority_prefers_uncertain_clips_in_dense_regions():
    rng = np.random.default_rng(0)
    crowd = rng.normal(scale=0.1, size=(20, 2))  # 20 unlabeled clips close together
    other = rng.normal(scale=0.1, size=(20, 2)) + 3.0  # another crowd
    loner = np.array([[50.0, 50.0]])
    Z = np.vstack([crowd, other, loner, [[5.0, 5.0]]])
    codes = np.array([-1] * 41 + [0])
    conf = np.full(41, 0.5)
    first = labeling_priority(Z, codes, conf, np.zeros(41, dtype=int), n=1)
    assert first[0] < 40  # a crowd member, not the loner: its label carries to no one
    conf[:20] = 0.99  # the first crowd is sure: the unsure one comes first
    first = labeling_priority(Z, codes, conf, np.zeros(41, dtype=int), n=1)
    assert 20 <= first[0] < 40


def test_priority_spreads_one_batch_over_several_crowds():
    rng = np.random.default_rng(1)
    a = rng.normal(scale=0.1, size=(8, 2))
    b = rng.normal(scale=0.1, size=(8, 2)) + 20.0
    Z = np.vstack([a, b, [[10.0, 10.0]]])
    codes = np.array([-1] * 16 + [0])
    conf = np.full(16, 0.5)
    conf[8:] = 0.6  # crowd b a little surer: without the spread, a batch takes all of a first
    picks = labeling_priority(Z, codes, conf, np.zeros(16, dtype=int), n=2, k=10)
    assert picks[0] < 8 and 8 <= picks[1] < 16


def test_priority_prefers_thinly_labeled_classes():
    Z = np.array([[0.0, 0.0], [0.0, 1.0], [9.0, 0.0], [9.0, 1.0], [5.0, 5.0], [5.0, 6.0]])
    codes = np.array([-1, -1, 0, 0, 0, 1])  # class 0 has 3 labels, class 1 one
    conf = np.array([0.6, 0.6])
    first = labeling_priority(Z, codes, conf, np.array([0, 1]), n=1, k=1)
    assert first.tolist() == [1]  # suggested class 1, the thin one
    flat = labeling_priority(Z, codes, conf, np.array([0, 1]), n=1, k=1, coverage_weight=0.0)
    assert flat.tolist() == [0]  # without the coverage term: a tie, the first row


def test_priority_checks_lengths_and_caps_n():
    Z = np.zeros((4, 2))
    codes = np.array([-1, -1, 0, 1])
    with pytest.raises(ValueError, match="one entry per unlabeled"):
        labeling_priority(Z, codes, np.zeros(3), np.zeros(2, dtype=int), n=1)
    got = labeling_priority(Z, codes, np.zeros(2), np.zeros(2, dtype=int), n=10)
    assert sorted(got.tolist()) == [0, 1]
    assert labeling_priority(Z, codes, np.zeros(2), np.zeros(2, dtype=int), n=0).size == 0
