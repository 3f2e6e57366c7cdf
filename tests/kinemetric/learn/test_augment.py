"""Augmented samples in the trace-ratio fit (METHOD.md sec 5.8): exactly the documented scatters."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.learn import SemiSupervisedTraceRatio
from kinemetric.learn.terms import pair_scatters, weighted_pair_scatters
from tests.kinemetric.learn.helpers import hide_labels, vgpd_like


def _problem():
    X, classes = vgpd_like(n_clips=90, n_features=12, n_classes=6, seed=3)
    y = hide_labels(classes, labeled_classes=[0, 1, 2, 3], fraction=0.5, seed=1)
    return X, y, classes


def _augment(X, y, n_clips=6, per_clip=3, seed=0):
    """Noisy copies ("windows") of the first labeled clips, and the rows they come from."""
    rng = np.random.default_rng(seed)
    src = np.repeat(np.flatnonzero(y >= 0)[:n_clips], per_clip)
    return X[src] * rng.uniform(0.6, 1.2, size=(len(src), X.shape[1])), src


def _weighted_brute_force(points, codes, weights):
    same = diff = 0.0
    n_same = n_diff = 0.0
    for i in range(len(points)):
        for j in range(i + 1, len(points)):
            vv = weights[i] * weights[j]
            sq = vv * float(np.sum((points[i] - points[j]) ** 2))
            if codes[i] == codes[j]:
                same, n_same = same + sq, n_same + vv
            else:
                diff, n_diff = diff + sq, n_diff + vv
    return same, diff, n_same, n_diff


def test_weighted_pair_scatters_match_brute_force_and_the_unweighted_ones():
    rng = np.random.default_rng(0)
    points, codes = rng.normal(size=(25, 4)), rng.integers(0, 3, 25)
    weights = rng.uniform(0.05, 2.0, 25)
    s_sim, s_dis, n_same, n_diff = weighted_pair_scatters(points, codes, weights, 3)
    same, diff, want_same, want_diff = _weighted_brute_force(points, codes, weights)
    assert np.trace(s_sim) == pytest.approx(same, rel=1e-12)
    assert np.trace(s_dis) == pytest.approx(diff, rel=1e-12)
    assert (n_same, n_diff) == (pytest.approx(want_same), pytest.approx(want_diff))
    ones = weighted_pair_scatters(points, codes, np.ones(25), 3)
    plain_sim, plain_dis, _ = pair_scatters(points, np.arange(25), codes, np.arange(3))
    np.testing.assert_allclose(ones[0], plain_sim, atol=1e-10)
    np.testing.assert_allclose(ones[1], plain_dis, atol=1e-10)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"augment": None, "augment_of": None},
        {"augment": np.empty((0, 12)), "augment_of": np.empty(0, dtype=np.int64)},
    ],
)
def test_no_augmentation_is_bit_identical_to_a_fit_without_the_arguments(kwargs):
    X, y, _ = _problem()
    plain = SemiSupervisedTraceRatio(3, norm="none").fit(X, y)
    other = SemiSupervisedTraceRatio(3, norm="none", augment_terms="pairs").fit(X, y, **kwargs)
    assert np.array_equal(plain.components_, other.components_)
    assert plain.ratio_ == other.ratio_ and plain.term_traces_ == other.term_traces_
    assert other.fitted_config_["n_augmented"] == 0
    assert other.fitted_config_["augment_weight"] == 0.0


def test_weight_zero_ignores_the_samples_bit_for_bit():
    X, y, _ = _problem()
    aug, src = _augment(X, y)
    plain = SemiSupervisedTraceRatio(3, norm="none").fit(X, y)
    zero = SemiSupervisedTraceRatio(3, norm="none", augment_weight=0.0).fit(
        X, y, augment=aug, augment_of=src
    )
    assert np.array_equal(plain.components_, zero.components_)
    assert zero.fitted_config_["n_augmented"] == 0


@pytest.mark.parametrize("terms", ["within", "pairs", "between", "source"])
@pytest.mark.parametrize("scaling", ["mean", "sum"])
def test_samples_enter_the_pair_scatters_exactly_as_documented(terms, scaling):
    # More clips than features and max_rank=None: the span is the whole space, so the traces
    # of the reduced terms are those of the full scatters.
    X, y, _ = _problem()
    aug, src = _augment(X, y, n_clips=5, per_clip=2)
    src[-1:] = np.flatnonzero(y >= 0)[7]  # a clip with one sample (weight w, not w / 2)
    w = 0.4
    est = SemiSupervisedTraceRatio(
        3, norm="none", max_rank=None, augment_weight=w, augment_terms=terms, term_scaling=scaling
    ).fit(X, y, augment=aug, augment_of=src)
    assert est.rank_ == X.shape[1]
    lab = np.flatnonzero(y >= 0)
    clip_sim, clip_dis, clip_ns, clip_nd = _weighted_brute_force(X[lab], y[lab], np.ones(len(lab)))
    v = w / np.bincount(src)[src]
    all_sim, all_dis, all_ns, all_nd = _weighted_brute_force(
        np.concatenate([X[lab], aug]), np.concatenate([y[lab], y[src]]),
        np.concatenate([np.ones(len(lab)), v]),
    )  # fmt: skip
    if terms == "source":
        own = float(np.sum(v * np.sum((aug - X[src]) ** 2, axis=1)))
        sim, ns, dis, nd = clip_sim + own, clip_ns + v.sum(), clip_dis, clip_nd
    else:
        sim, ns = (clip_sim, clip_ns) if terms == "between" else (all_sim, all_ns)
        dis, nd = (all_dis, all_nd) if terms in ("pairs", "between") else (clip_dis, clip_nd)
    want_a, want_sim = (dis / nd, sim / ns) if scaling == "mean" else (dis, sim)
    assert est.term_traces_["A"] == pytest.approx(want_a, rel=1e-9)
    assert est.term_traces_["S_sim"] == pytest.approx(want_sim, rel=1e-9)
    cfg = est.fitted_config_
    assert (cfg["n_augmented"], cfg["n_augmented_clips"]) == (10, 6)
    assert (cfg["augment_weight"], cfg["augment_terms"]) == (w, terms)


def test_samples_change_the_fit_but_not_the_span_or_dimension():
    X, y, _ = _problem()
    aug, src = _augment(X, y)
    plain = SemiSupervisedTraceRatio(norm="none").fit(X, y)
    est = SemiSupervisedTraceRatio(norm="none", augment_weight=1.0).fit(
        X, y, augment=aug, augment_of=src
    )
    assert (est.rank_, est.n_components_) == (plain.rank_, plain.n_components_)
    assert est.fitted_config_["n_labeled"] == plain.fitted_config_["n_labeled"]
    assert not np.allclose(est.components_, plain.components_)


def test_source_samples_are_pulled_towards_their_clip():
    X, y, _ = _problem()
    aug, src = _augment(X, y, n_clips=10, per_clip=4)

    def spread(est):  # distance of a sample to its clip, against the typical clip distance
        return np.mean(est.pair_distance(aug, X[src])) / np.mean(est.pair_distance(X[:-1], X[1:]))

    plain = SemiSupervisedTraceRatio(3, norm="none").fit(X, y)
    pulled = SemiSupervisedTraceRatio(
        3, norm="none", augment_weight=50.0, augment_terms="source"
    ).fit(X, y, augment=aug, augment_of=src)
    assert spread(pulled) < 0.7 * spread(plain)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"augment": np.ones((2, 12))}, "augment and augment_of go together"),
        ({"augment_of": [0, 1]}, "augment and augment_of go together"),
        ({"augment": np.ones((2, 11)), "augment_of": [0, 0]}, r"expected \(n_augmented, 12\)"),
        ({"augment": np.ones((2, 12)), "augment_of": [0]}, "must be 2 integer rows of X"),
        ({"augment": np.ones((1, 12)), "augment_of": [0.0]}, "must be 1 integer rows of X"),
        ({"augment": np.ones((1, 12)), "augment_of": [90]}, "outside X's 90 rows"),
        ({"augment": np.full((1, 12), np.nan), "augment_of": [0]}, "non-finite"),
    ],
)
def test_bad_samples_are_refused_naming_the_argument(kwargs, message):
    X, y, _ = _problem()
    with pytest.raises(ValueError, match=message):
        SemiSupervisedTraceRatio(3, norm="none").fit(X, y, **kwargs)


def test_a_sample_of_an_unlabeled_clip_is_refused():
    X, y, _ = _problem()
    unlabeled = int(np.flatnonzero(y < 0)[0])
    with pytest.raises(ValueError, match=f"row {unlabeled}, an unlabeled clip"):
        SemiSupervisedTraceRatio(3, norm="none").fit(
            X, y, augment=X[[unlabeled]], augment_of=[unlabeled]
        )


@pytest.mark.parametrize("bad", [-0.1, np.inf, "1"])
def test_a_bad_weight_or_terms_is_refused(bad):
    X, y, _ = _problem()
    with pytest.raises(ValueError, match="augment_weight"):
        SemiSupervisedTraceRatio(3, norm="none", augment_weight=bad).fit(X, y)
    with pytest.raises(ValueError, match="augment_terms"):
        SemiSupervisedTraceRatio(3, norm="none", augment_terms="both").fit(X, y)
