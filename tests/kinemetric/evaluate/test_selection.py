from __future__ import annotations

import numpy as np
import pytest

from kinemetric.errors import KinemetricError
from kinemetric.evaluate.selection import (
    DEFAULT_GRID,
    InsufficientLabelsError,
    fit_with_validation,
    validation_split,
)


def _noisy_problem(seed=0, n_classes=4, per_class=12, n_features=40, n_signal=3, label_share=0.5):
    """Classes differ in a few features; many high-variance noise features drown them."""
    rng = np.random.default_rng(seed)
    labels = np.repeat(np.arange(n_classes), per_class)
    X = rng.normal(scale=1.0, size=(labels.size, n_features))
    centres = rng.normal(scale=3.0, size=(n_classes, n_signal))
    X[:, :n_signal] = centres[labels] + rng.normal(scale=0.3, size=(labels.size, n_signal))
    X[:, n_signal:] *= 4.0
    X = X - X.min() + 0.1  # non-negative, like VGPD
    y = labels.copy()
    hidden = rng.random(labels.size) > label_share
    y[hidden] = -1
    return X, y, labels


def test_selection_picks_a_grid_config_that_beats_euclidean_on_a_noisy_problem():
    X, y, _ = _noisy_problem()
    calls = []
    result = fit_with_validation(X, y, progress=lambda f, m: calls.append((f, m)), rule="best")
    m = result.metrics
    assert set(m) >= {"validation", "euclidean_baseline", "grid"}
    assert len(m["grid"]) == len(DEFAULT_GRID)
    assert {k: result.params[k] for k in ("beta_g", "beta_sr")} in [dict(g) for g in DEFAULT_GRID]
    assert m["validation"]["r_precision"] == max(row["r_precision"] for row in m["grid"])
    assert m["validation"]["r_precision"] > m["euclidean_baseline"]["r_precision"]
    assert m["beats_euclidean"] is True and result.beats_euclidean
    assert m["loses_to_euclidean"] is False and not result.loses_to_euclidean
    Z = result.estimator.transform(X)
    assert Z.shape[0] == X.shape[0]
    fractions = [f for f, _ in calls]
    assert fractions == sorted(fractions) and fractions[0] == 0.0 and fractions[-1] == 1.0
    assert all(isinstance(msg, str) and msg for _, msg in calls)


def test_one_se_rule_keeps_the_preferred_config_unless_another_is_clearly_better():
    X, y, _ = _noisy_problem(seed=5, n_classes=6, n_signal=5, per_class=14)
    clear = fit_with_validation(
        X,
        y,
        grid=[
            {"beta_g": 0.0, "beta_sr": 0.0, "n_components": 1},
            {"beta_g": 0.0, "beta_sr": 0.0, "n_components": 5},
        ],
    )
    m = clear.metrics
    assert m["rule"] == "one_se" and m["best_index"] == 1
    assert m["best_gain_over_preferred"] > m["best_gain_standard_error"]
    assert m["chosen_index"] == 1 and clear.params["n_components"] == 5
    default = fit_with_validation(X, y)
    m = default.metrics
    assert m["grid"][0]["params"]["beta_g"] == 0.03 and m["grid"][0]["params"]["beta_sr"] == 0.1
    keep = m["best_index"] == 0 or m["best_gain_over_preferred"] <= m["best_gain_standard_error"]
    assert m["chosen_index"] == (0 if keep else m["best_index"])


def test_a_model_that_cannot_beat_euclidean_says_so():
    # Perfectly separated classes: Euclidean is already perfect, a learner can at best tie.
    rng = np.random.default_rng(1)
    labels = np.repeat(np.arange(3), 8)
    X = np.eye(3)[labels] * 10.0 + rng.normal(scale=0.01, size=(labels.size, 3)) + 1.0
    y = labels.copy()
    y[::3] = -1
    result = fit_with_validation(X, y, grid=[{"beta_g": 0.0, "beta_sr": 0.0}])
    m = result.metrics
    assert m["euclidean_baseline"]["r_precision"] == 1.0
    assert m["beats_euclidean"] is False
    assert m["margin_over_euclidean"] <= 0.0
    assert result.loses_to_euclidean is (m["margin_over_euclidean"] < 0)


def test_user_params_override_every_grid_entry():
    X, y, _ = _noisy_problem(seed=2)
    result = fit_with_validation(
        X, y, params={"n_components": 5}, grid=[{"beta_g": 0.0, "beta_sr": 0.0}, {"beta_g": 0.3}]
    )
    assert result.params["n_components"] == 5
    assert all(row["params"]["n_components"] == 5 for row in result.metrics["grid"])
    assert result.estimator.transform(X).shape == (X.shape[0], 5)


def test_string_labels_with_minus_one_strings_work():
    X, y, _ = _noisy_problem(seed=3)
    ys = np.array(["-1" if v == -1 else f"class_{v}" for v in y], dtype=object)
    result = fit_with_validation(X, ys, grid=[{"beta_g": 0.0, "beta_sr": 0.0}])
    assert result.metrics["n_labeled"] == int(np.count_nonzero(y >= 0))


@pytest.mark.parametrize(
    ("y", "needed"),
    [
        ([-1, -1, -1, -1], 4),
        ([0, -1, -1, -1], 3),
        ([0, 0, 0, -1], 2),
        ([0, 0, 1, -1], 1),
        ([0, 1, 2, 3], 2),
    ],
)
def test_too_few_labels_raise_a_clear_error(y, needed):
    X = np.random.default_rng(0).random((len(y), 5))
    with pytest.raises(InsufficientLabelsError) as info:
        fit_with_validation(X, np.array(y))
    err = info.value
    assert isinstance(err, KinemetricError)
    assert err.n_more_needed == needed
    assert "at least 2 labeled classes with at least 2 labeled clips each" in str(err)
    assert f"label at least {needed} more clip" in str(err)


def test_smallest_possible_library_trains():
    X = (
        np.random.default_rng(0).random((6, 5))
        + np.repeat(np.eye(2), 3, axis=0)[:, [0, 1] * 2 + [0]]
    )
    y = np.array([0, 0, 1, 1, -1, -1])
    result = fit_with_validation(X, y, grid=[{"beta_g": 0.0, "beta_sr": 0.0}])
    assert result.metrics["n_validation"] == 1
    assert result.metrics["n_fit"] == 5
    assert result.estimator.transform(X).shape[0] == 6


def test_validation_split_is_stratified_and_keeps_one_clip_per_class():
    y = np.array([0] * 8 + [1] * 2 + [2] + [-1] * 5)
    fit_idx, val_idx = validation_split(y, validation_fraction=0.25, random_state=0)
    assert np.intersect1d(fit_idx, val_idx).size == 0
    assert fit_idx.size + val_idx.size == y.size
    held = y[val_idx]
    assert np.count_nonzero(held == 0) == 2 and np.count_nonzero(held == 1) == 1
    assert not np.any(held == 2) and not np.any(held == -1)
    again = validation_split(y, validation_fraction=0.25, random_state=0)
    np.testing.assert_array_equal(again[1], val_idx)


def test_two_classes_of_two_clips_keep_a_same_class_pair_for_fitting():
    y = np.array([0, 0, 1, 1, -1])
    fit_idx, val_idx = validation_split(y)
    assert val_idx.size == 1
    fit_labels = y[fit_idx][y[fit_idx] >= 0]
    assert np.max(np.bincount(fit_labels)) == 2


def test_selection_with_shared_terms_scores_every_configuration_as_independent_fits():
    """Issue 13 item 1: computing the beta-independent terms once changes no result."""
    from kinemetric.evaluate._prescale import ScaleCache
    from kinemetric.evaluate.metrics import evaluate_retrieval
    from kinemetric.evaluate.selection import _codes
    from kinemetric.learn import make_learner

    X, y, _ = _noisy_problem(seed=2)
    result = fit_with_validation(X, y)
    fit_idx, val_idx = validation_split(y)
    codes = _codes(y)
    known = fit_idx[codes[fit_idx] >= 0]
    fit_in = ScaleCache(X[fit_idx], None, None).fit_inputs("semi_supervised", {})
    for row, cfg in zip(result.metrics["grid"], DEFAULT_GRID, strict=True):
        est = make_learner("semi_supervised", **{**fit_in.params, **cfg}).fit(fit_in.X, y[fit_idx])
        scores = evaluate_retrieval(
            est.transform(fit_in.prepare(X[val_idx])),
            codes[val_idx],
            est.transform(fit_in.prepare(X[known])),
            codes[known],
        )
        assert row["r_precision"] == pytest.approx(scores.r_precision, abs=1e-12)
        assert row["map"] == pytest.approx(scores.map, abs=1e-12)
    fitted = result.metrics["fitted"]
    assert fitted == {
        "rank": result.estimator.rank_,
        "n_components": result.estimator.n_components_,
        "max_rank": 512,
        "max_unlabeled": 2000,
        **result.estimator.fitted_config_,
    }
    chosen = {k: result.params[k] for k in ("beta_g", "beta_sr")}
    alone = make_learner("semi_supervised", **chosen).fit(X, y)
    np.testing.assert_allclose(result.estimator.transform(X), alone.transform(X), atol=1e-8)


def test_selection_progress_names_the_step():
    X, y, _ = _noisy_problem(seed=1)
    messages = []
    fit_with_validation(X, y, progress=lambda f, m: messages.append(m))
    n = len(DEFAULT_GRID)
    for i in range(1, n + 1):
        assert any(m.startswith(f"configuration {i} of {n}: ") for m in messages), i
    assert any(m.startswith("refit: ") for m in messages)
    assert any(m.startswith("euclidean baseline") for m in messages)


def test_paired_difference_calls_a_difference_within_two_standard_errors_a_tie():
    from kinemetric.evaluate.selection import TIE_SE, paired_difference

    rng = np.random.default_rng(0)
    a = rng.random(72)
    noise = a + rng.normal(scale=0.05, size=72)
    out = paired_difference(a - 0.003, a)  # a constant shift: se 0, clearly worse
    assert out["verdict"] == "worse" and out["se"] == pytest.approx(0.0, abs=1e-12)
    out = paired_difference(noise, a)
    d = noise - a
    assert out["se"] == pytest.approx(d.std(ddof=1) / np.sqrt(72))
    assert out["n_queries"] == 72 and out["tie_se"] == TIE_SE
    assert (abs(out["mean"]) <= TIE_SE * out["se"]) == (out["verdict"] == "tie")
    assert paired_difference(a + 0.2 + rng.normal(scale=0.05, size=72), a)["verdict"] == "better"
    nan = np.array([np.nan, 0.5, 0.7])
    assert paired_difference(nan, [0.1, 0.5, 0.5])["n_queries"] == 2  # unscored queries drop
    single = paired_difference([0.9], [0.1])
    assert (single["verdict"], single["se"]) == ("tie", None)  # one query measures no noise


def test_selection_compares_with_another_configuration_on_the_same_queries():
    X, y, _ = _noisy_problem(seed=2)
    grid = [{"beta_g": 0.0, "beta_sr": 0.0}, {"beta_g": 0.03, "beta_sr": 0.1}]
    in_grid = fit_with_validation(X, y, grid=grid, compare=grid[1], rule="best")
    cmp = in_grid.metrics["paired"]["compare"]
    assert cmp["grid_index"] == 1 and "fit_seconds" not in cmp  # reused, not fitted again
    assert cmp["r_precision"] == in_grid.metrics["grid"][1]["r_precision"]
    assert cmp["n_queries"] == in_grid.metrics["n_validation"]
    if in_grid.metrics["chosen_index"] == 1:
        assert (cmp["mean"], cmp["se"], cmp["verdict"]) == (0.0, 0.0, "tie")
    messages = []
    other = fit_with_validation(
        X,
        y,
        grid=grid[:1],
        compare={"beta_g": 0.3, "beta_sr": 0.3},
        progress=lambda f, m: messages.append(m),
    )
    cmp = other.metrics["paired"]["compare"]
    assert cmp["grid_index"] is None and cmp["fit_seconds"] > 0
    assert cmp["verdict"] in ("better", "worse", "tie") and cmp["n_queries"] > 1
    assert any(m.startswith("active model's configuration") for m in messages)
    euclid = other.metrics["paired"]["euclidean"]
    assert euclid["mean"] == pytest.approx(
        other.metrics["validation"]["r_precision"]
        - other.metrics["euclidean_baseline"]["r_precision"]
    )
    bad = fit_with_validation(X, y, grid=grid[:1], compare={"no_such_param": 1})
    assert "no_such_param" in bad.metrics["paired"]["compare"]["error"]


def test_selection_records_the_fallback_to_supervised_only_and_the_classes_left_out():
    X, y, labels = _noisy_problem(seed=1, label_share=1.1)  # every clip labeled
    y = labels.copy()
    y[-1] = 7  # a class of one clip
    with pytest.warns(UserWarning, match="supervised-only"):
        result = fit_with_validation(X, y, grid=[{"beta_g": 0.03, "beta_sr": 0.1}])
    fitted = result.metrics["fitted"]
    assert fitted["semi_supervised"] is False and "supervised-only" in fitted["fallback"]
    assert (fitted["beta_g"], fitted["beta_sr"]) == (0.0, 0.0)
    assert result.metrics["grid"][0]["fitted"]["semi_supervised"] is False
    assert result.params["beta_g"] == 0.03  # what was asked stays recorded beside it
    classes = result.metrics["classes"]
    assert classes["7"] == {"n_clips": 1, "n_fit": 1, "n_validation": 0}
    assert sum(c["n_validation"] for c in classes.values()) == result.metrics["n_validation"]
    assert [c["label"] for c in result.metrics["left_out"]] == ["7"]
    assert "1 labeled clip" in result.metrics["left_out"][0]["reason"]


def test_the_job_merges_the_sketches_once_for_the_grid_and_the_refit(monkeypatch):
    """The normalisation scale uses no label: one merge of every clip's sketch serves all fits."""
    import kinemetric.features.normalize as normalize
    from kinemetric.features.sketch import SKETCH_LEVELS

    X, y, _ = _noisy_problem(seed=3, n_features=1683)
    rng = np.random.default_rng(3)
    sketches = np.sort(rng.random((len(X), len(SKETCH_LEVELS), 1683)), axis=1)
    counts = rng.integers(20, 200, size=len(X))
    calls = []
    real = normalize.sketch_quantiles

    def counted(s, n, q, **kw):
        calls.append(len(s))
        return real(s, n, q, **kw)

    monkeypatch.setattr(normalize, "sketch_quantiles", counted)
    fit_with_validation(X, y, sketches, counts, grid=[{}])  # baseline, one fit, the refit
    assert calls == [len(X)]  # once, on every clip
