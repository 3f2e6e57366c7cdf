"""Requests as a class of input: ids, text, numbers, body sizes, file names (SQLite and Postgres).

Each test sends every variant of one kind of bad input to every place that takes it, and checks
the answer is a 4xx naming the problem, never a 500 and never a traceback in the log.
"""

from __future__ import annotations

import json
import logging
import os
import time

import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from kinemetric import synth
from service.api.app import create_app
from service.api.inputs import ECHO_CHARS
from service.core.db.models import Clip, Job
from service.core.db.repositories import DELETED_DURING_INGEST
from tests.harness import wait_for
from tests.service.helpers import ADMIN_TOKEN, ASF, amc_bytes, bvh_bytes, make_zip, upload
from worker.jobs.ingest import HANDLER as INGEST
from worker.loop import Worker

WELL_FORMED_CLIP = "c_0123456789abcdef"
CONTROL = ["\x00", "\x01", "\n", "\t", "\x7f", "\x85", "\u2028"]


@pytest.fixture
def quiet_log(caplog):
    """Fail the test if anything is logged at ERROR (a 500 logs its traceback there)."""
    caplog.set_level(logging.WARNING)
    yield caplog
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not errors, [r.getMessage() for r in errors]


def _pct(text: str) -> str:
    return "".join(f"%{b:02X}" for b in text.encode())


# ------------------------------------------------------------------------------ ids and text


@pytest.mark.parametrize("bad", CONTROL, ids=[f"U+{ord(c):04X}" for c in CONTROL])
def test_control_characters_in_ids_and_filters_are_422_on_every_route(
    client, ready_clips, quiet_log, bad
):
    ids = ready_clips[0]
    enc = _pct("c_" + bad)
    calls = [
        ("GET", f"/v1/clips/{enc}", {}),
        ("GET", f"/v1/clips/{enc}/file", {}),
        ("GET", f"/v1/clips/{enc}/skeleton", {}),
        ("PATCH", f"/v1/clips/{enc}", {"json": {"label": "x"}}),
        ("DELETE", f"/v1/clips/{enc}", {}),
        ("GET", f"/v1/jobs/{_pct('j_' + bad)}", {}),
        ("GET", f"/v1/clips?label={_pct(bad)}", {}),
        ("GET", f"/v1/clips?label=walk{_pct(bad)}&status=ready", {}),
        ("GET", f"/v1/clips?sha256={_pct(bad)}", {}),
        ("GET", f"/v1/clips?cursor={_pct(bad)}", {}),
        ("POST", "/v1/search", {"json": {"clip_id": "c_" + bad}}),
        ("POST", "/v1/search", {"json": {"clip_id": ids[0], "label": bad}}),
        ("PATCH", f"/v1/clips/{ids[0]}", {"json": {"label": "a" + bad + "b"}}),
        ("PATCH", f"/v1/clips/{ids[0]}", {"json": {"name": "a" + bad + "b"}}),
    ]
    for method, path, kwargs in calls:
        r = client.request(method, path, **kwargs)
        assert r.status_code == 422, (method, path, r.status_code, r.text)
        assert "control character" in r.json()["detail"], (method, path, r.text)
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    r = client.post("/v1/admin/retrain", json={"params": {"init": "zero" + bad}}, headers=admin)
    assert r.status_code == 422 and "control character" in r.json()["detail"], r.text
    query = synth.generate("walk", seed=3, n_frames=40).to_bvh().encode()
    for field in ("label", "name"):
        r = client.post(
            "/v1/search/upload", files={"file": ("q.bvh", query)}, data={field: "a" + bad + "b"}
        )
        assert r.status_code == 422 and "control character" in r.json()["detail"], (field, r.text)
    # nothing was changed by any of it
    listed = client.get("/v1/clips").json()["items"]
    assert [c["id"] for c in listed] == ids and [c["label"] for c in listed][:2] == ["walk"] * 2


def test_a_lone_surrogate_in_json_text_is_422(client, ready_clips, quiet_log):
    ids = ready_clips[0]
    as_json = {"Content-Type": "application/json"}  # escaped as \ud800: valid JSON text
    for body in ({"clip_id": "c_\ud800"}, {"clip_id": ids[0], "label": "\udfff"}):
        r = client.post("/v1/search", content=json.dumps(body), headers=as_json)
        assert r.status_code == 422, r.text  # pydantic's JSON reader refuses it already
    patch = json.dumps({"name": "x\ud800y"})
    assert client.patch(f"/v1/clips/{ids[0]}", content=patch, headers=as_json).status_code == 422


@pytest.mark.parametrize(
    "malformed",
    ["c_short", "c_0123456789ABCDEF", "j_0123456789abcdef", "c_0123456789abcdef0", "x" * 300],
)
def test_a_malformed_clip_id_is_404_and_never_reaches_the_database(
    client, app, quiet_log, malformed
):
    statements: list[str] = []

    def record(conn, cursor, statement, *args):
        statements.append(statement)

    sa.event.listen(app.state.engine, "before_cursor_execute", record)
    try:
        for path in (f"/v1/clips/{malformed}", f"/v1/clips/{malformed}/file"):
            r = client.get(path)
            assert r.status_code == 404 and "no clip" in r.json()["detail"], r.text
        assert not [s for s in statements if "clip" in s.lower()], statements
        client.get(f"/v1/clips/{WELL_FORMED_CLIP}")  # a well-formed id is looked up
        assert [s for s in statements if "clip" in s.lower()]
    finally:
        sa.event.remove(app.state.engine, "before_cursor_execute", record)
    assert client.post("/v1/search", json={"clip_id": malformed}).status_code == 404
    assert client.get(f"/v1/jobs/{malformed}").status_code == 404


def test_ids_echoed_in_messages_are_cut_with_an_ellipsis(client, quiet_log):
    long_id = "c_" + "a" * 50_000
    for r in (
        client.get(f"/v1/clips/{long_id}"),
        client.post("/v1/search", json={"clip_id": long_id}),
        client.get(f"/v1/jobs/j_{'b' * 50_000}"),
    ):
        detail = r.json()["detail"]
        assert r.status_code == 404 and "…" in detail, detail
        assert len(detail) < ECHO_CHARS + 60, detail
    r = client.post(
        "/v1/search/upload",
        files={"file": ("q.bvh", bvh_bytes(1))},
        data={"metric": "m" * 10_000},
    )
    assert r.status_code == 422 and len(r.json()["detail"]) < ECHO_CHARS + 80, r.text


# --------------------------------------------------------------------------------- numbers


@pytest.mark.parametrize("bad", ["٣", "1_0", "３", "3.0", "0x3", "+٣", "1e1", "³"])
def test_form_and_query_numbers_must_be_ascii_decimal(client, ready_clips, quiet_log, bad):
    ids = ready_clips[0]
    query = synth.generate("walk", seed=3, n_frames=40).to_bvh().encode()
    r = client.post("/v1/search/upload", files={"file": ("q.bvh", query)}, data={"k": bad})
    assert r.status_code == 422 and "k must be an integer in ASCII digits" in r.json()["detail"]
    r = client.post(
        "/v1/skeleton", files={"file": ("q.bvh", query)}, data={"max_frames": bad + "0"}
    )
    assert r.status_code == 422 and "max_frames" in r.json()["detail"], r.text
    r = client.get(f"/v1/clips?limit={_pct(bad)}")
    assert r.status_code == 422 and "ASCII" in r.json()["detail"], r.text
    r = client.get(f"/v1/clips/{ids[0]}/skeleton?max_frames={_pct(bad + '0')}")
    assert r.status_code == 422 and "ASCII" in r.json()["detail"], r.text
    admin = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    r = client.post(f"/v1/admin/models/{_pct(bad)}/activate", headers=admin)
    assert r.status_code == 422 and "ASCII" in r.json()["detail"], r.text


@pytest.mark.parametrize("bad", ["٣٠", "3_0", "inf", "nan", "1e999", "٣"])
def test_fps_must_be_an_ascii_decimal_number(client, ready_clips, quiet_log, bad):
    ids = ready_clips[0]
    query = synth.generate("walk", seed=3, n_frames=40).to_bvh().encode()
    r = client.post("/v1/skeleton", files={"file": ("q.bvh", query)}, data={"fps": bad})
    assert r.status_code == 422 and "fps" in r.json()["detail"], r.text
    r = client.get(f"/v1/clips/{ids[0]}/skeleton?fps={_pct(bad)}")
    assert r.status_code == 422, r.text


@pytest.mark.parametrize(
    ("path", "field", "value"),
    [
        ("/v1/search/upload", "k", "0"),
        ("/v1/search/upload", "k", "1001"),
        ("/v1/search/upload", "metric", "cosine"),
        ("/v1/skeleton", "fps", "0"),
        ("/v1/skeleton", "fps", "121"),
        ("/v1/skeleton", "max_frames", "1"),
        ("/v1/clips", "name", "n" * 256),
    ],
)
def test_a_form_value_out_of_its_range_is_422_naming_the_field(client, path, field, value):
    query = synth.generate("walk", seed=3, n_frames=40).to_bvh().encode()
    r = client.post(path, files={"file": ("q.bvh", query)}, data={field: value})
    assert r.status_code == 422 and r.json()["detail"].startswith(f"{field}"), r.text


def test_ascii_numbers_still_work(client, ready_clips):
    query = synth.generate("walk", seed=3, n_frames=40).to_bvh().encode()
    r = client.post("/v1/search/upload", files={"file": ("q.bvh", query)}, data={"k": " 3 "})
    assert r.status_code == 200 and len(r.json()["results"]) == 3
    r = client.post("/v1/skeleton", files={"file": ("q.bvh", query)}, data={"fps": "12.5"})
    assert r.status_code == 200 and r.json()["fps"] <= 12.5
    assert len(client.get("/v1/clips?limit=2").json()["items"]) == 2


# ------------------------------------------------------------------------------ body sizes


@pytest.fixture
def small_json_client(settings):
    with TestClient(create_app(settings.model_copy(update={"max_json_bytes": 4096}))) as c:
        yield c


def test_a_json_body_over_the_limit_is_413_naming_it(small_json_client, quiet_log):
    c = small_json_client
    body = ('{"clip_id": "c_' + "a" * 10_000 + '"}').encode()
    r = c.post("/v1/search", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 413, r.text
    assert "4096 bytes" in r.json()["detail"] and "KINEMETRIC_MAX_JSON_BYTES" in r.json()["detail"]
    assert len(r.content) < 400

    def chunks():  # no Content-Length: the limit is counted while the body arrives
        yield b'{"clip_id": "c_'
        for _ in range(20):
            yield b"a" * 1000
        yield b'"}'

    r = c.post("/v1/search", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413 and "4096 bytes" in r.json()["detail"], r.text
    r = c.patch(
        "/v1/clips/" + WELL_FORMED_CLIP,
        content=b'{"label": "' + b"x" * 5000 + b'"}',
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 413
    # under the limit the same routes answer as usual; an upload is bounded by its own limit
    assert c.post("/v1/search", json={"clip_id": WELL_FORMED_CLIP}).status_code == 404
    big_bvh = bvh_bytes(1) + b"\n" * 10_000  # over max_json_bytes, under max_upload_bytes
    assert upload(c, big_bvh).status_code == 202


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        (b'{"clip_id": "c_0123456789abcdef", "k": ' + b"[" * 50_000 + b"]" * 50_000 + b"}", "nest"),
        (b'{"clip_id": "c_0123456789abcdef", "k": ' + b"1" * 5000 + b"}", "digits"),
        (b'{"clip_id": "c_0123456789abcdef\xff"}', "UTF-8"),
    ],
    ids=["deep", "long-number", "not-utf8"],
)
def test_a_json_body_python_cannot_read_is_4xx_naming_why(client, quiet_log, body, needle):
    """Under the size limit, yet unreadable: the answer says why, not just 'error parsing'."""
    as_json = {"Content-Type": "application/json"}
    for path in ("/v1/search", "/v1/search/batch"):
        r = client.post(path, content=body, headers=as_json)
        assert r.status_code == 400, r.text
        assert needle in r.json()["detail"] and "JSON body" in r.json()["detail"], r.text
        assert len(r.content) < 400


def test_the_default_json_limit_is_one_mebibyte(client, settings):
    assert settings.max_json_bytes == 1 << 20
    r = client.post(
        "/v1/search",
        content=b'{"clip_id": "c_' + b"a" * (20 << 20) + b'"}',
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 413 and str(1 << 20) in r.json()["detail"]
    assert len(r.content) < 400  # the 20 MB id is not echoed


def test_the_document_lists_413_on_json_bodies(app):
    doc = app.openapi()
    for path, method in (("/v1/search", "post"), ("/v1/admin/retrain", "post")):
        assert "413" in doc["paths"][path][method]["responses"], path


def test_requests_without_content_type_get_a_hint(client, quiet_log):
    for path in ("/v1/clips", "/v1/search/upload", "/v1/skeleton"):
        r = client.post(path, content=b"walk.bvh")
        assert r.status_code == 422, r.text
        assert "multipart/form-data" in r.json()["detail"] and "'file'" in r.json()["detail"]
    r = client.post("/v1/search", content=b'{"clip_id": "c_0123456789abcdef"}')
    assert r.status_code == 422
    assert "Content-Type: application/json" in r.json()["detail"], r.text


# ------------------------------------------------------------------------------ file names


def _multipart(filename: bytes, data: bytes) -> tuple[bytes, str]:
    boundary = "kinemetric-test-boundary"
    body = (
        b"--" + boundary.encode() + b"\r\n"
        b'Content-Disposition: form-data; name="file"; filename="' + filename + b'"\r\n'
        b"Content-Type: application/octet-stream\r\n\r\n" + data + b"\r\n"
        b"--" + boundary.encode() + b"--\r\n"
    )
    return body, f"multipart/form-data; boundary={boundary}"


def test_long_file_names_are_cut_and_control_characters_dropped(client):
    r = upload(client, bvh_bytes(1), filename="a" * 300 + ".bvh")
    assert r.status_code == 202, r.text
    assert r.json()["name"] == "a" * 255
    body, ctype = _multipart(b"wa\x01lk\x7f_\x1b02.bvh", bvh_bytes(2))
    r = client.post("/v1/clips", content=body, headers={"Content-Type": ctype})
    assert r.status_code == 202 and r.json()["name"] == "walk_02", r.text
    long_amc = "b" * 400 + ".amc"
    members = {"skel.asf": ASF, long_amc: amc_bytes(1), "ok\x07.amc": amc_bytes(2)}
    r = upload(client, make_zip(members), filename="bundle.zip")
    assert r.status_code == 202, r.text
    assert sorted(c["name"] for c in r.json()["items"]) == ["b" * 255, "ok"]
    # a name the client typed is still refused when it does not fit (nothing is guessed)
    r = upload(client, bvh_bytes(3), name="n" * 256)
    assert r.status_code == 422 and "at most 255" in r.json()["detail"]


# ----------------------------------------------------------------------- metrics, deletes


def test_metrics_index_size_is_current_without_a_search(client, app, ready_clips):
    ids = ready_clips[0]
    assert "kinemetric_index_size 6.0" in client.get("/metrics").text
    client.delete(f"/v1/clips/{ids[0]}")
    assert "kinemetric_index_size 5.0" in client.get("/metrics").text


def _clip_row(app, public_id: str) -> Clip:
    with app.state.session_factory() as session:
        return session.scalars(sa.select(Clip).where(Clip.public_id == public_id)).one()


def _job_of(app, clip: Clip) -> Job:
    with app.state.session_factory() as session:
        return session.scalars(sa.select(Job).where(Job.clip_id == clip.id)).one()


class _DeleteDuring:
    """The ingest handler, with a delete of the clip between its parse and its write."""

    def __init__(self, delete) -> None:
        self.delete = delete

    def run(self, ctx):
        apply = INGEST.run(ctx)
        self.delete(ctx.job)
        return apply

    def on_failed(self, session, job, error, now):
        INGEST.on_failed(session, job, error, now)


def _real_bvh(seed: int) -> bytes:
    return synth.generate("walk", seed=seed, n_frames=40).to_bvh().encode()


def test_a_clip_deleted_while_queued_ends_failed_and_its_job_done(client, app, settings):
    clip = upload(client, _real_bvh(1)).json()
    assert client.delete(f"/v1/clips/{clip['id']}").status_code == 204
    row = _clip_row(app, clip["id"])
    assert (row.status, row.error) == ("failed", DELETED_DURING_INGEST)
    worker = Worker(settings, app.state.session_factory, "w-test")
    assert worker.run_once()
    assert _job_of(app, row).status == "done"
    assert _clip_row(app, clip["id"]).status == "failed"
    assert client.get(f"/v1/clips/{clip['id']}").status_code == 404


def test_a_clip_deleted_during_its_own_processing_ends_failed_and_its_job_done(
    client, app, settings
):
    clip = upload(client, _real_bvh(2)).json()
    seen = []

    def delete(job):
        seen.append(_clip_row(app, clip["id"]).status)
        assert client.delete(f"/v1/clips/{clip['id']}").status_code == 204

    worker = Worker(
        settings, app.state.session_factory, "w-test", handlers={"ingest": _DeleteDuring(delete)}
    )
    assert worker.run_once()
    assert seen == ["processing"]
    row = _clip_row(app, clip["id"])
    assert (row.status, row.error) == ("failed", DELETED_DURING_INGEST)
    assert _job_of(app, row).status == "done"


def test_a_deleted_clip_left_processing_by_a_race_is_settled_by_its_ingest(client, app, settings):
    """On Postgres the worker's ``processing`` write can land after the delete committed."""
    clip = upload(client, _real_bvh(3)).json()

    def delete_behind_the_use_case(job):  # what the interleaving leaves: deleted, processing
        with app.state.engine.begin() as conn:
            conn.execute(
                sa.update(Clip)
                .where(Clip.public_id == clip["id"])
                .values(deleted_at=sa.func.now(), status="processing")
            )

    handler = _DeleteDuring(delete_behind_the_use_case)
    worker = Worker(settings, app.state.session_factory, "w-test", handlers={"ingest": handler})
    assert worker.run_once()
    row = _clip_row(app, clip["id"])
    assert (row.status, row.error) == ("failed", DELETED_DURING_INGEST)
    assert _job_of(app, row).status == "done"


# --------------------------------------------------------------------- stale temporaries


def _age(path, seconds: float) -> None:
    past = time.time() - seconds
    os.utime(path, (past, past))


def test_stale_temporaries_are_swept_at_start_and_periodically_young_ones_kept(settings):
    blob_dir, model_dir = settings.blob_dir, settings.model_dir
    blob_dir.mkdir(parents=True, exist_ok=True)
    model_dir.mkdir(parents=True, exist_ok=True)
    old_blob, young_blob = blob_dir / ".incoming-old", blob_dir / ".incoming-young"
    old_model = model_dir / ".3-killed.npz"
    for path in (old_blob, young_blob, old_model):
        path.write_bytes(b"half")
    _age(old_blob, 2 * 3600)
    _age(old_model, 2 * 3600)
    _age(young_blob, 30 * 60)  # half an hour: maybe another replica's upload in progress
    fast = settings.model_copy(update={"stale_temp_sweep_s": 0.1})
    with TestClient(create_app(fast)) as c:
        wait_for(  # the start-up sweep runs in the sweeper's thread
            lambda: not old_blob.exists() and not old_model.exists(),
            timeout_s=30,
            what="the start-up sweep",
        )
        assert young_blob.exists()
        later = blob_dir / ".incoming-later"
        later.write_bytes(b"half")
        _age(later, 3 * 3600)
        # the sweep runs every 0.1 s; a loaded CI is slow
        wait_for(lambda: not later.exists(), timeout_s=30, what="the periodic sweep")
        assert young_blob.exists()
        assert upload(c, bvh_bytes(1)).status_code == 202  # the store still works
    kept = sorted(p.name for p in blob_dir.rglob("*") if p.is_file())
    assert ".incoming-young" in kept and len(kept) == 2


def test_blob_store_sweep_by_age(tmp_path):
    from service.core.blobstore import BlobStore

    store = BlobStore(tmp_path)
    old, young = tmp_path / ".incoming-a", tmp_path / ".incoming-b"
    old.write_bytes(b"x")
    young.write_bytes(b"y")
    now = time.time()
    os.utime(old, (now - 7200, now - 7200))
    sha, _ = store.put_bytes(b"kept")
    assert store.remove_stale_temporaries(3600, now=now) == 1
    assert young.exists() and not old.exists() and store.exists(sha)
