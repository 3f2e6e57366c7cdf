"""/v1/search and /v1/search/upload: ranking, metrics, filters, fallbacks and errors."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from kinemetric.synth import generate
from service.db.base import utcnow
from service.db.repositories import CatalogRepository, ModelRepository
from tests.service.helpers import TINY_BVH, bvh_bytes, install_model, upload


def _distances(vectors, q):
    return np.sqrt(((vectors - vectors[q]) ** 2).sum(axis=1))


def test_learned_search_ranks_by_the_model_embedding(client, app, ready_clips):
    ids, vgpd, labels = ready_clips
    rng = np.random.default_rng(0)
    components, scale = rng.standard_normal((4, 1683)), rng.random(1683)
    version = install_model(app, components, scale)
    r = client.post("/v1/search", json={"clip_id": ids[0], "k": 10})
    assert r.status_code == 200
    body = r.json()
    assert body["model_version"] == version and body["metric"] == "learned"
    assert body["query"] == {"clip_id": ids[0]}
    emb = (vgpd * scale) @ components.T
    d = _distances(emb, 0)
    want = sorted(range(1, 6), key=lambda i: (d[i], ids[i]))
    assert [h["clip_id"] for h in body["results"]] == [ids[i] for i in want]
    np.testing.assert_allclose([h["distance"] for h in body["results"]], d[want], rtol=1e-4)
    assert [h["label"] for h in body["results"]] == [labels[i] for i in want]
    assert all(h["name"] == f"c{ids.index(h['clip_id'])}" for h in body["results"])


def test_euclidean_search_uses_the_models_scale(client, app, ready_clips, monkeypatch):
    import service.index

    monkeypatch.setattr(service.index, "_FETCH_CHUNK", 4)  # features read in several chunks
    ids, vgpd, _ = ready_clips
    rng = np.random.default_rng(1)
    scale = rng.random(1683)
    version = install_model(app, rng.standard_normal((3, 1683)), scale)
    body = client.post("/v1/search", json={"clip_id": ids[2], "metric": "euclidean"}).json()
    assert body["metric"] == "euclidean" and body["model_version"] == version
    d = _distances(vgpd * scale, 2)
    want = sorted((i for i in range(6) if i != 2), key=lambda i: (d[i], ids[i]))
    assert [h["clip_id"] for h in body["results"]] == [ids[i] for i in want]


def test_without_a_model_learned_answers_euclidean_with_null_version(client, ready_clips):
    ids, _, _ = ready_clips
    body = client.post("/v1/search", json={"clip_id": ids[0], "metric": "learned"}).json()
    assert body["metric"] == "euclidean" and body["model_version"] is None
    assert len(body["results"]) == 5
    assert all(np.diff([h["distance"] for h in body["results"]]) >= 0)


def test_k_label_and_exclude_self(client, app, ready_clips):
    ids, _, labels = ready_clips
    install_model(app, np.random.default_rng(2).standard_normal((3, 1683)), np.ones(1683))
    body = client.post("/v1/search", json={"clip_id": ids[0], "k": 2}).json()
    assert len(body["results"]) == 2
    body = client.post("/v1/search", json={"clip_id": ids[0], "label": "run", "k": 10}).json()
    assert {h["clip_id"] for h in body["results"]} == {ids[3], ids[4]}
    body = client.post("/v1/search", json={"clip_id": ids[0], "exclude_self": False}).json()
    assert body["results"][0]["clip_id"] == ids[0] and body["results"][0]["distance"] == 0.0
    assert len(body["results"]) == 6
    body = client.post("/v1/search", json={"clip_id": ids[0], "label": "nothing"}).json()
    assert body["results"] == []


def test_unknown_clip_is_404_and_not_ready_is_409(client, ready_clips):
    assert client.post("/v1/search", json={"clip_id": "c_nope"}).status_code == 404
    queued = upload(client, bvh_bytes(500)).json()
    r = client.post("/v1/search", json={"clip_id": queued["id"]})
    assert r.status_code == 409 and "queued" in r.json()["detail"]


def test_bad_bodies_are_422(client, ready_clips):
    ids = ready_clips[0]
    for body in (
        {"clip_id": ids[0], "k": 0},
        {"clip_id": ids[0], "k": 1001},
        {"clip_id": ids[0], "metric": "cosine"},
        {"clip_id": ids[0], "extra": 1},
        {"k": 3},
        {"clip_id": ids[0], "k": "many"},
    ):
        r = client.post("/v1/search", json=body)
        assert r.status_code == 422, body
        assert isinstance(r.json()["detail"], str)
    r = client.post(
        "/v1/search", content=b"{not json", headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 422


def test_delete_and_relabel_show_in_search_at_once(client, app, ready_clips):
    ids, _, _ = ready_clips
    install_model(app, np.random.default_rng(3).standard_normal((3, 1683)), np.ones(1683))
    assert ids[1] in [
        h["clip_id"] for h in client.post("/v1/search", json={"clip_id": ids[0]}).json()["results"]
    ]
    assert client.delete(f"/v1/clips/{ids[1]}").status_code == 204
    hits = client.post("/v1/search", json={"clip_id": ids[0]}).json()["results"]
    assert ids[1] not in [h["clip_id"] for h in hits]
    client.patch(f"/v1/clips/{ids[5]}", json={"label": "run", "name": "renamed"})
    hits = client.post("/v1/search", json={"clip_id": ids[0], "label": "run"}).json()["results"]
    assert {h["clip_id"] for h in hits} == {ids[3], ids[4], ids[5]}
    assert [h["name"] for h in hits if h["clip_id"] == ids[5]] == ["renamed"]
    assert client.post("/v1/search", json={"clip_id": ids[1]}).status_code == 404


def test_a_second_replica_on_the_same_database_agrees(client, app, settings, ready_clips):
    from fastapi.testclient import TestClient

    from service.app import create_app

    ids, _, _ = ready_clips
    other = create_app(settings)
    with TestClient(other) as second:
        first_answer = second.post("/v1/search", json={"clip_id": ids[0]}).json()
        install_model(app, np.random.default_rng(4).standard_normal((3, 1683)), np.ones(1683))
        client.delete(f"/v1/clips/{ids[2]}")
        a = client.post("/v1/search", json={"clip_id": ids[0]}).json()
        b = second.post("/v1/search", json={"clip_id": ids[0]}).json()
    assert first_answer["metric"] == "euclidean"
    assert a == b and a["metric"] == "learned" and a["model_version"] == 1
    assert ids[2] not in [h["clip_id"] for h in b["results"]]


def test_every_answer_is_computed_under_the_version_it_names(client, app, ready_clips):
    ids, vgpd, _ = ready_clips
    rng = np.random.default_rng(5)
    models = {}
    for first in (True, False):
        c, s = rng.standard_normal((3, 1683)), rng.random(1683)
        models[install_model(app, c, s, activate=first)] = (c, s)
    expected = {}
    for version, (c, s) in models.items():
        d = _distances((vgpd * s) @ c.T, 0)
        order = sorted(range(1, 6), key=lambda i: (d[i], ids[i]))
        expected[version] = [ids[i] for i in order]
    stop = threading.Event()

    def flip():
        v = 2
        while not stop.is_set():
            with app.state.session_factory() as session, session.begin():
                repo = ModelRepository(session)
                if repo.activate(repo.get(v), now=utcnow()):
                    CatalogRepository(session).bump(now=utcnow())
            v = 3 - v

    thread = threading.Thread(target=flip)
    thread.start()
    try:
        seen = set()
        for _ in range(25):
            body = client.post("/v1/search", json={"clip_id": ids[0]}).json()
            seen.add(body["model_version"])
            assert [h["clip_id"] for h in body["results"]] == expected[body["model_version"]]
    finally:
        stop.set()
        thread.join()
    assert seen <= {1, 2}


def test_search_upload_embeds_the_query_without_storing_it(client, app, ready_clips):
    ids, vgpd, _ = ready_clips
    before = client.get("/v1/clips").json()["items"]
    query = generate("walk", seed=3).to_bvh().encode()
    r = client.post(
        "/v1/search/upload",
        files={"file": ("query.bvh", query, "application/octet-stream")},
        data={"k": "3", "metric": "euclidean"},
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["query"] == {"name": "query"} and body["metric"] == "euclidean"
    assert len(body["results"]) == 3
    assert client.get("/v1/clips").json()["items"] == before
    # The same query under the learned metric embeds with the active model.
    rng = np.random.default_rng(9)
    components, scale = rng.standard_normal((3, 1683)), rng.random(1683)
    version = install_model(app, components, scale)
    r = client.post(
        "/v1/search/upload",
        files={"file": ("query.bvh", query, "application/octet-stream")},
        data={"k": "6"},
    )
    body = r.json()
    assert body["metric"] == "learned" and body["model_version"] == version
    from kinemetric.pipeline import extract_features

    q = (extract_features(query, format="bvh").vgpd * scale) @ components.T
    emb = (vgpd * scale) @ components.T
    d = np.sqrt(((emb - q) ** 2).sum(axis=1))
    want = sorted(range(6), key=lambda i: (d[i], ids[i]))
    assert [h["clip_id"] for h in body["results"]] == [ids[i] for i in want]
    np.testing.assert_allclose([h["distance"] for h in body["results"]], d[want], rtol=1e-4)


def test_search_upload_computes_no_sketch_and_answers_the_same(client, ready_clips, monkeypatch):
    import kinemetric.features.stats as stats
    from kinemetric.pipeline import extract_features

    query = generate("walk", seed=3).to_bvh().encode()

    def search():
        files = {"file": ("query.bvh", query, "application/octet-stream")}
        r = client.post("/v1/search/upload", files=files, data={"k": "6"})
        assert r.status_code == 200, r.text
        return r.json()

    before = search()

    def no_sketch(*args, **kwargs):
        raise AssertionError("search by upload computed the frame sketch")

    monkeypatch.setattr(stats, "compute_sketch", no_sketch)  # what frame_statistics calls
    with pytest.raises(AssertionError, match="frame sketch"):  # the patch bites: ingestion's call
        extract_features(query, format="bvh")
    assert search() == before


def test_search_upload_errors(client, ready_clips):
    def post(data: bytes, **fields):
        files = {"file": ("q.bvh", data, "application/octet-stream")}
        return client.post("/v1/search/upload", files=files, data=fields)

    good = generate("run", seed=1).to_bvh()
    lines = good.splitlines()
    motion_at = lines.index("MOTION")
    lines[motion_at + 5] = lines[motion_at + 5].replace(" ", " zero ", 1)  # a bad number
    r = post("\n".join(lines).encode())
    assert r.status_code == 422
    assert f":{motion_at + 6}:" in r.json()["detail"]  # the parser's message names the line
    r = post(TINY_BVH)  # parses, but two joints cannot be mapped onto the canonical skeleton
    assert r.status_code == 422 and "canonical" in r.json()["detail"]
    assert post(b"no motion here at all\n" * 5).status_code == 415
    assert post(bvh_bytes(1), k="0").status_code == 422
    assert post(bvh_bytes(1), k="ten").status_code == 422
    assert post(bvh_bytes(1), metric="cosine").status_code == 422
    assert client.post("/v1/search/upload", data={"k": "3"}).status_code == 422
