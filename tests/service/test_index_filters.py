"""Filters, batches and pages of the exact index, against brute force on random data."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from service.core.filters import ClipFilter, ClipMetadata, filter_mask
from service.core.index import ExactIndex

N = 400
LABELS = ["walk", "run", "jump", "kick", None]
FORMATS = ["bvh", "amc", "c3d", "joints"]
T0 = datetime(2026, 1, 1, tzinfo=UTC)


def _library(seed: int = 0, n: int = N):
    rng = np.random.default_rng(seed)
    ids = [f"c_{i:05d}" for i in range(n)]
    vectors = rng.standard_normal((n, 8)).astype(np.float32)
    values = {
        "labels": [LABELS[i] for i in rng.integers(0, len(LABELS), n)],
        "names": [
            f"{'Kick' if i % 7 == 0 else 'walk'}_{'ÄÖ' if i % 11 == 0 else ''}{i}" for i in range(n)
        ],
        "formats": [FORMATS[i] for i in rng.integers(0, len(FORMATS), n)],
        "source_joints": [
            None if i % 13 == 0 else int(j) for i, j in enumerate(rng.choice([22, 31, 15], n))
        ],
        "duration_s": [
            None if i % 17 == 0 else float(d) for i, d in enumerate(rng.uniform(0.5, 10, n))
        ],
        "fps": [
            None if i % 19 == 0 else float(f)
            for i, f in enumerate(rng.choice([30.0, 60.0, 120.0], n))
        ],
        "created_at": [T0 + timedelta(minutes=int(m)) for m in rng.integers(0, 10_000, n)],
    }
    return ids, vectors, values


def _oracle(values: dict, where: ClipFilter) -> np.ndarray:
    """The filter applied row by row in plain Python."""
    n = len(values["labels"])
    out = np.ones(n, dtype=bool)
    for i in range(n):
        lab, fmt = values["labels"][i], values["formats"][i]
        joints, dur, fps = values["source_joints"][i], values["duration_s"][i], values["fps"][i]
        created, name = values["created_at"][i], values["names"][i]
        ok = True
        if where.labels is not None:
            ok &= lab in where.labels
        if where.unlabeled is not None:
            ok &= (lab is None) == where.unlabeled
        if where.formats is not None:
            ok &= fmt in where.formats
        if where.source_joints is not None:
            ok &= joints is not None and joints in where.source_joints
        if where.min_duration_s is not None:
            ok &= dur is not None and dur >= where.min_duration_s
        if where.max_duration_s is not None:
            ok &= dur is not None and dur <= where.max_duration_s
        if where.min_fps is not None:
            ok &= fps is not None and fps >= where.min_fps
        if where.max_fps is not None:
            ok &= fps is not None and fps <= where.max_fps
        if where.created_after is not None:
            ok &= created > where.created_after
        if where.created_before is not None:
            before = where.created_before
            ok &= created < (before if before.tzinfo else before.replace(tzinfo=UTC))
        if where.name_contains is not None:
            ok &= where.name_contains.casefold() in name.casefold()
        out[i] = ok
    return out


FILTERS = {
    "labels": ClipFilter(labels=("run", "kick")),
    "one_label": ClipFilter(labels=("jump",)),
    "label_not_held": ClipFilter(labels=("dance",)),
    "unlabeled": ClipFilter(unlabeled=True),
    "labeled": ClipFilter(unlabeled=False),
    "formats": ClipFilter(formats=("amc", "c3d")),
    "source_joints": ClipFilter(source_joints=(31,)),
    "duration": ClipFilter(min_duration_s=2.0, max_duration_s=4.5),
    "min_duration": ClipFilter(min_duration_s=9.0),
    "fps": ClipFilter(min_fps=50.0, max_fps=60.0),
    "max_fps": ClipFilter(max_fps=30.0),
    "name": ClipFilter(name_contains="kICK"),
    "name_unicode": ClipFilter(name_contains="äö"),
    "created_after": ClipFilter(created_after=T0 + timedelta(minutes=5000)),
    "created_before": ClipFilter(created_before=T0 + timedelta(minutes=300)),
    "created_naive": ClipFilter(created_before=datetime(2026, 1, 1, 5)),
    "combined": ClipFilter(
        labels=("walk", "run"), formats=("bvh",), min_fps=40.0, name_contains="walk"
    ),
    "nothing": ClipFilter(min_duration_s=11.0),
}


def _meta(values: dict) -> ClipMetadata:
    return ClipMetadata.build(**values)


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_filter_mask_matches_the_row_by_row_oracle(name):
    _, _, values = _library()
    got = filter_mask(_meta(values), FILTERS[name])
    want = _oracle(values, FILTERS[name])
    np.testing.assert_array_equal(got, want)
    if name not in ("label_not_held", "nothing"):
        assert 0 < got.sum() < N, name  # the case tests something


def _brute(vectors, ids, query, rows, k, offset=0, exclude=()):
    q = query.astype(np.float32).astype(np.float64)
    d = np.sqrt(((vectors.astype(np.float64) - q) ** 2).sum(axis=1))
    keep = [i for i in rows if ids[i] not in exclude]
    order = sorted(keep, key=lambda i: (d[i], ids[i]))[offset : offset + k]
    return [ids[i] for i in order], d[order]


@pytest.mark.parametrize("name", sorted(FILTERS))
def test_filtered_search_is_the_exact_k_best_among_the_matching_clips(name):
    ids, vectors, values = _library(1)
    shuffled = np.random.default_rng(5).permutation(N)  # build order must not matter
    meta = _meta(values).take(shuffled)
    index = ExactIndex().build(
        [ids[i] for i in shuffled], vectors[shuffled], [values["labels"][i] for i in shuffled], meta
    )
    rows = np.flatnonzero(_oracle(values, FILTERS[name]))
    for qi in (0, 3, 99):
        for k in (1, 5, 60):
            got, dist = index.search(vectors[qi], k, exclude={ids[qi]}, where=FILTERS[name])
            want, want_d = _brute(vectors, ids, vectors[qi], rows, k, exclude={ids[qi]})
            assert list(got) == want
            np.testing.assert_allclose(dist, want_d, rtol=1e-12, atol=1e-12)


def test_filter_and_the_v1_label_are_anded():
    ids, vectors, values = _library(2)
    index = ExactIndex().build(ids, vectors, values["labels"], _meta(values))
    where = ClipFilter(formats=("bvh",))
    got, _ = index.search(vectors[0], N, label="run", where=where)
    want = [
        ids[i] for i in range(N) if values["labels"][i] == "run" and values["formats"][i] == "bvh"
    ]
    assert sorted(got) == sorted(want) and len(want) > 0
    both = ClipFilter(labels=("walk",))
    assert index.search(vectors[0], N, label="run", where=both)[0].size == 0


def test_an_index_without_metadata_filters_on_labels_and_matches_nothing_else():
    ids, vectors, values = _library(3)
    index = ExactIndex().build(ids, vectors, values["labels"])
    got, _ = index.search(vectors[0], N, where=ClipFilter(labels=("walk",)))
    assert sorted(got) == sorted(
        i for i, lab in zip(ids, values["labels"], strict=True) if lab == "walk"
    )
    assert index.search(vectors[0], N, where=ClipFilter(min_fps=0.0))[0].size == 0


def test_pages_concatenate_to_one_big_k_with_ties_by_id():
    ids, vectors, values = _library(4)
    vectors[10:40] = vectors[10]  # 30 identical vectors: ties across page boundaries
    index = ExactIndex().build(ids, vectors, values["labels"], _meta(values))
    for where in (None, FILTERS["labeled"]):
        big, big_d = index.search(vectors[10], 120, where=where)
        pages = [index.search(vectors[10], 7, where=where, offset=o) for o in range(0, 126, 7)]
        got = np.concatenate([p[0] for p in pages])
        np.testing.assert_array_equal(got[:120], big)
        np.testing.assert_array_equal(np.concatenate([p[1] for p in pages])[:120], big_d)
    n_match = int(filter_mask(_meta(values), FILTERS["labeled"]).sum())
    assert index.search(vectors[0], 5, where=FILTERS["labeled"], offset=n_match)[0].size == 0
    assert index.search(vectors[0], 5, where=FILTERS["labeled"], offset=n_match - 2)[0].size == 2


@pytest.mark.parametrize("where", [None, FILTERS["labels"], FILTERS["nothing"]])
def test_search_many_equals_one_search_per_query_exactly(where):
    ids, vectors, values = _library(5)
    index = ExactIndex().build(ids, vectors, values["labels"], _meta(values))
    rng = np.random.default_rng(0)
    picks = rng.integers(0, N, 70)  # more than one block of the batch
    ks = [int(k) for k in rng.integers(1, 40, 70)]
    offsets = [int(o) for o in rng.integers(0, 30, 70)]
    excludes = [{ids[p]} if i % 2 else None for i, p in enumerate(picks)]
    many = index.search_many(vectors[picks], ks, where=where, excludes=excludes, offsets=offsets)
    for i, p in enumerate(picks):
        one = index.search(vectors[p], ks[i], exclude=excludes[i], where=where, offset=offsets[i])
        np.testing.assert_array_equal(many[i][0], one[0])
        np.testing.assert_array_equal(many[i][1], one[1])  # bit for bit


def test_search_many_refuses_mismatched_arguments():
    ids, vectors, values = _library(6, n=20)
    index = ExactIndex().build(ids, vectors, values["labels"])
    with pytest.raises(ValueError, match="2 queries but 1 k"):
        index.search_many(vectors[:2], [3])
    with pytest.raises(ValueError, match="offset must be at least 0"):
        index.search(vectors[0], 3, offset=-1)


def test_the_cut_is_exact_when_float32_distances_nearly_tie():
    # Large-norm vectors whose distances to the query differ below float32 resolution of the
    # expanded form: the rows within its error bound are re-ranked on exact distances.
    rng = np.random.default_rng(7)
    base = (rng.standard_normal(16) * 300).astype(np.float32)
    vectors = np.repeat(base[None, :], 200, axis=0)
    vectors[:, 0] += (rng.permutation(200) * 1e-3).astype(np.float32)
    ids = [f"c_{i:05d}" for i in range(200)]
    index = ExactIndex().build(ids, vectors, [None] * 200)
    query = base.copy()
    for k in (1, 3, 10, 50):
        got, _ = index.search(query, k)
        want, _ = _brute(vectors, ids, query, range(200), k)
        assert list(got) == want


@pytest.mark.parametrize("needle", ["kick", "KICK_1", "öä", "9", "_", "zzz", "walk_"])
def test_name_filter_on_a_large_library_scans_the_joined_names_like_the_oracle(needle):
    ids, _, values = _library(8, n=6000)  # above the per-row threshold: the joined scan
    values["names"][5] = "kickkick_kick"  # several hits in one name
    values["names"][-1] = "last_KICK"  # a hit in the last name
    where = ClipFilter(name_contains=needle)
    got = filter_mask(_meta(values), where)
    np.testing.assert_array_equal(got, _oracle(values, where))
    combined = ClipFilter(name_contains=needle, formats=("bvh",))
    np.testing.assert_array_equal(filter_mask(_meta(values), combined), _oracle(values, combined))


@pytest.mark.parametrize("k", [1, 10, 64, 200])
def test_the_sampled_kth_bound_keeps_large_searches_exact(k):
    # Large enough that the k-th smallest is found from a 1/16 sample's bound (k <= n / 256),
    # with ties (repeated vectors) and excluded rows (inf) inside the sample.
    rng = np.random.default_rng(9)
    n = 60_000
    vectors = rng.standard_normal((n, 6)).astype(np.float32)
    vectors[::3] = vectors[0]  # a third of the rows tie exactly
    ids = [f"c_{i:06d}" for i in range(n)]
    index = ExactIndex().build(ids, vectors, [None] * n)
    for q in (vectors[0], vectors[1], vectors[2] * 3):
        exclude = {ids[i] for i in range(0, 3000, 16)}
        got, dist = index.search(q, k, exclude=exclude)
        want, want_d = _brute(vectors, ids, q, range(n), k, exclude=exclude)
        assert list(got) == want
        np.testing.assert_allclose(dist, want_d, rtol=1e-12, atol=1e-12)


def test_the_cache_of_matching_rows_is_bounded(monkeypatch):
    import service.core.index as index_module

    ids, vectors, values = _library(10)
    index = ExactIndex().build(ids, vectors, values["labels"], _meta(values))
    monkeypatch.setattr(index_module, "_MASK_CACHE_BYTES", 3 * N * 8)  # three full filters
    for i in range(10):
        index.matching_rows(ClipFilter(min_duration_s=0.0 + i * 1e-9))  # most rows match
    assert len(index._mask_cache) == 3
    monkeypatch.setattr(index_module, "_MASK_CACHE", 4)
    for i in range(10):
        index.matching_rows(ClipFilter(min_duration_s=9.9 + i * 1e-3))  # few rows match
    assert len(index._mask_cache) == 4
    rows = index.matching_rows(ClipFilter(min_duration_s=9.9 + 9e-3))  # cached: the same object
    assert rows is index.matching_rows(ClipFilter(min_duration_s=9.9 + 9e-3))
