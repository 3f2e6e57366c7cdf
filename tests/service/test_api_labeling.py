"""Label suggestions on clips, the to-label queue, batch labels and who labeled (issue 15)."""

from __future__ import annotations

import numpy as np
import pytest

from service.core.db.models import Clip
from service.core.db.repositories import CatalogRepository
from tests.service.helpers import N_FEATURES, bvh_bytes, install_model, make_ready, upload


@pytest.fixture
def library(client, app):
    """Ten ready clips in two tight groups: walk (labeled 3, unlabeled 2), run (3 and 2).

    Returns ``(ids, truth)``: public ids and the group of each clip; ``ids[3:5]`` and
    ``ids[8:10]`` are unlabeled.
    """
    rng = np.random.default_rng(3)
    centres = {"walk": rng.random(N_FEATURES), "run": rng.random(N_FEATURES)}
    ids, truth = [], []
    for i in range(10):
        group = "walk" if i < 5 else "run"
        labeled = i % 5 < 3
        fields = {"label": group} if labeled else {}
        clip = upload(client, bvh_bytes(300 + i), filename=f"c{i}.bvh", **fields).json()
        make_ready(app, clip["id"], centres[group] + 0.01 * rng.random(N_FEATURES))
        ids.append(clip["id"])
        truth.append(group)
    return ids, truth


def _row(app, clip_id: str) -> Clip:
    with app.state.session_factory() as session:
        row = session.query(Clip).filter_by(public_id=clip_id).one()
        session.expunge(row)
        return row


def test_unlabeled_ready_clips_carry_their_groups_suggestion(client, library):
    ids, truth = library
    items = {c["id"]: c for c in client.get("/v1/clips").json()["items"]}
    for i in (3, 4, 8, 9):
        clip = items[ids[i]]
        assert clip["suggested_label"] == truth[i]
        assert 0.5 < clip["suggestion_confidence"] <= 1.0
        assert clip["suggestion_model_version"] is None  # no model: Euclidean
    for i in (0, 1, 2, 5, 6, 7):
        assert items[ids[i]]["suggested_label"] is None
        assert items[ids[i]]["suggestion_confidence"] is None
    one = client.get(f"/v1/clips/{ids[8]}").json()
    assert one["suggested_label"] == "run" and one["suggestion_confidence"] is not None


def test_suggestions_use_the_active_model_and_name_it(client, app, library):
    ids, truth = library
    rng = np.random.default_rng(5)
    version = install_model(app, rng.normal(size=(8, N_FEATURES)), np.ones(N_FEATURES))
    clip = client.get(f"/v1/clips/{ids[3]}").json()
    assert clip["suggestion_model_version"] == version
    assert clip["suggested_label"] == truth[3]


def test_list_filters_by_suggested_label_and_confidence_across_pages(client, library):
    ids, _ = library
    page = client.get("/v1/clips", params={"suggested_label": "run"}).json()
    assert [c["id"] for c in page["items"]] == [ids[8], ids[9]]
    first = client.get("/v1/clips", params={"suggested_label": "walk", "limit": 1}).json()
    assert [c["id"] for c in first["items"]] == [ids[3]] and first["next_cursor"]
    second = client.get(
        "/v1/clips", params={"suggested_label": "walk", "limit": 1, "cursor": first["next_cursor"]}
    ).json()
    assert [c["id"] for c in second["items"]] == [ids[4]] and second["next_cursor"] is None
    confs = sorted(
        c["suggestion_confidence"]
        for c in client.get("/v1/clips").json()["items"]
        if c["suggestion_confidence"] is not None
    )
    cut = confs[2]
    sure = client.get("/v1/clips", params={"min_confidence": cut}).json()["items"]
    assert len(sure) == sum(c >= cut for c in confs) >= 2
    assert all(c["suggestion_confidence"] >= cut for c in sure)
    assert client.get("/v1/clips", params={"min_confidence": 1.5}).status_code == 422
    none = client.get("/v1/clips", params={"suggested_label": "jump"}).json()
    assert none == {"items": [], "next_cursor": None}


def test_batch_records_accepted_suggestions_and_corrections(client, app, library):
    ids, _ = library
    with app.state.session_factory() as session:
        before = CatalogRepository(session).version()
    r = client.post(
        "/v1/clips/labels",
        json={"items": [{"id": ids[3], "label": "walk"}, {"id": ids[8], "label": "jog"}]},
        headers={"X-Kinemetric-User": "ana"},
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["n_changed"] == 2 and body["n_accepted_suggestions"] == 1
    out = {c["id"]: c for c in body["items"]}
    assert out[ids[3]]["label_source"] == "accepted_suggestion"
    assert out[ids[8]]["label_source"] == "human" and out[ids[8]]["label"] == "jog"
    assert out[ids[3]]["labeled_by"] == "ana" and out[ids[3]]["labeled_at"] is not None
    row = _row(app, ids[3])
    assert row.label == "walk" and row.label_changed_at is not None  # what auto-retrain reads
    with app.state.session_factory() as session:
        assert CatalogRepository(session).version() == before + 1  # one bump for the batch
    now = client.get(f"/v1/clips/{ids[3]}").json()
    assert now["suggested_label"] is None  # labeled: no suggestion any more
    assert client.get(f"/v1/clips/{ids[4]}").json()["suggested_label"] == "walk"


def test_batch_is_all_or_nothing_and_names_the_unknown_clip(client, app, library):
    ids, _ = library
    client.delete(f"/v1/clips/{ids[9]}")
    for bad in ("c_doesnotexist0000", ids[9]):
        r = client.post(
            "/v1/clips/labels",
            json={"items": [{"id": ids[3], "label": "walk"}, {"id": bad, "label": "run"}]},
        )
        assert r.status_code == 404 and bad in r.json()["detail"]
        assert _row(app, ids[3]).label is None


@pytest.mark.parametrize(
    ("items", "needle"),
    [
        ([], "items"),
        ([{"id": "c_x", "label": "a"}, {"id": "c_x", "label": "b"}], "c_x"),
        ([{"id": "c_x", "label": ""}], "label"),
        ([{"id": "c_x", "label": "   "}], "label"),
        ([{"id": "c_x", "label": "a\x00b"}], "control"),
        ([{"id": "c_x", "label": "x" * 256}], "255"),
        ([{"id": "c_x"}], "label"),
        ([{"id": "c_x", "label": "a", "source": "me"}], "source"),
    ],
)
def test_bad_batches_are_422_naming_the_problem(client, library, items, needle):
    r = client.post("/v1/clips/labels", json={"items": items})
    assert r.status_code == 422
    assert needle in r.json()["detail"]


def test_a_batch_over_the_cap_is_422(client):
    items = [{"id": f"c_{i:016d}", "label": "a"} for i in range(1001)]
    r = client.post("/v1/clips/labels", json={"items": items})
    assert r.status_code == 422 and "1000" in r.json()["detail"]


def test_a_queued_clip_may_be_labeled_like_patch_allows(client, app):
    clip = upload(client, bvh_bytes(390)).json()
    r = client.post("/v1/clips/labels", json={"items": [{"id": clip["id"], "label": "walk"}]})
    assert r.status_code == 200 and r.json()["items"][0]["status"] == "queued"
    assert _row(app, clip["id"]).label == "walk"


def test_patch_records_a_human_label_and_who(client, app, library):
    ids, _ = library
    r = client.patch(
        f"/v1/clips/{ids[4]}", json={"label": "walk"}, headers={"X-Kinemetric-User": "bo"}
    )
    assert r.status_code == 200
    assert r.json()["label_source"] == "human" and r.json()["labeled_by"] == "bo"
    assert (
        client.patch(
            f"/v1/clips/{ids[4]}", json={"label": "x"}, headers={"X-Kinemetric-User": " "}
        ).status_code
        == 422
    )


def test_to_label_orders_only_unlabeled_ready_clips(client, library):
    ids, truth = library
    upload(client, bvh_bytes(391))  # queued: never in the queue
    r = client.get("/v1/clips/to-label", params={"n": 3})
    assert r.status_code == 200
    body = r.json()
    assert body["n_unlabeled"] == 4 and body["model_version"] is None
    got = [c["id"] for c in body["items"]]
    assert len(got) == 3 and set(got) <= {ids[3], ids[4], ids[8], ids[9]}
    for clip in body["items"]:
        assert clip["suggested_label"] == truth[ids.index(clip["id"])]
    everything = client.get("/v1/clips/to-label").json()["items"]
    assert {c["id"] for c in everything} == {ids[3], ids[4], ids[8], ids[9]}
    for n in (0, 201, "x"):
        assert client.get("/v1/clips/to-label", params={"n": n}).status_code == 422


def test_to_label_and_suggestions_on_an_empty_library(client):
    assert client.get("/v1/clips/to-label").json() == {
        "items": [],
        "n_unlabeled": 0,
        "model_version": None,
    }
    assert client.get("/v1/clips", params={"suggested_label": "a"}).json()["items"] == []


def test_labeled_by_names_the_api_key_by_position_never_the_key(settings):
    from fastapi.testclient import TestClient

    from service.api.app import create_app

    keyed = create_app(settings.model_copy(update={"api_keys": ("first-key", "second-key")}))
    with TestClient(keyed) as client:
        headers = {"X-API-Key": "second-key"}
        clip = upload_with(client, headers)
        r = client.post(
            "/v1/clips/labels", json={"items": [{"id": clip, "label": "walk"}]}, headers=headers
        )
        assert r.status_code == 200, r.text
        assert r.json()["items"][0]["labeled_by"] == "api-key:2"
        assert "second-key" not in r.text
        assert client.post("/v1/clips/labels", json={"items": []}).status_code == 401


def upload_with(client, headers) -> str:
    files = {"file": ("k.bvh", bvh_bytes(392), "application/octet-stream")}
    r = client.post("/v1/clips", files=files, headers=headers)
    assert r.status_code == 202, r.text
    return r.json()["id"]
