"""``explain`` on /v1/search and /v1/search/upload: each hit's distance split among groups."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.features.groups import descriptor_groups
from kinemetric.synth import generate
from tests.service.helpers import install_model

GROUPS = descriptor_groups("vgpd@1")  # the API tests store hand-made VGPD vectors
ALL = len(GROUPS.groups)


def _shares(vgpd, scale, q, h, components=None):
    """Every group's share of d(q, h)^2, computed straight from the definition."""
    delta = (vgpd[q] - vgpd[h]) * scale
    m = np.eye(delta.size) if components is None else components.T @ components
    m_delta = m @ delta
    d2 = delta @ m_delta
    return {
        g.key: float(delta[GROUPS.members(i)] @ m_delta[GROUPS.members(i)] / d2)
        for i, g in enumerate(GROUPS.groups)
    }


def _search(client, **body):
    r = client.post("/v1/search", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def test_without_explain_hits_have_no_explain_field(client, app, ready_clips):
    ids, _, _ = ready_clips
    for body in ({"clip_id": ids[0]}, {"clip_id": ids[0], "explain": False, "explain_top": 5}):
        hits = _search(client, **body)["results"]
        assert hits and all("explain" not in h for h in hits)
        assert all(set(h) == {"clip_id", "distance", "label", "name"} for h in hits)


@pytest.mark.parametrize("metric", ["learned", "euclidean"])
def test_explain_gives_exact_shares_under_the_model(client, app, ready_clips, metric):
    ids, vgpd, _ = ready_clips
    rng = np.random.default_rng(5)
    components, scale = rng.standard_normal((4, 1683)), rng.random(1683)
    install_model(app, components, scale)
    body = _search(client, clip_id=ids[0], k=4, metric=metric, explain=True)
    assert body["metric"] == metric
    hits = body["results"]
    assert len(hits) == 4
    for h in hits:
        assert len(h["explain"]) == 3  # the documented default
        assert [e["share"] for e in h["explain"]] == sorted(
            (e["share"] for e in h["explain"]), reverse=True
        )
        assert set(h["explain"][0]) == {"group", "share", "block", "key"}
        assert all(e["block"] == "vgpd" for e in h["explain"])
    full = _search(client, clip_id=ids[0], k=4, metric=metric, explain=True, explain_top=200)
    for h in full["results"]:
        shares = {e["key"]: e["share"] for e in h["explain"]}
        assert len(shares) == ALL and len({e["group"] for e in h["explain"]}) == ALL
        assert sum(shares.values()) == pytest.approx(1.0, abs=1e-6)
        want = _shares(vgpd, scale, 0, ids.index(h["clip_id"]),
                       components if metric == "learned" else None)  # fmt: skip
        for key, share in want.items():
            assert shares[key] == pytest.approx(share, rel=1e-6, abs=1e-9)
        if metric == "euclidean":
            assert min(shares.values()) >= 0
    if metric == "learned":  # a learned metric's shares can be negative, and are kept
        assert any(e["share"] < 0 for h in full["results"] for e in h["explain"])
    # the first three of the full list are the default list
    top3 = [[e["key"] for e in h["explain"]] for h in hits]
    assert top3 == [[e["key"] for e in h["explain"][:3]] for h in full["results"]]


def test_explain_without_a_model_uses_the_fitted_scale(client, app, ready_clips):
    ids, vgpd, _ = ready_clips
    body = _search(client, clip_id=ids[1], metric="learned", explain=True, explain_top=ALL)
    assert body["metric"] == "euclidean" and body["model_version"] is None
    scale = app.state.index.current().feature_scale
    assert len(body["results"]) == 5
    for h in body["results"]:
        shares = {e["key"]: e["share"] for e in h["explain"]}
        assert sum(shares.values()) == pytest.approx(1.0, abs=1e-6)
        want = _shares(vgpd, scale, 1, ids.index(h["clip_id"]))
        assert max(want, key=want.get) == h["explain"][0]["key"]
        assert shares[h["explain"][0]["key"]] == pytest.approx(max(want.values()), rel=1e-6)


def test_a_hit_at_distance_zero_has_nothing_to_explain(client, app, ready_clips):
    ids, _, _ = ready_clips
    install_model(app, np.random.default_rng(3).standard_normal((3, 1683)), np.ones(1683))
    hits = _search(client, clip_id=ids[0], exclude_self=False, explain=True)["results"]
    assert hits[0]["clip_id"] == ids[0] and hits[0]["distance"] == 0.0
    assert hits[0]["explain"] == [] and all(len(h["explain"]) == 3 for h in hits[1:])


def test_explain_with_a_label_filter_and_k(client, app, ready_clips):
    ids, _, _ = ready_clips
    hits = _search(client, clip_id=ids[0], label="run", k=1, explain=True, explain_top=2)["results"]
    assert [h["clip_id"] for h in hits] in ([ids[3]], [ids[4]])
    assert len(hits[0]["explain"]) == 2


def test_search_by_upload_explains_with_the_uploaded_vector(client, app, ready_clips):
    from kinemetric.pipeline import extract_features

    ids, vgpd, _ = ready_clips
    rng = np.random.default_rng(9)
    components, scale = rng.standard_normal((3, 1683)), rng.random(1683)
    install_model(app, components, scale)
    query = generate("walk", seed=3).to_bvh().encode()
    files = {"file": ("query.bvh", query, "application/octet-stream")}
    r = client.post("/v1/search/upload", files=files, data={"k": "6"})
    assert r.status_code == 200 and all("explain" not in h for h in r.json()["results"])
    r = client.post(
        "/v1/search/upload", files=files, data={"k": "6", "explain": "true", "explain_top": "150"}
    )
    assert r.status_code == 200, r.text
    hits = r.json()["results"]
    assert len(hits) == 6
    q = extract_features(query, format="bvh").vgpd
    stacked = np.vstack([q, vgpd])
    for h in hits:
        shares = {e["key"]: e["share"] for e in h["explain"]}
        assert len(shares) == ALL
        assert sum(shares.values()) == pytest.approx(1.0, abs=1e-6)
        want = _shares(stacked, scale, 0, 1 + ids.index(h["clip_id"]), components)
        for key in list(want)[::7]:
            assert shares[key] == pytest.approx(want[key], rel=1e-6, abs=1e-9)
    r = client.post("/v1/search/upload", files=files, data={"metric": "euclidean", "explain": "1"})
    assert r.status_code == 200 and all(len(h["explain"]) == 3 for h in r.json()["results"])


def test_bad_explain_fields_are_422_naming_them(client, ready_clips):
    ids, _, _ = ready_clips
    for body, field in (
        ({"clip_id": ids[0], "explain": "maybe"}, "explain"),
        ({"clip_id": ids[0], "explain": True, "explain_top": 0}, "explain_top"),
        ({"clip_id": ids[0], "explain": True, "explain_top": 201}, "explain_top"),
    ):
        r = client.post("/v1/search", json=body)
        assert r.status_code == 422 and field in r.json()["detail"], body
    query = generate("walk", seed=3).to_bvh().encode()
    files = {"file": ("query.bvh", query, "application/octet-stream")}
    for data, field in (({"explain": "perhaps"}, "explain"), ({"explain_top": "x"}, "explain_top")):
        r = client.post("/v1/search/upload", files=files, data=data)
        assert r.status_code == 422 and field in r.json()["detail"], data


def test_explain_is_in_the_openapi_schema(client):
    spec = client.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]
    assert {"explain", "explain_top"} <= set(schemas["SearchIn"]["properties"])
    assert "ExplainShare" in schemas
    hit = schemas.get("SearchHit") or schemas["SearchHit-Output"]  # the answer's fields are listed
    assert {"clip_id", "distance", "label", "name", "explain"} <= set(hit["properties"])
    body = spec["paths"]["/v1/search/upload"]["post"]["requestBody"]["content"]
    props = body["multipart/form-data"]["schema"]["properties"]
    assert props["explain"]["type"] == "boolean" and props["explain_top"]["default"] == 3


def test_a_hit_whose_vector_is_gone_has_an_empty_explain(client, app, ready_clips):
    from sqlalchemy import delete

    from service.core.db.models import Clip, ClipVector

    ids, _, _ = ready_clips
    first = _search(client, clip_id=ids[0], explain=True)["results"]  # the snapshot is built
    gone = first[1]["clip_id"]
    with app.state.session_factory() as session, session.begin():
        clip = session.query(Clip).filter_by(public_id=gone).one()
        session.execute(delete(ClipVector).where(ClipVector.clip_id == clip.id))
    hits = _search(client, clip_id=ids[0], explain=True)["results"]  # same catalog version
    assert [h["clip_id"] for h in hits] == [h["clip_id"] for h in first]
    assert {h["clip_id"]: h["explain"] == [] for h in hits} == {
        h["clip_id"]: h["clip_id"] == gone for h in first
    }


def test_snapshot_raw_vectors_without_a_reader_falls_back_to_the_loader():
    from service.core.index import ExactIndex, IndexSnapshot

    store = {"c_a": np.arange(3.0), "c_b": np.ones(3)}

    def load(public_ids):
        return np.stack([store[p] for p in public_ids])  # KeyError for a missing one

    snap = IndexSnapshot(
        catalog_version=1,
        descriptor="vgpd@1",
        model=None,
        feature_scale=np.ones(3),
        learned=None,
        euclidean=ExactIndex().build(["c_a", "c_b"], np.eye(2, 3), [None, None]),
        names={"c_a": "a", "c_b": "b"},
        labels={"c_a": None, "c_b": None},
        load_vectors=load,
    )
    got = snap.raw_vectors(["c_b", "c_a", "c_b"])
    assert list(got) == ["c_b", "c_a"] and np.array_equal(got["c_a"], store["c_a"])
    assert list(snap.raw_vectors(["c_a", "c_gone"])) == ["c_a"]
    assert snap.raw_vectors([]) == {}


def test_explain_covers_examples_pages_filters_and_batches(client, app, ready_clips):
    ids, vgpd, _ = ready_clips
    rng = np.random.default_rng(9)
    components, scale = rng.standard_normal((4, 1683)), rng.random(1683)
    install_model(app, components, scale)
    pos, neg, w = [ids[0], ids[2]], [ids[5]], 0.5
    body = _search(
        client, positive=pos, negative=neg, negative_weight=w, k=3, explain=True, explain_top=ALL
    )
    raw_query = (1 + w) * vgpd[[0, 2]].mean(axis=0) - w * vgpd[5]
    for h in body["results"]:
        delta = (raw_query - vgpd[ids.index(h["clip_id"])]) * scale
        m_delta = components.T @ (components @ delta)
        d2 = delta @ m_delta
        want = {
            g.key: float(delta[GROUPS.members(i)] @ m_delta[GROUPS.members(i)] / d2)
            for i, g in enumerate(GROUPS.groups)
        }
        got = {e["key"]: e["share"] for e in h["explain"]}
        assert got.keys() == want.keys()
        np.testing.assert_allclose([got[k] for k in want], list(want.values()), atol=1e-6)
    first = _search(client, clip_id=ids[0], k=2, explain=True)
    second = _search(client, clip_id=ids[0], k=2, explain=True, cursor=first["next_cursor"])
    three = _search(client, clip_id=ids[0], k=4, explain=True)
    assert first["results"] + second["results"] == three["results"]
    batch = client.post(
        "/v1/search/batch",
        json={"queries": [{"clip_id": ids[0], "k": 4, "explain": True}, {"clip_id": ids[1]}]},
    ).json()["answers"]
    assert batch[0]["results"] == three["results"]
    assert all("explain" not in h for h in batch[1]["results"])
