import warnings

import numpy as np
import pytest
from sklearn.base import clone
from sklearn.exceptions import ConvergenceWarning
from threadpoolctl import threadpool_limits

from kinemetric.learn import (
    LEARNERS,
    EuclideanMetric,
    LabeledLDA,
    LabeledNCA,
    RelationalEuclidean,
    SemiSupervisedTraceRatio,
    VJRDAdaptiveFeatureSelection,
    make_learner,
    split_labeled,
)

from .helpers import hide_labels, vgpd_like


def r_precision(Q, q_labels, D, d_labels):
    """Mean R-precision of Euclidean ranking, ties broken by database index."""
    dist = np.linalg.norm(Q[:, None, :] - D[None, :, :], axis=2)
    scores = []
    for i in range(len(Q)):
        n_rel = int(np.sum(d_labels == q_labels[i]))
        order = np.argsort(dist[i], kind="stable")[:n_rel]
        scores.append(np.mean(d_labels[order] == q_labels[i]))
    return float(np.mean(scores))


def _rankings(model, X):
    Y = model.transform(X)
    dist = np.linalg.norm(Y[:, None] - Y[None], axis=2)
    return np.argsort(dist, axis=1, kind="stable")


def test_split_labeled_accepts_ints_and_strings():
    labeled, codes, classes = split_labeled(np.array([3, -1, 5, 3]))
    assert labeled.tolist() == [True, False, True, True]
    assert codes.tolist() == [0, -1, 1, 0] and classes.tolist() == [3, 5]
    labeled, codes, classes = split_labeled(np.array(["kick", "-1", "jump"], dtype=object))
    assert labeled.tolist() == [True, False, True] and classes.tolist() == ["jump", "kick"]


def test_default_n_components_leaves_half_the_span_out_when_everything_is_labeled():
    # N_L - 1 + 40 >= r here: METHOD's r - 1 cap would keep almost the whole data span, and the
    # projection would be little more than a rotation of the Euclidean metric.
    rng = np.random.default_rng(3)
    X = rng.random((30, 60))
    y = np.repeat(np.arange(3), 10)
    model = SemiSupervisedTraceRatio(norm="none").fit(X, y)
    assert model.rank_ == 30 and model.n_components_ == 15


def test_fit_learns_an_orthonormal_map_and_records_diagnostics(semi_data):
    X, y, _ = semi_data
    messages = []
    model = SemiSupervisedTraceRatio(norm="none", progress=lambda f, m: messages.append((f, m)))
    model.fit(X, y)
    n_labeled = int(np.sum(y != -1))
    assert model.n_components_ == min(n_labeled - 1 + 40, model.rank_ // 2)
    assert model.components_.shape == (model.n_components_, X.shape[1])
    np.testing.assert_allclose(
        model.components_ @ model.components_.T, np.eye(model.n_components_), atol=1e-10
    )
    assert model.solver_ == "newton" and model.ratio_ > 0 and model.n_iter_ >= 2
    assert model.semi_supervised_
    assert set(model.term_traces_) == {"A", "S_sim", "S_G", "S_Sr", "ridge"}
    assert model.n_nonzero_["group_rows_mean"] > 0 and model.n_nonzero_["sparse_nnz_mean"] > 0
    assert len(model.n_nonzero_["group_rows"]) == len(model.classes_)
    assert set(model.timings_) >= {"svd", "group_lasso", "sparse_coding", "trace_ratio"}
    fractions = [f for f, _ in messages]
    assert fractions[0] == 0.0 and fractions[-1] == 1.0
    assert all(a <= b for a, b in zip(fractions, fractions[1:], strict=False))
    assert any("sparse coding" in m for _, m in messages)
    ratio = model.projected_traces_["A"] / sum(
        v for k, v in model.projected_traces_.items() if k != "A"
    )
    assert ratio == pytest.approx(model.ratio_, rel=1e-8)


def test_embedding_distance_is_the_mahalanobis_distance(semi_data):
    X, y, _ = semi_data
    scale = np.linspace(0.5, 2.0, X.shape[1])
    model = SemiSupervisedTraceRatio(norm="none").fit(X, y)
    model.feature_scale_ = scale  # any scale: the identity is about the algebra
    M = model.get_mahalanobis_matrix()
    W = model.components_.T
    np.testing.assert_allclose(M, W @ W.T, atol=1e-14)
    a, b = X[:10], X[10:20]
    diff = (a - b) * scale
    expected = np.sqrt(np.einsum("ij,jk,ik->i", diff, M, diff))
    assert np.abs(model.pair_distance(a, b) - expected).max() < 1e-9
    assert np.abs(model.score_pairs(np.stack([a, b], axis=1)) - expected).max() < 1e-9
    full = model.pairwise_distances(a, b)
    assert np.abs(np.diag(full) - expected).max() < 1e-6


def test_seeded_fits_are_identical(semi_data):
    X, y, _ = semi_data
    a = SemiSupervisedTraceRatio(norm="none").fit(X, y)
    b = SemiSupervisedTraceRatio(norm="none").fit(X, y)
    np.testing.assert_array_equal(a.components_, b.components_)
    assert a.ratio_ == b.ratio_


@pytest.mark.parametrize("name", ["supervised", "semi_supervised"])
def test_one_and_two_blas_threads_give_the_same_rankings(name):
    # d' above the directions the objective fixes: a degenerate eigenspace of the ridge
    X, classes = vgpd_like(n_clips=120, n_features=60, n_classes=6, seed=2)
    y = hide_labels(classes, labeled_classes=[0, 1, 2, 3, 4], seed=2)
    fits = []
    for threads in (1, 2):
        with threadpool_limits(limits=threads):
            fits.append(make_learner(name, norm="none").fit(X, y))
    assert fits[0].n_components_ == fits[1].n_components_
    np.testing.assert_array_equal(_rankings(fits[0], X), _rankings(fits[1], X))
    np.testing.assert_allclose(fits[0].components_, fits[1].components_, atol=1e-8)


def test_separated_classes_are_retrieved_perfectly():
    rng = np.random.default_rng(5)
    n_classes, n_features = 5, 30
    centres = rng.gamma(2.0, 1.0, size=(n_classes, n_features)) * 3
    labels = np.repeat(np.arange(n_classes), 24)
    X = centres[labels] + 0.05 * rng.gamma(1.0, 1.0, size=(labels.size, n_features))
    train = np.arange(labels.size) % 2 == 0
    y = labels[train].copy()
    y[np.arange(y.size) % 3 == 0] = -1  # a third of the training clips unlabeled
    model = SemiSupervisedTraceRatio(norm="none", n_components=4).fit(X[train], y)
    Q, D = model.transform(X[~train]), model.transform(X[train])
    assert r_precision(Q, labels[~train], D, labels[train]) == 1.0


def test_learning_beats_euclidean_on_a_noisy_dimension_problem():
    rng = np.random.default_rng(0)
    # 4 informative features of small spread, 10 of large class-free noise; N_L well above d
    labels = np.repeat(np.arange(4), 60)
    informative = np.eye(4)[labels] * 1.0 + 0.2 * rng.normal(size=(240, 4))
    nuisance = 5.0 * rng.normal(size=(240, 10))
    X = np.abs(np.hstack([informative, nuisance]) + 10.0)
    train = np.arange(240) % 2 == 0
    y = labels[train].copy()
    y[np.arange(y.size) % 2 == 0] = -1
    model = SemiSupervisedTraceRatio(norm="none", n_components=3).fit(X[train], y)
    euclid = EuclideanMetric(norm="none").fit(X[train])
    scores = {}
    for name, m in (("learned", model), ("euclid", euclid)):
        scores[name] = r_precision(
            m.transform(X[~train]), labels[~train], m.transform(X[train]), labels[train]
        )
    assert scores["learned"] > 0.6 > 0.3 > scores["euclid"]


def test_no_unlabeled_clips_falls_back_to_supervised_with_a_warning(semi_data):
    X, _, classes = semi_data
    with pytest.warns(UserWarning, match="fitting the supervised-only metric"):
        model = SemiSupervisedTraceRatio(norm="none").fit(X, classes)
    assert not model.semi_supervised_
    ref = make_learner("supervised", norm="none").fit(X, classes)
    np.testing.assert_allclose(model.components_, ref.components_, atol=1e-12)


@pytest.mark.parametrize(
    ("params", "y_kind", "match"),
    [
        ({}, "one_class", "1 labeled class"),
        ({}, "singletons", "too few labeled clips"),
        ({"n_components": 2000}, "ok", "n_components=2000 exceeds n_features=40"),
        ({"n_components": 40}, "ok", "n_components=40 must be below the rank r="),
        ({"beta_g": -1.0}, "ok", "beta_g=-1.0"),
        ({"rho_s": 1.5}, "ok", "rho_s=1.5"),
        ({"norm": "per_clip"}, "ok", "norm='per_clip'"),
        ({"residuals": "shrunk"}, "ok", "residuals='shrunk'"),
        ({"n_components": 0}, "ok", "n_components=0"),
    ],
)
def test_degenerate_inputs_raise_clear_errors(semi_data, params, y_kind, match):
    X, y, classes = semi_data
    X = X[:40]
    y = {
        "ok": y[:40],
        "one_class": np.where(np.arange(40) < 10, 0, -1),
        "singletons": np.where(np.arange(40) < 5, np.arange(40), -1),
    }[y_kind]
    with pytest.raises(ValueError, match=match):
        SemiSupervisedTraceRatio(**{"norm": "none", **params}).fit(X, y)


def test_non_finite_input_is_rejected(semi_data):
    X, y, _ = semi_data
    X = X.copy()
    X[3, 2] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        SemiSupervisedTraceRatio(norm="none").fit(X, y)
    X[3, 2] = np.inf
    with pytest.raises(ValueError, match="infinity"):
        SemiSupervisedTraceRatio(norm="none").fit(X, y)


def test_string_labels_give_the_same_metric_as_integer_labels(semi_data):
    X, y, _ = semi_data
    names = np.array(["-1" if v == -1 else f"class{v}" for v in y], dtype=object)
    a = SemiSupervisedTraceRatio(norm="none").fit(X, y)
    b = SemiSupervisedTraceRatio(norm="none").fit(X, names)
    assert b.classes_.tolist() == [f"class{v}" for v in a.classes_]
    np.testing.assert_allclose(a.components_, b.components_, atol=1e-12)


def test_options_change_the_objective_as_documented(semi_data):
    X, y, _ = semi_data
    base = SemiSupervisedTraceRatio(norm="none").fit(X, y)
    sup = make_learner("supervised", norm="none").fit(X, y)
    assert set(sup.term_traces_) == {"A", "S_sim", "ridge"}
    rdsr = make_learner("rdsr", norm="none").fit(X, y)
    assert "S_G" not in rdsr.term_traces_ and rdsr.n_nonzero_["sparse_targets"] == len(X)
    excl = SemiSupervisedTraceRatio(norm="none", sr_exclude_group_atoms=True).fit(X, y)
    n_unlabeled = int(np.sum(y == -1))
    assert excl.n_nonzero_["sparse_targets"] < base.n_nonzero_["sparse_targets"] == n_unlabeled
    summed = SemiSupervisedTraceRatio(norm="none", term_scaling="sum").fit(X, y)
    assert summed.term_traces_["S_sim"] > base.term_traces_["S_sim"]
    paper = SemiSupervisedTraceRatio(norm="none", residuals="paper").fit(X, y)
    assert paper.term_traces_["S_G"] > base.term_traces_["S_G"]  # shrunk fits leave more
    positive = SemiSupervisedTraceRatio(norm="none", positive=True).fit(X, y)
    assert positive.n_nonzero_["sparse_nnz_mean"] > 0


def test_global_robust_uses_the_sketches(semi_data):
    from kinemetric.features.normalize import fit_scale
    from kinemetric.features.sketch import SKETCH_LEVELS

    X, y, _ = semi_data
    rng = np.random.default_rng(0)
    sketches = np.sort(rng.normal(size=(len(X), len(SKETCH_LEVELS), X.shape[1])), axis=1)
    counts = np.full(len(X), 100)
    expected = fit_scale(sketches, counts, "global_robust")[0]
    model = SemiSupervisedTraceRatio().fit(X, y, frame_sketches=sketches, frame_counts=counts)
    np.testing.assert_allclose(model.feature_scale_, expected)
    plain = SemiSupervisedTraceRatio(norm="none").fit(X * expected, y)
    np.testing.assert_allclose(model.transform(X), plain.transform(X * expected), atol=1e-8)
    unscaled = SemiSupervisedTraceRatio().fit(X, y)
    np.testing.assert_array_equal(unscaled.feature_scale_, np.ones(X.shape[1]))
    with pytest.raises(ValueError, match="frame_sketches has shape"):
        SemiSupervisedTraceRatio().fit(X, y, frame_sketches=sketches[:, :, :3], frame_counts=counts)


def test_convergence_warning_when_the_solver_stops_short(semi_data):
    X, y, _ = semi_data
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        model = SemiSupervisedTraceRatio(norm="none", max_iter=1).fit(X, y)
    assert model.solver_ == "bisection"
    ref = SemiSupervisedTraceRatio(norm="none").fit(X, y)
    assert model.ratio_ == pytest.approx(ref.ratio_, rel=1e-8)


def test_selection_baselines_pick_their_blocks():
    rng = np.random.default_rng(0)
    X = rng.gamma(1.0, 1.0, size=(20, 1683))
    b0 = EuclideanMetric(norm="none").fit(X)
    np.testing.assert_allclose(b0.transform(X), X)
    np.testing.assert_allclose(
        b0.pair_distance(X[:3], X[3:6]), np.linalg.norm(X[:3] - X[3:6], axis=1)
    )
    b1 = RelationalEuclidean(norm="none").fit(X)
    assert b1.n_components_ == 120 + 270
    np.testing.assert_allclose(b1.transform(X), X[:, 1248:1638])
    np.testing.assert_allclose(b1.transform(X), X @ b1.components_.T)


def test_afs_lite_weights_follow_the_query_class():
    rng = np.random.default_rng(1)
    labels = np.repeat([0, 1], 30)
    X = rng.gamma(1.0, 1.0, size=(60, 1683))
    X[labels == 0, 50] += 6.0  # feature 50 (in JJ_d) separates class 0 from the rest
    X[labels == 1, 120] += 6.0  # feature 120 separates class 1
    y = labels.copy()
    y[::3] = -1
    model = VJRDAdaptiveFeatureSelection(norm="none").fit(X, y)
    assert model.transform(X).shape == (60, 105)
    weights = model.query_weights(X[labels == 0])
    assert np.all(weights[:, 50 - 45] > weights[:, 120 - 45])
    post = model.class_posterior(X)
    np.testing.assert_allclose(post.sum(axis=1), 1.0)
    assert np.mean(post.argmax(axis=1) == labels) > 0.9
    dist = model.pairwise_distances(X[:5], X)
    w = model.query_weights(X[:5])
    V = model.transform(X)
    explicit = np.sqrt(((V[:5, None] - V[None]) ** 2 * w[:, None]).sum(axis=2))
    np.testing.assert_allclose(dist, explicit, atol=1e-8)
    order = model.rank(X[:5], X)
    np.testing.assert_array_equal(order, np.argsort(explicit, axis=1, kind="stable"))


def test_peers_use_labeled_clips_only(semi_data):
    X, y, _ = semi_data
    lda = LabeledLDA(norm="none").fit(X, y)
    assert lda.n_components_ == len(lda.classes_) - 1
    X_changed = X.copy()
    X_changed[y == -1] += 100.0  # unlabeled clips must not matter
    lda2 = LabeledLDA(norm="none").fit(X_changed, y)
    np.testing.assert_allclose(lda.components_, lda2.components_)
    nca = LabeledNCA(norm="none", n_components=3, max_iter=20).fit(X, y)
    nca2 = LabeledNCA(norm="none", n_components=3, max_iter=20).fit(X_changed, y)
    np.testing.assert_allclose(nca.components_, nca2.components_)
    reduced = LabeledNCA(norm="none", n_components=3, pca_components=10, max_iter=20).fit(X, y)
    assert reduced.components_.shape == (3, X.shape[1])
    with pytest.raises(ValueError, match="n_components=5 exceeds min"):
        LabeledLDA(norm="none", n_components=5).fit(X, y)
    with pytest.raises(ValueError, match="pca_components=500 exceeds"):
        LabeledNCA(norm="none", pca_components=500).fit(X, y)


def test_registry_builds_every_learner():
    assert set(LEARNERS) == {
        "euclidean",
        "b1_relational",
        "vjrd_afs",
        "supervised",
        "rdsr",
        "semi_supervised",
        "nca",
        "lda",
    }
    assert make_learner("supervised").get_params()["beta_g"] == 0.0
    assert make_learner("rdsr", beta_sr=0.3).get_params()["beta_sr"] == 0.3
    assert make_learner("rdsr").sr_dictionary == "all"
    assert isinstance(clone(make_learner("nca")), LabeledNCA)
    with pytest.raises(ValueError, match="name='lmnn' is not a learner"):
        make_learner("lmnn")


def test_fitted_config_records_the_fallback_to_supervised_only():
    """Issue 13: the configuration actually fitted is an attribute, not only a warning."""
    from kinemetric.learn import SemiSupervisedTraceRatio

    rng = np.random.default_rng(0)
    X = np.abs(rng.normal(size=(60, 8))) + np.repeat(np.eye(3, 8) * 3, 20, axis=0)
    labels = np.repeat([0, 1, 2], 20)
    semi = labels.copy()
    semi[::2] = -1
    est = SemiSupervisedTraceRatio(n_components=2, norm="none", beta_g=0.03, beta_sr=0.1)
    cfg = est.fit(X, semi).fitted_config_
    assert (cfg["beta_g"], cfg["beta_sr"], cfg["fallback"]) == (0.03, 0.1, None)
    assert cfg["semi_supervised"] is True and (cfg["n_labeled"], cfg["n_unlabeled"]) == (30, 30)
    assert cfg["n_components"] == est.n_components_ and cfg["rank"] == est.rank_
    with pytest.warns(UserWarning, match="supervised-only") as record:
        cfg = est.fit(X, labels).fitted_config_
    assert (cfg["beta_g"], cfg["beta_sr"], cfg["semi_supervised"]) == (0.0, 0.0, False)
    assert cfg["fallback"] == str(record[0].message)
    assert est.get_params()["beta_g"] == 0.03  # the parameter itself is left as given
