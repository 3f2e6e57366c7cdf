from __future__ import annotations

import json

import numpy as np
import pytest

from kinemetric.evaluate.metrics import evaluate_retrieval, evaluate_within_groups, labeled_groups
from kinemetric.evaluate.report import build_report, render_markdown, write_report


def _seed_result(method, seed, noise):
    from kinemetric.evaluate.report import SeedResult

    rng = np.random.default_rng(seed)
    labels = np.repeat(np.array(["a", "b", "c", "d"]), 6)
    sources = np.where(np.isin(labels, ["a", "b"]), "s1", "s2")
    X = np.eye(4)[np.searchsorted(["a", "b", "c", "d"], labels)] * 3.0
    X = X + rng.normal(scale=noise, size=X.shape)
    q = np.arange(0, 24, 3)
    d = np.setdiff1d(np.arange(24), q)
    scores = evaluate_retrieval(X[q], labels[q], X[d], labels[d])
    within = evaluate_within_groups(X[q], labels[q], sources[q], X[d], labels[d], sources[d])
    return SeedResult(
        method=method,
        seed=seed,
        scores=scores,
        query_labels=labels[q],
        query_groups=labeled_groups(labels[q], ["a", "c"]),
        query_sources=sources[q],
        within_source=within,
        fit_seconds=0.5,
        embed_dims=4,
    )


@pytest.fixture
def results():
    return [
        _seed_result(m, s, n) for s in (0, 1, 2) for m, n in (("euclidean", 2.0), ("lda", 0.01))
    ]


def test_report_json_has_the_required_shape(results):
    report = build_report(results, config={"manifest": "x.csv"})
    assert report["seeds"] == [0, 1, 2]
    assert report["n_queries"] == 8
    assert set(report["methods"]) == {"euclidean", "lda"}
    for entry in report["methods"].values():
        for metric in ("r_precision", "map", "nn1"):
            assert set(entry[metric]) >= {"mean", "std"}
            for group in ("labeled", "unlabeled_only"):
                assert set(entry["groups"][group][metric]) >= {"mean", "std"}
        assert set(entry["within_source"]["per_source"]) == {"s1", "s2"}
        assert set(entry["within_source"]["groups"]) == {"labeled", "unlabeled_only"}
        assert set(entry["within_source"]["r_precision"]) >= {"mean", "std"}
        assert set(entry["per_class"]) == {"a", "b", "c", "d"}
        assert len(entry["pr_curve"]["overall"]) == 11
    lda = report["methods"]["lda"]
    assert lda["r_precision"]["mean"] == 1.0 and lda["r_precision"]["std"] == 0.0
    eu = report["methods"]["euclidean"]
    per_seed = [s["r_precision"] for s in eu["per_seed"]]
    assert eu["r_precision"]["mean"] == pytest.approx(np.mean(per_seed))
    assert eu["r_precision"]["std"] == pytest.approx(np.std(per_seed, ddof=1))
    json.dumps(report, allow_nan=False)  # plain JSON, NaN mapped to null


def test_methods_must_share_seeds(results):
    with pytest.raises(ValueError, match="seeds"):
        build_report(results[:-1])


def test_markdown_lists_every_method_and_group(results):
    text = render_markdown(build_report(results))
    assert "| lda | 1.000 ± 0.000" in text
    for heading in ("labeled classes", "unlabeled-only classes", "Within source", "per class"):
        assert heading in text


def test_write_report_writes_three_files(results, tmp_path):
    paths = write_report(results, tmp_path / "out")
    assert {p.name for p in paths.values()} == {"report.json", "report.md", "pr_curves.png"}
    assert paths["plot"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads(paths["json"].read_text())["seeds"] == [0, 1, 2]


def test_paired_differences_count_wins_per_seed(results):
    report = build_report(results)
    diff = report["paired"]["euclidean"]["lda"]["overall"]
    eu = [s["r_precision"] for s in report["methods"]["euclidean"]["per_seed"]]
    lda = [s["r_precision"] for s in report["methods"]["lda"]["per_seed"]]
    assert diff["mean"] == pytest.approx(np.mean(np.subtract(lda, eu)))
    assert diff["wins"] + diff["ties"] + diff["losses"] == 3
    assert diff["wins"] == sum(a > b for a, b in zip(lda, eu, strict=True))
    assert "supervised" not in report["paired"]  # only baselines that ran are compared
    assert "minus euclidean's" in render_markdown(report)
