"""The exact k-NN index: agrees with brute force, breaks ties by id, filters and excludes."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.index import ExactIndex, IndexSnapshot, LoadedModel, VectorIndex


def _ids(n: int) -> list[str]:
    return [f"c_{i:05d}" for i in range(n)]


def _brute(vectors, ids, query, k):
    d = np.sqrt(((vectors.astype(np.float64) - query.astype(np.float64)) ** 2).sum(axis=1))
    order = sorted(range(len(ids)), key=lambda i: (d[i], ids[i]))[:k]
    return [ids[i] for i in order], d[order]


def test_exact_index_satisfies_the_protocol():
    assert isinstance(ExactIndex(), VectorIndex)


@pytest.mark.parametrize("k", [1, 7, 50, 300])
def test_results_match_brute_force(k):
    rng = np.random.default_rng(1)
    vectors = rng.standard_normal((300, 12)).astype(np.float32)
    ids = _ids(300)
    shuffled = rng.permutation(300)  # build order must not matter
    index = ExactIndex().build([ids[i] for i in shuffled], vectors[shuffled], [None] * 300)
    for q in vectors[:5]:
        got_ids, got_d = index.search(q, k)
        want_ids, want_d = _brute(vectors, ids, q, k)
        assert list(got_ids) == want_ids
        np.testing.assert_allclose(got_d, want_d, rtol=1e-6, atol=1e-6)
        assert np.all(np.diff(got_d) >= 0)


def test_ties_are_broken_by_increasing_id_even_at_the_cut():
    # Five identical vectors at distance 1 from the query; k=3 must keep the three smallest ids,
    # whatever argpartition picked among the tied ones.
    ids = ["c_e", "c_b", "c_d", "c_a", "c_c", "c_z"]
    vectors = np.array([[1.0, 0], [1, 0], [1, 0], [1, 0], [1, 0], [5, 0]], dtype=np.float32)
    index = ExactIndex().build(ids, vectors, [None] * 6)
    got, dist = index.search(np.zeros(2, dtype=np.float32), 3)
    assert list(got) == ["c_a", "c_b", "c_c"]
    np.testing.assert_allclose(dist, [1.0, 1.0, 1.0])


def test_label_filter_and_exclude():
    rng = np.random.default_rng(2)
    vectors = rng.standard_normal((40, 4)).astype(np.float32)
    ids = _ids(40)
    labels = ["walk" if i % 2 else "run" for i in range(40)]
    index = ExactIndex().build(ids, vectors, labels)
    got, _ = index.search(vectors[1], 40, label="walk", exclude={ids[1], ids[2]})
    assert ids[1] not in got
    assert len(got) == 19
    assert all(labels[int(g[2:])] == "walk" for g in got)
    want, _ = _brute(vectors[1::2], ids[1::2], vectors[1], 40)
    assert list(got) == [w for w in want if w != ids[1]]
    assert index.search(vectors[1], 5, label="jump")[0].size == 0


def test_k_larger_than_the_index_returns_everything_but_the_excluded():
    vectors = np.eye(3, dtype=np.float32)
    index = ExactIndex().build(["a", "b", "c"], vectors, [None] * 3)
    got, _ = index.search(vectors[0], 10, exclude={"a", "unknown"})
    assert sorted(got) == ["b", "c"]
    assert index.search(vectors[0], 10, exclude={"a", "b", "c"})[0].size == 0


def test_empty_index_answers_empty():
    index = ExactIndex().build([], np.empty((0, 5)), [])
    ids, dist = index.search(np.zeros(5), 3)
    assert ids.size == 0 and dist.size == 0


def test_bad_input_is_refused():
    index = ExactIndex().build(["a"], np.ones((1, 3)), [None])
    with pytest.raises(ValueError, match="k must be at least 1"):
        index.search(np.ones(3), 0)
    with pytest.raises(ValueError, match="dimension 4"):
        index.search(np.ones(4), 1)
    with pytest.raises(ValueError, match="unique"):
        ExactIndex().build(["a", "a"], np.ones((2, 3)), [None, None])
    with pytest.raises(ValueError, match="finite"):
        ExactIndex().build(["a"], np.full((1, 3), np.nan), [None])
    with pytest.raises(ValueError, match="same length"):
        ExactIndex().build(["a", "b"], np.ones((1, 3)), [None])


def test_stored_vectors_are_read_only():
    index = ExactIndex().build(["a"], np.ones((1, 3)), ["x"])
    view = index.vector("a")
    assert view is not None and index.vector("b") is None
    with pytest.raises(ValueError):
        view[0] = 2.0
    assert index.label_of("a") == "x"


def test_snapshot_embeds_with_the_model_and_builds_euclidean_lazily():
    rng = np.random.default_rng(3)
    vgpd = rng.random((6, 8))
    scale = rng.random(8)
    components = rng.standard_normal((3, 8))
    ids = _ids(6)
    model = LoadedModel(version=2, descriptor="vgpd@1", components=components, feature_scale=scale)
    learned = ExactIndex().build(ids, (vgpd * scale) @ components.T, [None] * 6)
    calls = []

    def load(public_ids):
        calls.append(list(public_ids))
        return vgpd[[ids.index(p) for p in public_ids]]

    snap = IndexSnapshot(
        catalog_version=4,
        descriptor="vgpd@1",
        model=model,
        feature_scale=scale,
        learned=learned,
        euclidean=None,
        names={i: i for i in ids},
        labels={i: None for i in ids},
        load_vectors=load,
    )
    assert snap.model_version == 2 and snap.size == 6 and ids[0] in snap
    np.testing.assert_allclose(snap.embed(vgpd[0], "learned"), learned.vector(ids[0]), rtol=1e-5)
    euclid = snap.index_for("euclidean")
    assert snap.index_for("euclidean") is euclid and len(calls) == 1  # built once
    np.testing.assert_allclose(euclid.vector(ids[3]), vgpd[3] * scale, rtol=1e-6)


def test_scale_without_model_matches_fit_scale_and_samples_a_large_library(
    app, ready_clips, monkeypatch
):
    from kinemetric.features.normalize import fit_scale
    from service.core import index as index_module
    from service.core.db.repositories import ClipRepository

    with app.state.session_factory() as session:
        clips = ClipRepository(session).ready_clips(descriptor="vgpd@1")
        clip_ids = [c.id for c in clips]
        exact = index_module._fit_scale_on_ready(session, "vgpd@1", clip_ids)
        monkeypatch.setattr(index_module, "_SCALE_SAMPLE_CLIPS", 3)
        sampled = index_module._fit_scale_on_ready(session, "vgpd@1", clip_ids)
    sketches = np.stack([c.sketch for c in clips])
    frames = [c.n_frames_used for c in clips]
    want, _, _ = fit_scale(sketches, frames, "global_robust")
    np.testing.assert_allclose(exact, want)
    picked = [0, 2, 5]  # 3 of 6 clips, evenly spaced in id order, first and last included
    want3, _, _ = fit_scale(sketches[picked], [frames[i] for i in picked], "global_robust")
    np.testing.assert_allclose(sampled, want3)


def test_no_model_scale_is_kept_while_the_library_grows_a_little(
    app, client, ready_clips, monkeypatch
):
    # Refitting on every newly ready clip made each search during a bulk import pay a whole
    # sketch merge; the scale is refitted only once the ready set has grown by 25 %.
    from service.core import index as index_module
    from tests.service.helpers import bvh_bytes, make_ready, upload

    fits = []
    real_fit = index_module._fit_scale_on_ready

    def counting_fit(session, descriptor, clip_ids):
        fits.append(len(clip_ids))
        return real_fit(session, descriptor, clip_ids)

    monkeypatch.setattr(index_module, "_fit_scale_on_ready", counting_fit)
    index = app.state.index
    first = index.current()
    assert fits == [6] and first.scale_clips == 6 and first.size == 6
    rng = np.random.default_rng(11)

    def add_clip(seed: int) -> None:
        clip = upload(client, bvh_bytes(500 + seed), filename=f"g{seed}.bvh").json()
        make_ready(app, clip["id"], rng.random(first.feature_scale.shape[0]))

    add_clip(0)  # 7 clips: within 25 % of 6, the scale is reused
    second = index.current()
    assert second.size == 7 and fits == [6]
    assert second.feature_scale is first.feature_scale and second.scale_clips == 6
    add_clip(1)  # 8 clips: more than 1.25 x 6, refitted on all
    third = index.current()
    assert third.size == 8 and fits == [6, 8] and third.scale_clips == 8


def test_finite_rows_keeps_what_float32_distances_can_rank(monkeypatch):
    import service.core.index
    from service.core.index import FLOAT32_MAX, finite_rows, row_problem

    monkeypatch.setattr(service.core.index, "_CHECK_ROWS", 2)  # several chunks
    x = np.random.default_rng(0).random((7, 5))
    x[1, 3] = np.nan
    x[2, 0] = np.inf
    x[3, 4] = 4.76e43  # finite float64, beyond float32
    x[4] = 1e19  # each value a float32, but |x|^2 = 5e38 overflows float32
    x[5] = 4e18  # |x|^2 = 8e37: just inside FLOAT32_MAX / 4
    assert finite_rows(x).tolist() == [True, False, False, False, False, True, True]
    assert finite_rows(x[0]).tolist() == [True]
    assert finite_rows(np.empty((0, 5))).shape == (0,)
    assert row_problem(x[0]) is None
    assert row_problem(x[1]) == "feature 3 is nan (1 value(s) not finite)"
    assert row_problem(x[3]).startswith("feature 4 is 4.76e+43, beyond float32")
    assert "too large for float32 distances" in row_problem(x[4])
    assert np.isfinite(np.float32(FLOAT32_MAX))
    # Any two kept rows have a finite float32 squared distance.
    a, b = np.float32(4e18) * np.ones(5, np.float32), np.float32(-4e18) * np.ones(5, np.float32)
    assert np.isfinite(np.sum((a - b) ** 2, dtype=np.float32))


def test_the_lazy_euclidean_index_leaves_out_a_row_it_cannot_hold():
    ids = _ids(4)
    vgpd = np.random.default_rng(5).random((4, 8))
    vgpd[2, 1] = 4.76e43  # a row that slipped past the rebuild's screening
    snap = IndexSnapshot(
        catalog_version=1,
        descriptor="vgpd@1",
        model=LoadedModel(
            version=1, descriptor="vgpd@1", components=np.eye(3, 8), feature_scale=np.ones(8)
        ),
        feature_scale=np.ones(8),
        learned=ExactIndex().build(ids, vgpd[:, :3] * 0, [None] * 4),
        euclidean=None,
        names={i: i for i in ids},
        labels={i: None for i in ids},
        load_vectors=lambda public_ids: vgpd[[ids.index(p) for p in public_ids]],
    )
    euclid = snap.euclidean()  # before the fix: ValueError "vectors must be finite"
    assert euclid.ids.tolist() == [ids[0], ids[1], ids[3]]
    found, dist = euclid.search(vgpd[0], 3)
    assert found.tolist()[0] == ids[0] and np.isfinite(dist).all()
