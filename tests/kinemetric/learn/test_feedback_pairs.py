"""Feedback pairs in the trace-ratio fit (METHOD.md sec 5.7): exactly the documented scatters."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.learn import SemiSupervisedTraceRatio
from kinemetric.learn.trace_ratio import FEEDBACK_WEIGHT
from tests.kinemetric.learn.helpers import hide_labels, vgpd_like


def _problem():
    X, classes = vgpd_like(n_clips=90, n_features=12, n_classes=6, seed=3)
    y = hide_labels(classes, labeled_classes=[0, 1, 2, 3], fraction=0.5, seed=1)
    return X, y, classes


def _pair_sums(X, pairs):
    d = X[pairs[:, 0]] - X[pairs[:, 1]]
    return float(np.sum(d * d))


def _label_pair_traces(X, y):
    """Brute force over labeled pairs: sum of squared differences, same and different class."""
    lab = np.flatnonzero(y >= 0)
    same = diff = 0.0
    n_same = n_diff = 0
    for a, i in enumerate(lab):
        for j in lab[a + 1 :]:
            sq = float(np.sum((X[i] - X[j]) ** 2))
            if y[i] == y[j]:
                same, n_same = same + sq, n_same + 1
            else:
                diff, n_diff = diff + sq, n_diff + 1
    return same, n_same, diff, n_diff


@pytest.mark.parametrize("empty", [None, np.empty((0, 2), dtype=np.int64), []])
def test_no_pairs_is_bit_identical_to_a_fit_without_the_arguments(empty):
    X, y, _ = _problem()
    plain = SemiSupervisedTraceRatio(3, norm="none").fit(X, y)
    other = SemiSupervisedTraceRatio(3, norm="none").fit(X, y, must_link=empty, cannot_link=empty)
    assert np.array_equal(plain.components_, other.components_)
    assert plain.ratio_ == other.ratio_ and plain.term_traces_ == other.term_traces_
    assert other.fitted_config_["n_must_link"] == other.fitted_config_["n_cannot_link"] == 0
    assert other.fitted_config_["feedback_weight"] == 0.0


def test_weight_zero_ignores_the_pairs_bit_for_bit():
    X, y, _ = _problem()
    plain = SemiSupervisedTraceRatio(3, norm="none").fit(X, y)
    zero = SemiSupervisedTraceRatio(3, norm="none", feedback_weight=0.0).fit(
        X, y, must_link=[[0, 7], [5, 11]], cannot_link=[[0, 1]]
    )
    assert np.array_equal(plain.components_, zero.components_)
    assert zero.fitted_config_["n_must_link"] == 0


@pytest.mark.parametrize("scaling", ["mean", "sum"])
def test_pairs_enter_the_pair_scatters_exactly_as_documented(scaling):
    # X has more clips than features and max_rank=None: the span is the whole space, so the
    # traces of the reduced terms are the traces of the full d x d scatters.
    X, y, _ = _problem()
    ml = np.array([[4, 10], [16, 22], [5, 30], [40, 46]])
    cl = np.array([[4, 5], [10, 17], [60, 61]])
    w, beta_s = 7.0, 1.5
    est = SemiSupervisedTraceRatio(
        3, norm="none", max_rank=None, feedback_weight=w, beta_s=beta_s, term_scaling=scaling
    ).fit(X, y, must_link=ml, cannot_link=cl)
    assert est.rank_ == X.shape[1]
    same, n_same, diff, n_diff = _label_pair_traces(X, y)
    s_ml, s_cl = _pair_sums(X, ml), _pair_sums(X, cl)
    if scaling == "mean":
        want_a = (diff + w * s_cl) / (n_diff + w * len(cl))
        want_sim = beta_s * (same + w * s_ml) / (n_same + w * len(ml))
    else:
        want_a = diff + w * s_cl
        want_sim = beta_s * (same + w * s_ml)
    assert est.term_traces_["A"] == pytest.approx(want_a, rel=1e-9)
    assert est.term_traces_["S_sim"] == pytest.approx(want_sim, rel=1e-9)
    assert est.fitted_config_["n_must_link"] == 4 and est.fitted_config_["n_cannot_link"] == 3
    assert est.fitted_config_["feedback_weight"] == w


def test_a_pair_is_unordered_and_repeats_count_once():
    X, y, _ = _problem()
    one = SemiSupervisedTraceRatio(3, norm="none", feedback_weight=5.0).fit(
        X, y, must_link=[[3, 9]], cannot_link=[[2, 8]]
    )
    many = SemiSupervisedTraceRatio(3, norm="none", feedback_weight=5.0).fit(
        X, y, must_link=[[9, 3], [3, 9], [9, 3]], cannot_link=np.array([[8, 2], [2, 8]])
    )
    assert np.array_equal(one.components_, many.components_)
    assert many.fitted_config_["n_must_link"] == 1


def test_must_link_pulls_a_pair_together_and_cannot_link_pushes_it_apart():
    X, y, classes = _problem()
    unl = np.flatnonzero(y < 0)
    a = unl[classes[unl] == 4][0]  # two unlabeled clips of different classes
    b = unl[classes[unl] == 5][0]
    base = SemiSupervisedTraceRatio(3, norm="none")
    far = base.fit(X, y).pair_distance(X[[a]], X[[b]])[0] / np.mean(
        base.pair_distance(X[:-1], X[1:])
    )
    ml = SemiSupervisedTraceRatio(3, norm="none", feedback_weight=200.0).fit(
        X, y, must_link=[[a, b]]
    )
    near = ml.pair_distance(X[[a]], X[[b]])[0] / np.mean(ml.pair_distance(X[:-1], X[1:]))
    assert near < 0.5 * far
    c = unl[classes[unl] == 4][1]  # same class as a
    same = base.fit(X, y).pair_distance(X[[a]], X[[c]])[0] / np.mean(
        base.pair_distance(X[:-1], X[1:])
    )
    cl = SemiSupervisedTraceRatio(3, norm="none", feedback_weight=200.0).fit(
        X, y, cannot_link=[[a, c]]
    )
    apart = cl.pair_distance(X[[a]], X[[c]])[0] / np.mean(cl.pair_distance(X[:-1], X[1:]))
    assert apart > same


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"must_link": [[0, 90]]}, r"must_link\[0\]=\[0, 90\] is out of range for X with 90"),
        ({"cannot_link": [[-1, 3]]}, r"cannot_link\[0\]=\[-1, 3\] is out of range"),
        ({"must_link": [[1, 2], [4, 4]]}, r"must_link\[1\] pairs clip 4 with itself"),
        ({"must_link": [1, 2]}, r"must_link must have shape \(n_pairs, 2\), got \(2,\)"),
        ({"cannot_link": [[0.0, 1.0]]}, "cannot_link must hold integer row indices"),
        ({"must_link": [[True, False]]}, "must_link must hold integer row indices"),
        (
            {"must_link": [[1, 2], [3, 4]], "cannot_link": [[4, 3]]},
            r"1 pair\(s\) are both must_link and cannot_link, e.g. \(3, 4\)",
        ),
    ],
)
def test_bad_pairs_are_refused_naming_the_argument(kwargs, message):
    X, y, _ = _problem()
    with pytest.raises(ValueError, match=message):
        SemiSupervisedTraceRatio(3, norm="none").fit(X, y, **kwargs)


@pytest.mark.parametrize("weight", [-1.0, float("nan"), float("inf"), "3"])
def test_a_bad_feedback_weight_is_refused(weight):
    X, y, _ = _problem()
    with pytest.raises(ValueError, match="feedback_weight="):
        SemiSupervisedTraceRatio(3, norm="none", feedback_weight=weight).fit(X, y)


def test_the_service_default_weight_is_the_librarys():
    from service.core.settings import DEFAULT_FEEDBACK_WEIGHT

    assert DEFAULT_FEEDBACK_WEIGHT == FEEDBACK_WEIGHT
    assert SemiSupervisedTraceRatio().get_params()["feedback_weight"] == FEEDBACK_WEIGHT


def test_selection_keeps_pairs_of_held_back_queries_out_of_the_validation_fits():
    from kinemetric.evaluate.selection import fit_with_validation, validation_split

    X, y, _ = _problem()
    _, val_idx = validation_split(y, validation_fraction=0.25, random_state=0)
    fit_idx = np.setdiff1d(np.arange(len(y)), val_idx)
    q = int(val_idx[0])
    inside = [int(fit_idx[0]), int(fit_idx[1])]
    ml = np.array([[q, inside[0]], inside])
    cl = np.array([[q, int(fit_idx[2])]])
    grid = [{"beta_g": 0.0, "beta_sr": 0.0}]
    result = fit_with_validation(
        X,
        y,
        grid=grid,
        params={"norm": "none", "feedback_weight": 4.0},
        must_link=ml,
        cannot_link=cl,
    )
    assert result.metrics["feedback"] == {
        "n_must_link": 2,
        "n_cannot_link": 1,
        "n_must_link_validation_fits": 1,
        "n_cannot_link_validation_fits": 0,
    }
    assert result.estimator.fitted_config_["n_must_link"] == 2  # the refit uses them all
    alone = SemiSupervisedTraceRatio(norm="none", beta_g=0.0, beta_sr=0.0, feedback_weight=4.0)
    alone.fit(X, y, must_link=ml, cannot_link=cl)
    np.testing.assert_allclose(result.estimator.transform(X), alone.transform(X), atol=1e-8)
