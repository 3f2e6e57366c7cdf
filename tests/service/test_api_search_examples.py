"""/v1/search by examples (positive, negative) and by clip_name; /v1/labels."""

from __future__ import annotations

import numpy as np
import pytest

from kinemetric.rocchio import DEFAULT_NEGATIVE_WEIGHT
from service.api.schemas import MAX_EXAMPLES
from service.api.services.search import MAX_NAME_CANDIDATES
from tests.service.helpers import bvh_bytes, install_model, upload


def _ranked(emb, query, ids, skip=()):
    d = np.sqrt(((emb - query) ** 2).sum(axis=1))
    order = sorted((i for i in range(len(ids)) if ids[i] not in skip), key=lambda i: (d[i], ids[i]))
    return [ids[i] for i in order], d[order]


@pytest.fixture
def model(app, ready_clips):
    ids, vgpd, _ = ready_clips
    rng = np.random.default_rng(11)
    components, scale = rng.standard_normal((4, 1683)), rng.random(1683)
    install_model(app, components, scale)
    emb = ((vgpd * scale) @ components.T).astype(np.float32).astype(np.float64)
    return emb, scale


def test_one_positive_answers_exactly_as_the_clip_query(client, model, ready_clips):
    ids = ready_clips[0]
    for metric in ("learned", "euclidean"):
        for exclude in (True, False):
            base = {"k": 6, "metric": metric, "exclude_self": exclude}
            by_clip = client.post("/v1/search", json={"clip_id": ids[1], **base}).json()
            by_example = client.post("/v1/search", json={"positive": [ids[1]], **base}).json()
            assert by_example["results"] == by_clip["results"]
            assert by_example["query"] == {"positive": [ids[1]]}
            assert by_example["metric"] == by_clip["metric"] == metric


def test_positives_are_combined_in_the_metric_space_and_left_out(client, model, ready_clips):
    ids = ready_clips[0]
    emb, _ = model
    pos = [ids[0], ids[3], ids[5]]
    body = client.post("/v1/search", json={"positive": pos, "k": 10}).json()
    want, dist = _ranked(emb, emb[[0, 3, 5]].mean(axis=0), ids, skip=pos)
    assert [h["clip_id"] for h in body["results"]] == want
    np.testing.assert_allclose([h["distance"] for h in body["results"]], dist, rtol=1e-4)
    kept = client.post("/v1/search", json={"positive": pos, "exclude_self": False}).json()
    assert {h["clip_id"] for h in kept["results"]} == set(ids)


def test_euclidean_examples_use_the_scaled_vectors(client, model, ready_clips):
    ids, vgpd, _ = ready_clips
    _, scale = model
    x = (vgpd * scale).astype(np.float32).astype(np.float64)
    body = client.post("/v1/search", json={"positive": ids[:2], "metric": "euclidean"}).json()
    assert body["metric"] == "euclidean"
    assert [h["clip_id"] for h in body["results"]] == _ranked(x, x[:2].mean(0), ids, ids[:2])[0]


def test_negatives_push_the_query_away_with_their_weight(client, model, ready_clips):
    ids = ready_clips[0]
    emb, _ = model
    for weight in (None, 0.0, 0.7, 10.0):
        body = {"positive": [ids[0], ids[1]], "negative": [ids[4]], "k": 10}
        if weight is not None:
            body["negative_weight"] = weight
        answer = client.post("/v1/search", json=body).json()
        w = DEFAULT_NEGATIVE_WEIGHT if weight is None else weight
        q = (1 + w) * emb[[0, 1]].mean(axis=0) - w * emb[4]
        want, _ = _ranked(emb, q, ids, skip=[ids[0], ids[1], ids[4]])
        assert [h["clip_id"] for h in answer["results"]] == want, weight
        assert answer["query"] == {"positive": [ids[0], ids[1]], "negative": [ids[4]]}
    far = client.post(
        "/v1/search", json={"positive": [ids[0]], "negative": [ids[4]], "negative_weight": 10}
    ).json()["results"]
    near = client.post("/v1/search", json={"positive": [ids[0]], "k": 10}).json()["results"]
    rank = {h["clip_id"]: i for i, h in enumerate(near)}
    d_neg = np.linalg.norm(emb - emb[4], axis=1)  # the far answer ends with clips near ids[4]
    assert d_neg[ids.index(far[-1]["clip_id"])] <= d_neg[ids.index(far[0]["clip_id"])]
    assert ids[4] in rank  # without the negative it was a result
    empty = client.post("/v1/search", json={"positive": [ids[0]], "negative": []}).json()
    assert empty["results"] == near and empty["query"] == {"positive": [ids[0]]}


def test_examples_work_without_a_model(client, ready_clips):
    ids = ready_clips[0]
    body = client.post("/v1/search", json={"positive": ids[:3], "label": "run"}).json()
    assert body["metric"] == "euclidean" and body["model_version"] is None
    assert {h["clip_id"] for h in body["results"]} == {ids[3], ids[4]}


def test_bad_example_lists_are_422_naming_the_problem(client, ready_clips):
    ids = ready_clips[0]
    too_many = [f"c_{i:016d}" for i in range(MAX_EXAMPLES + 1)]
    cases = [
        ({"positive": []}, "positive must hold at least one clip id"),
        ({"positive": [ids[0], ids[0]]}, "positive[1]"),
        ({"positive": [ids[0]], "negative": [ids[1], ids[1]]}, "listed twice in negative"),
        ({"positive": too_many}, f"at most {MAX_EXAMPLES} clip ids, got {MAX_EXAMPLES + 1}"),
        ({"positive": [ids[0]], "negative": too_many}, "negative may hold at most"),
        ({"positive": [ids[0], "c_\x00x"]}, "positive[1] must not contain control characters"),
        ({"positive": [""]}, "positive[0] must not be empty"),
        ({"positive": [ids[0]], "negative": [ids[0]]}, "both positive and negative"),
        ({"clip_id": ids[0], "positive": [ids[1]]}, "exactly one of clip_id, clip_name and pos"),
        ({"clip_id": ids[0], "clip_name": "c0"}, "got clip_id and clip_name"),
        ({"k": 3}, "got none"),
        ({"clip_id": ids[0], "negative": [ids[1]]}, "negative goes with positive"),
        ({"positive": [ids[0]], "negative_weight": -0.5}, "negative_weight"),
        ({"positive": [ids[0]], "negative_weight": 11}, "negative_weight"),
        ({"positive": ids[0]}, "positive"),
        ({"positive": [3]}, "positive.0"),
        ({"clip_name": "  "}, "clip_name must not be empty"),
        ({"clip_name": "a\x00"}, "clip_name must not contain control characters"),
        ({"clip_name": "n" * 256}, "clip_name may hold at most 255"),
    ]
    for body, message in cases:
        r = client.post("/v1/search", json=body)
        assert r.status_code == 422, body
        assert message in r.json()["detail"], (body, r.json())
    r = client.post(
        "/v1/search",
        content=b'{"positive": ["%s"], "negative_weight": NaN}' % ids[0].encode(),
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 422


def test_unknown_and_not_ready_examples_are_named(client, ready_clips):
    ids = ready_clips[0]
    r = client.post("/v1/search", json={"positive": [ids[0], "c_nope0000000000"]})
    assert r.status_code == 404
    assert r.json()["detail"] == "positive[1]: no clip 'c_nope0000000000'"
    r = client.post("/v1/search", json={"positive": [ids[0]], "negative": ["not-an-id"]})
    assert r.status_code == 404 and r.json()["detail"].startswith("negative[0]: no clip")
    queued = upload(client, bvh_bytes(900)).json()["id"]
    r = client.post("/v1/search", json={"positive": [ids[0]], "negative": [ids[1], queued]})
    assert r.status_code == 409
    assert r.json()["detail"].startswith(f"negative[1]: clip '{queued}' is queued, not ready")
    client.delete(f"/v1/clips/{ids[2]}")
    r = client.post("/v1/search", json={"positive": [ids[2]]})
    assert r.status_code == 404 and ids[2] in r.json()["detail"]


def test_clip_name_searches_by_the_one_live_clip_so_named(client, model, ready_clips):
    ids = ready_clips[0]
    by_id = client.post("/v1/search", json={"clip_id": ids[2], "k": 3}).json()
    by_name = client.post("/v1/search", json={"clip_name": " c2 ", "k": 3}).json()
    assert by_name["results"] == by_id["results"]
    assert by_name["query"] == {"clip_id": ids[2], "clip_name": "c2"}
    r = client.post("/v1/search", json={"clip_name": "C2"})
    assert r.status_code == 404 and r.json()["detail"] == "no live clip is named 'C2'"
    queued = upload(client, bvh_bytes(901), name="waiting").json()["id"]
    r = client.post("/v1/search", json={"clip_name": "waiting"})
    assert r.status_code == 409 and queued in r.json()["detail"]


def test_an_ambiguous_clip_name_is_422_listing_the_candidates(client, app, ready_clips):
    ids = ready_clips[0]
    client.patch(f"/v1/clips/{ids[4]}", json={"name": "c3"})
    r = client.post("/v1/search", json={"clip_name": "c3"})
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert "names 2 live clips" in detail and ids[3] in detail and ids[4] in detail
    assert "label 'run'" in detail
    client.delete(f"/v1/clips/{ids[4]}")  # deleted clips do not count
    ok = client.post("/v1/search", json={"clip_name": "c3"})
    assert ok.status_code == 200 and ok.json()["query"]["clip_id"] == ids[3]
    many = [upload(client, bvh_bytes(950 + i), name="same").json()["id"] for i in range(12)]
    detail = client.post("/v1/search", json={"clip_name": "same"}).json()["detail"]
    assert "names 12 live clips" in detail and "and 2 more" in detail
    assert sum(cid in detail for cid in many) == MAX_NAME_CANDIDATES


def test_labels_count_live_clips_and_ready_ones_sorted(client, app, ready_clips):
    ids = ready_clips[0]
    assert client.get("/v1/labels").json() == {
        "items": [
            {"label": "run", "n_clips": 2, "n_ready": 2},
            {"label": "walk", "n_clips": 3, "n_ready": 3},
        ]
    }
    upload(client, bvh_bytes(700), label="walk")  # queued: counted, not ready
    upload(client, bvh_bytes(701), label="Zebra")
    upload(client, bvh_bytes(702), label="äpfel")
    upload(client, bvh_bytes(703))  # unlabeled: no entry
    client.delete(f"/v1/clips/{ids[3]}")  # deleted: gone
    client.patch(f"/v1/clips/{ids[5]}", json={"label": "run"})
    items = client.get("/v1/labels").json()["items"]
    assert items == [
        {"label": "Zebra", "n_clips": 1, "n_ready": 0},
        {"label": "run", "n_clips": 2, "n_ready": 2},
        {"label": "walk", "n_clips": 4, "n_ready": 3},
        {"label": "äpfel", "n_clips": 1, "n_ready": 0},
    ]


def test_labels_of_an_empty_library(client):
    assert client.get("/v1/labels").json() == {"items": []}


def test_examples_and_names_take_filters_pages_and_batches(client, model, ready_clips):
    ids = ready_clips[0]
    emb, _ = model
    pos = [ids[0], ids[3]]
    full = client.post("/v1/search", json={"positive": pos, "k": 8}).json()["results"]
    want, _ = _ranked(emb, emb[[0, 3]].mean(axis=0), ids, skip=pos)
    assert [h["clip_id"] for h in full] == want[:8]
    first = client.post("/v1/search", json={"positive": pos, "k": 3}).json()
    second = client.post(
        "/v1/search", json={"positive": pos, "k": 3, "cursor": first["next_cursor"]}
    ).json()
    assert [h["clip_id"] for h in first["results"] + second["results"]] == want[:6]
    other = client.post(
        "/v1/search", json={"positive": [ids[0]], "k": 3, "cursor": first["next_cursor"]}
    )
    assert other.status_code == 422 and "another query" in other.json()["detail"]
    unlabeled = client.post(
        "/v1/search", json={"positive": pos, "k": 8, "filter": {"unlabeled": True}}
    ).json()["results"]
    assert all(h["label"] is None for h in unlabeled)
    assert [h["clip_id"] for h in unlabeled] == [h["clip_id"] for h in full if h["label"] is None][
        : len(unlabeled)
    ]
    name = client.get(f"/v1/clips/{ids[2]}").json()["name"]
    batch = client.post(
        "/v1/search/batch",
        json={"queries": [{"positive": pos, "k": 8}, {"clip_name": name, "k": 4}]},
    )
    assert batch.status_code == 200, batch.text
    answers = batch.json()["answers"]
    assert answers[0]["results"] == full
    single = client.post("/v1/search", json={"clip_name": name, "k": 4}).json()
    assert answers[1]["results"] == single["results"]
    assert answers[1]["query"] == {"clip_id": ids[2], "clip_name": name}
    bad = client.post(
        "/v1/search/batch",
        json={"queries": [{"clip_id": ids[1]}, {"positive": [ids[0], "c_missing"]}]},
    )
    assert bad.status_code == 404
    assert bad.json()["detail"].startswith("queries[1].positive[1]: no clip")
