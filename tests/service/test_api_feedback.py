"""``/v1/feedback``: judgements stored as normalised pairs, listed, deleted; bad input is a 4xx.

Every test runs on SQLite and on Postgres (``database_url``; CI=true makes Postgres mandatory).
"""

from __future__ import annotations

import copy
import hashlib

import numpy as np
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.api.schemas import MAX_FEEDBACK_ITEMS
from service.core.db.engine import make_engine
from tests.service.helpers import ADMIN_TOKEN, N_FEATURES, install_model


def _post(client, query, items, **extra):
    body = {"query_clip_id": query, "items": items, **extra}
    return client.post("/v1/feedback", json=body)


def _rows(url):
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return conn.execute(
                sa.text(
                    "SELECT clip_lo_id, clip_hi_id, query_clip_id, relevant, principal "
                    "FROM feedback_pair ORDER BY id"
                )
            ).all()
    finally:
        engine.dispose()


def test_feedback_is_stored_as_normalised_pairs_and_listed(client, ready_clips, settings):
    ids, _, _ = ready_clips
    r = _post(
        client,
        ids[2],
        [{"clip_id": ids[0], "relevant": True}, {"clip_id": ids[3], "relevant": False}],
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["created"], body["replaced"], body["unchanged"]) == (2, 0, 0)
    first, second = body["items"]
    assert first["query_clip_id"] == ids[2] and first["clip_id"] == ids[0]
    assert (first["kind"], second["kind"]) == ("must_link", "cannot_link")
    assert first["principal"] == "anonymous" and first["model_version"] is None
    assert first["id"].startswith("f_") and first["outcome"] == "created"
    rows = _rows(settings.database_url)
    assert len(rows) == 2
    assert all(lo < hi for lo, hi, *_ in rows)  # the unordered pair is stored smaller id first
    assert rows[0][2] == rows[1][2]  # both judged from the same query clip
    assert [bool(r[3]) for r in rows] == [True, False] and {r[4] for r in rows} == {"anonymous"}

    listed = client.get("/v1/feedback").json()
    assert [i["id"] for i in listed["items"]] == [first["id"], second["id"]]
    assert listed["next_cursor"] is None
    only = client.get("/v1/feedback", params={"clip_id": ids[3]}).json()["items"]
    assert [i["clip_id"] for i in only] == [ids[3]]
    page = client.get("/v1/feedback", params={"limit": 1}).json()
    assert len(page["items"]) == 1 and page["next_cursor"]
    rest = client.get("/v1/feedback", params={"limit": 1, "cursor": page["next_cursor"]}).json()
    assert [i["id"] for i in rest["items"]] == [second["id"]] and rest["next_cursor"] is None


def test_a_repeat_is_idempotent_and_the_opposite_judgement_replaces_the_older(
    client, ready_clips, settings
):
    ids, _, _ = ready_clips
    first = _post(client, ids[0], [{"clip_id": ids[1], "relevant": True}]).json()["items"][0]
    again = _post(client, ids[0], [{"clip_id": ids[1], "relevant": True}]).json()
    assert again["unchanged"] == 1 and again["items"][0]["id"] == first["id"]
    # the same pair judged from the other side, the other way: the newest wins
    flipped = _post(client, ids[1], [{"clip_id": ids[0], "relevant": False}]).json()
    assert flipped["replaced"] == 1
    item = flipped["items"][0]
    assert item["id"] == first["id"] and item["kind"] == "cannot_link"
    assert item["query_clip_id"] == ids[1]
    assert len(_rows(settings.database_url)) == 1
    # a repeat inside one call counts once
    twice = _post(
        client,
        ids[0],
        [{"clip_id": ids[4], "relevant": True}, {"clip_id": ids[4], "relevant": True}],
    ).json()
    assert [i["outcome"] for i in twice["items"]] == ["created", "unchanged"]
    assert len(_rows(settings.database_url)) == 2


def test_delete_removes_a_pair_and_an_unknown_id_is_404(client, ready_clips):
    ids, _, _ = ready_clips
    pair = _post(client, ids[0], [{"clip_id": ids[1], "relevant": True}]).json()["items"][0]
    assert client.delete(f"/v1/feedback/{pair['id']}").status_code == 204
    assert client.get("/v1/feedback").json()["items"] == []
    r = client.delete(f"/v1/feedback/{pair['id']}")
    assert r.status_code == 404 and pair["id"] in r.json()["detail"]
    assert client.delete("/v1/feedback/not-an-id").status_code == 404


def test_deleting_a_clip_removes_its_pairs(client, ready_clips):
    ids, _, _ = ready_clips
    _post(
        client,
        ids[0],
        [{"clip_id": ids[1], "relevant": True}, {"clip_id": ids[3], "relevant": False}],
    )
    assert client.delete(f"/v1/clips/{ids[1]}").status_code == 204
    left = client.get("/v1/feedback").json()["items"]
    assert [i["clip_id"] for i in left] == [ids[3]]
    r = _post(client, ids[0], [{"clip_id": ids[1], "relevant": True}])
    assert r.status_code == 404 and ids[1] in r.json()["detail"]
    assert "deleted" in r.json()["detail"]


def test_model_version_and_principal_are_recorded(client, app, ready_clips, settings):
    ids, _, _ = ready_clips
    rng = np.random.default_rng(0)
    version = install_model(app, rng.normal(size=(4, N_FEATURES)), np.ones(N_FEATURES))
    r = client.post(
        "/v1/feedback",
        json={
            "query_clip_id": ids[0],
            "model_version": version,
            "items": [{"clip_id": ids[1], "relevant": True}],
        },
        headers={"Authorization": f"Bearer {ADMIN_TOKEN}"},
    )
    assert r.status_code == 200, r.text
    item = r.json()["items"][0]
    assert item["model_version"] == version and item["principal"] == "admin"
    r = _post(client, ids[0], [{"clip_id": ids[2], "relevant": True}], model_version=999)
    assert r.status_code == 422 and "model_version 999" in r.json()["detail"]


def test_an_api_key_principal_names_the_key_by_a_hash_prefix(settings, ready_clips):
    key = "k" * 40
    keyed = settings.model_copy(update={"api_keys": (key,)})
    ids, _, _ = ready_clips
    with TestClient(create_app(keyed)) as c:
        r = c.post(
            "/v1/feedback",
            json={"query_clip_id": ids[0], "items": [{"clip_id": ids[1], "relevant": False}]},
            headers={"X-API-Key": key},
        )
        assert r.status_code == 200, r.text
        principal = r.json()["items"][0]["principal"]
        assert principal == "key:" + hashlib.sha256(key.encode()).hexdigest()[:12]
        assert key not in r.text
        anonymous = c.post(
            "/v1/feedback",
            json={"query_clip_id": ids[0], "items": [{"clip_id": ids[1], "relevant": False}]},
        )
        assert anonymous.status_code == 401


@pytest.mark.parametrize(
    ("body", "status", "needle"),
    [
        ({"query_clip_id": "c_0000000000000000", "items": "ITEMS"}, 404, "c_0000000000000000"),
        (
            {"query_clip_id": "Q", "items": [{"clip_id": "c_zzzzzzzzzzzzzzzz", "relevant": True}]},
            404,
            "c_zzzzzzzzzzzzzzzz",
        ),
        (
            {"query_clip_id": "Q", "items": [{"clip_id": "Q", "relevant": True}]},
            422,
            "paired with itself",
        ),
        ({"query_clip_id": "Q", "items": []}, 422, "items"),
        ({"query_clip_id": "Q", "items": "MANY"}, 422, "items"),
        ({"query_clip_id": "Q", "items": [{"clip_id": "A", "relevant": "yes"}]}, 422, "relevant"),
        ({"query_clip_id": "Q", "items": [{"clip_id": "A"}]}, 422, "relevant"),
        ({"query_clip_id": "Q\x00", "items": "ITEMS"}, 422, "control characters"),
        (
            {"query_clip_id": "Q", "items": [{"clip_id": "A\x00b", "relevant": True}]},
            422,
            "control characters",
        ),
        ({"query_clip_id": "c_" + "x" * 5000, "items": "ITEMS"}, 422, "at most 64"),
        ({"query_clip_id": "Q", "items": "ITEMS", "extra": 1}, 422, "extra"),
        ({"query_clip_id": "Q", "items": "ITEMS", "model_version": 0}, 422, "model_version"),
        ({"query_clip_id": "Q", "items": "BOTH"}, 422, "both relevant and not relevant"),
    ],
)
def test_bad_feedback_is_a_clear_4xx_and_stores_nothing(
    client, ready_clips, settings, body, status, needle
):
    ids, _, _ = ready_clips
    good = [{"clip_id": ids[1], "relevant": True}]
    fill = {
        "ITEMS": good,
        "MANY": [{"clip_id": ids[1], "relevant": True}] * (MAX_FEEDBACK_ITEMS + 1),
        "BOTH": [{"clip_id": ids[1], "relevant": True}, {"clip_id": ids[1], "relevant": False}],
    }
    body = copy.deepcopy(body)  # the parameters are shared by the two backends' runs
    if isinstance(body["items"], str):
        body["items"] = fill[body["items"]]
    body["query_clip_id"] = body["query_clip_id"].replace("Q", ids[0], 1)
    for item in body["items"]:
        if isinstance(item, dict) and item.get("clip_id") in ("Q", "A"):
            item["clip_id"] = ids[0] if item["clip_id"] == "Q" else ids[1]
    r = client.post("/v1/feedback", json=body)
    assert r.status_code == status, r.text
    assert needle in r.json()["detail"]
    assert _rows(settings.database_url) == []


def test_a_partly_unknown_call_stores_none_of_its_items(client, ready_clips, settings):
    ids, _, _ = ready_clips
    r = _post(
        client,
        ids[0],
        [
            {"clip_id": ids[1], "relevant": True},
            {"clip_id": "c_1111111111111111", "relevant": True},
        ],
    )
    assert r.status_code == 404 and "c_1111111111111111" in r.json()["detail"]
    assert _rows(settings.database_url) == []


def test_listing_filters_are_checked(client, ready_clips):
    assert client.get("/v1/feedback", params={"clip_id": "c_2222222222222222"}).status_code == 404
    assert client.get("/v1/feedback", params={"cursor": "bogus"}).status_code == 422
    assert client.get("/v1/feedback", params={"clip_id": "a\x00"}).status_code == 422
    assert client.get("/v1/feedback", params={"limit": 0}).status_code == 422


@pytest.mark.parametrize(("collisions", "status"), [(1, 200), (2, 409)])
def test_a_concurrent_insert_of_the_same_pair_is_retried_once(
    client, ready_clips, settings, monkeypatch, collisions, status
):
    from sqlalchemy.exc import IntegrityError

    from service.core.db.feedback import FeedbackRepository

    ids, _, _ = ready_clips
    real = FeedbackRepository.record
    calls = {"n": 0}

    def racing(self, **kwargs):
        calls["n"] += 1
        if calls["n"] <= collisions:  # another transaction inserted the pair first
            raise IntegrityError("INSERT", {}, Exception("uq_feedback_pair"))
        return real(self, **kwargs)

    monkeypatch.setattr(FeedbackRepository, "record", racing)
    r = _post(client, ids[0], [{"clip_id": ids[1], "relevant": True}])
    assert r.status_code == status, r.text
    if status == 409:
        assert "send the feedback again" in r.json()["detail"]
        assert _rows(settings.database_url) == []
    else:
        assert r.json()["created"] == 1 and len(_rows(settings.database_url)) == 1


def test_the_python_client_judges_lists_and_removes_pairs(client, ready_clips):
    from kinemetric.client import Client

    ids, _, _ = ready_clips
    km = Client(http=client)
    out = km.feedback(ids[0], {ids[1]: True, ids[3]: False})
    assert out["created"] == 2
    pairs = list(km.feedback_pairs(clip_id=ids[0], page_size=1))  # two pages
    assert [(p["clip_id"], p["kind"]) for p in pairs] == [
        (ids[1], "must_link"),
        (ids[3], "cannot_link"),
    ]
    km.delete_feedback(pairs[0]["id"])
    assert [p["clip_id"] for p in km.feedback_pairs()] == [ids[3]]
