"""/v1/clips: upload (single, AMC with skeleton, zip), dedupe, limits, list, patch, delete, file."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from service.core.db.models import Job
from tests.service.helpers import AMC, ASF, amc_bytes, bvh_bytes, make_ready, make_zip, upload


def test_upload_returns_202_with_location_and_queues_an_ingest_job(client, app):
    data = bvh_bytes(1)
    r = upload(client, data, filename="walk_01.bvh", label="walk")
    assert r.status_code == 202
    clip = r.json()
    assert r.headers["location"] == f"/v1/clips/{clip['id']}"
    assert clip["id"].startswith("c_")
    assert clip["status"] == "queued" and clip["format"] == "bvh"
    assert clip["name"] == "walk_01" and clip["label"] == "walk"
    assert clip["sha256"] == hashlib.sha256(data).hexdigest()
    assert clip["duplicate"] is False
    with app.state.session_factory() as session:
        jobs = session.query(Job).all()
    assert [(j.kind, j.status) for j in jobs] == [("ingest", "queued")]
    assert app.state.blobs.read_bytes(clip["sha256"]) == data


def test_same_bytes_again_answer_200_duplicate(client):
    first = upload(client, bvh_bytes(2)).json()
    r = upload(client, bvh_bytes(2), filename="other.bvh", label="x")
    assert r.status_code == 200
    assert r.json()["duplicate"] is True and r.json()["id"] == first["id"]
    assert r.headers["location"] == f"/v1/clips/{first['id']}"


def test_name_field_overrides_the_file_name(client):
    assert upload(client, bvh_bytes(3), name="My clip").json()["name"] == "My clip"


def test_unknown_format_is_415_by_content_not_extension(client):
    r = upload(client, b"hello, this is not motion data\n" * 10, filename="fake.bvh")
    assert r.status_code == 415
    assert "not a recognised motion format" in r.json()["detail"]


def test_unknown_form_fields_are_422(client):
    r = upload(client, bvh_bytes(8), labels="walk")
    assert r.status_code == 422 and "'labels'" in r.json()["detail"]


def test_empty_file_and_missing_file_are_422(client):
    assert upload(client, b"", filename="empty.bvh").status_code == 422
    r = client.post("/v1/clips", data={"label": "x"})
    assert r.status_code == 422
    r = client.post("/v1/clips", json={"file": "x"})
    assert r.status_code == 422 and "multipart/form-data" in r.json()["detail"]


def test_too_large_upload_is_413_and_nothing_is_stored(client, app, settings):
    big = bvh_bytes(4) + b"0 90 0 0 0 0 0 0 0\n" * (settings.max_upload_bytes // 19 + 10)
    r = upload(client, big)
    assert r.status_code == 413
    assert not any(app.state.blobs.root.glob("*/*"))
    assert client.get("/v1/clips").json()["items"] == []


def test_chunked_upload_without_content_length_is_cut_at_the_limit(client, settings):
    boundary = "XyZ"
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="a.bvh"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    sent = {"bytes": 0}

    def body():
        yield head
        chunk = b"0" * 65536
        for _ in range(settings.max_upload_bytes // len(chunk) + 4):
            sent["bytes"] += len(chunk)
            yield chunk
        yield f"\r\n--{boundary}--\r\n".encode()

    r = client.post(
        "/v1/clips",
        content=body(),
        headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
    )
    assert r.status_code == 413


def test_announced_content_length_over_the_limit_is_refused_up_front(client, settings):
    r = client.post(
        "/v1/clips",
        content=b"x" * 10,
        headers={
            "Content-Type": "multipart/form-data; boundary=b",
            "Content-Length": str(settings.max_upload_bytes * 2),
        },
    )
    assert r.status_code == 413


def test_amc_needs_its_skeleton(client):
    r = upload(client, amc_bytes(0), filename="a.amc")
    assert r.status_code == 422 and "skeleton" in r.json()["detail"]
    r = upload(client, amc_bytes(0), filename="a.amc", skeleton=bvh_bytes(0))
    assert r.status_code == 422 and "ASF" in r.json()["detail"]
    r = upload(client, amc_bytes(0), filename="a.amc", skeleton=ASF, label="kick")
    assert r.status_code == 202 and r.json()["format"] == "amc"


def test_asf_alone_is_not_a_clip(client):
    r = upload(client, ASF, filename="tiny.asf")
    assert r.status_code == 422 and "skeleton, not a clip" in r.json()["detail"]


def test_zip_of_asf_and_amcs_makes_one_clip_per_amc(client):
    archive = make_zip(
        {"tiny.asf": ASF, "run/a.amc": amc_bytes(1), "b.amc": amc_bytes(2), "__MACOSX/x": b"."}
    )
    r = upload(client, archive, filename="bundle.zip", label="run")
    assert r.status_code == 202
    items = r.json()["items"]
    assert [c["name"] for c in items] == ["a", "b"]
    assert all(c["format"] == "amc" and c["label"] == "run" for c in items)
    again = upload(client, archive, filename="bundle.zip")
    assert again.status_code == 200 and all(c["duplicate"] for c in again.json()["items"])


@pytest.mark.parametrize(
    ("members", "message"),
    [
        ({"../evil.amc": AMC, "s.asf": ASF}, "outside the archive"),
        ({"/abs.amc": AMC, "s.asf": ASF}, "absolute path"),
        ({"a.amc": AMC}, "exactly one .asf"),
        ({"a.asf": ASF, "b.asf": ASF, "c.amc": AMC}, "exactly one .asf"),
        ({"a.asf": ASF}, "no .amc"),
        ({"a.asf": ASF, "c.amc": AMC, "notes.txt": b"hi"}, "notes.txt"),
        ({"a.asf": ASF, "c.amc": b"garbage that is not amc"}, "not"),
    ],
)
def test_bad_zip_uploads_are_refused_with_a_reason(client, members, message):
    r = upload(client, make_zip(members), filename="bad.zip")
    assert r.status_code in (415, 422)
    assert message in r.json()["detail"]


def test_zip_bomb_is_refused_without_extracting(client):
    archive = make_zip({"a.asf": ASF, "big.amc": AMC + b"0" * (64 * 1024 * 1024)})
    assert len(archive) < 1 << 20  # compresses to well under the upload limit
    r = upload(client, archive, filename="bomb.zip")
    assert r.status_code == 413


def test_get_and_404(client):
    clip = upload(client, bvh_bytes(5)).json()
    r = client.get(f"/v1/clips/{clip['id']}")
    assert r.status_code == 200 and r.json()["id"] == clip["id"]
    r = client.get("/v1/clips/c_doesnotexist")
    assert r.status_code == 404 and "c_doesnotexist" in r.json()["detail"]


def test_list_filters_and_cursor_pagination(client, app):
    ids = []
    for i in range(7):
        ids.append(upload(client, bvh_bytes(10 + i), label="a" if i % 2 else "b").json()["id"])
    make_ready(app, ids[0], np.ones(1683))
    seen, cursor = [], None
    while True:
        params = {"limit": 3} | ({"cursor": cursor} if cursor else {})
        page = client.get("/v1/clips", params=params).json()
        seen += [c["id"] for c in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert seen == ids
    assert {c["id"] for c in client.get("/v1/clips?label=a").json()["items"]} == set(ids[1::2])
    ready = client.get("/v1/clips?status=ready").json()["items"]
    assert [c["id"] for c in ready] == [ids[0]]
    assert client.get("/v1/clips?limit=1001").status_code == 422
    assert client.get("/v1/clips?limit=0").status_code == 422
    assert client.get("/v1/clips?status=bogus").status_code == 422
    assert client.get("/v1/clips?cursor=not-a-cursor").status_code == 422


def test_lookup_by_sha256(client):
    data = bvh_bytes(30)
    clip = upload(client, data).json()
    digest = hashlib.sha256(data).hexdigest()
    found = client.get("/v1/clips", params={"sha256": digest.upper()}).json()
    assert [c["id"] for c in found["items"]] == [clip["id"]]
    assert client.get("/v1/clips", params={"sha256": "0" * 64}).json()["items"] == []
    assert client.get("/v1/clips", params={"sha256": "xyz"}).status_code == 422


def test_patch_label_and_name(client):
    clip = upload(client, bvh_bytes(40), label="walk").json()
    r = client.patch(f"/v1/clips/{clip['id']}", json={"label": "run", "name": "Run 1"})
    assert r.status_code == 200
    assert (r.json()["label"], r.json()["name"]) == ("run", "Run 1")
    r = client.patch(f"/v1/clips/{clip['id']}", json={"label": None})
    assert r.json()["label"] is None and r.json()["name"] == "Run 1"
    assert client.patch(f"/v1/clips/{clip['id']}", json={"name": None}).status_code == 422
    assert client.patch(f"/v1/clips/{clip['id']}", json={"colour": "red"}).status_code == 422
    assert client.patch(f"/v1/clips/{clip['id']}", json={"label": "  "}).status_code == 422
    assert client.patch("/v1/clips/c_missing", json={"label": "x"}).status_code == 404


def test_delete_then_404_and_bytes_can_come_back(client):
    data = bvh_bytes(50)
    clip = upload(client, data).json()
    assert client.delete(f"/v1/clips/{clip['id']}").status_code == 204
    assert client.get(f"/v1/clips/{clip['id']}").status_code == 404
    assert client.delete(f"/v1/clips/{clip['id']}").status_code == 404
    again = upload(client, data)
    assert again.status_code == 202 and again.json()["id"] != clip["id"]


def test_file_download_returns_original_bytes_with_safe_name(client):
    data = bvh_bytes(60)
    clip = upload(client, data, name='evil"; name=../../x').json()
    r = client.get(f"/v1/clips/{clip['id']}/file")
    assert r.status_code == 200 and r.content == data
    disposition = r.headers["content-disposition"]
    assert disposition.startswith("attachment;")
    assert '"; name' not in disposition and "/" not in disposition.split("filename*=")[0]
    assert 'filename="evil_name_.._.._x.bvh"' in disposition
    assert client.get("/v1/clips/c_missing/file").status_code == 404


def test_concurrent_upload_of_the_same_bytes_answers_the_winner_as_duplicate(client, monkeypatch):
    from service.core.db.repositories import ClipRepository

    data = bvh_bytes(70)
    first = upload(client, data).json()
    real = ClipRepository.get_by_sha256
    calls = {"n": 0}

    def miss_once(self, sha256):
        calls["n"] += 1
        return None if calls["n"] == 1 else real(self, sha256)  # the pre-check lost the race

    monkeypatch.setattr(ClipRepository, "get_by_sha256", miss_once)
    r = upload(client, data)
    assert r.status_code == 200 and r.json()["duplicate"] is True
    assert r.json()["id"] == first["id"]
    assert len(client.get("/v1/clips").json()["items"]) == 1
