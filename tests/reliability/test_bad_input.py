"""The bad-input corpus through the HTTP API and the worker, on SQLite and Postgres.

Every hostile upload ends as a 4xx whose ``detail`` says what is wrong, or as a clip ``failed``
with an error that names the clip and the place (line, frame, byte, marker). Nothing else in the
database or the blob store changes, and the next good upload is still ingested.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.reliability.corpus import (
    BOUNDARY,
    BadUpload,
    bounded_number_cases,
    build_corpus,
    multipart,
)
from tests.reliability.helpers import MAX_UPLOAD, Service

pytestmark = pytest.mark.timeout(120)

CORPUS = {case.name: case for case in build_corpus(MAX_UPLOAD)}

# A representative subset for Postgres: each outcome and each layer that refuses (multipart
# reader, sniffing, zip reader, size limit, parser in the worker, skeleton mapping).
POSTGRES_SUBSET = [
    "truncated-bvh-mid-frame",
    "nan-bvh",
    "one-frame-bvh",
    "deep-bvh-10000-joints",
    "binary-garbage",
    "c3d-without-head-markers",
    "amc-with-wrong-asf",
    "zip-bomb-ratio",
    "zip-dotdot-name",
    "missing-file-part",
    "empty-parts",
    "over-the-size-limit",
]


def send(svc: Service, case: BadUpload):
    if case.raw_body is not None:
        headers = svc.headers | {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}
        return svc.client.post("/v1/clips", content=case.raw_body, headers=headers)
    files = {k: (fn, data, "application/octet-stream") for k, (fn, data) in case.files.items()}
    return svc.client.post("/v1/clips", files=files or None, data=case.data, headers=svc.headers)


def _without(snapshot: dict[str, list[tuple]], table: str, keep) -> list[tuple]:
    return [row for row in snapshot[table] if keep(row)]


def check_case(svc: Service, case: BadUpload, tag: int) -> None:
    before = svc.snapshot()
    r = send(svc, case)
    body = r.json()
    assert set(body) >= ({"detail"} if r.status_code >= 400 else {"id"}), body
    if 400 <= r.status_code < 500:
        case.check_rejected(r.status_code, body["detail"])
        assert svc.snapshot() == before, f"{case.name}: a refused upload changed the database"
    else:
        assert r.status_code == 202, f"{case.name}: {r.status_code} {body}"
        svc.drain()
        clip = svc.client.get(f"/v1/clips/{body['id']}", headers=svc.headers).json()
        assert clip["status"] == "failed", f"{case.name}: expected failed, got {clip}"
        case.check_failed(clip["error"])
        after = svc.snapshot()
        new_clip = {row[0] for row in after["clip"]} - {row[0] for row in before["clip"]}
        assert len(new_clip) == 1
        # Only the new clip, its ingest job and its blob(s) appeared; every other row is as it was.
        assert _without(after, "clip", lambda row: row[0] not in new_clip) == before["clip"]
        new_jobs = [row for row in after["job"] if row not in before["job"]]
        assert len(new_jobs) == 1 and len(after["job"]) == len(before["job"]) + 1
        for table in ("clip_features", "model", "catalog_state"):
            assert after[table] == before[table], f"{case.name}: {table} changed"
        assert set(before["blobs"]) <= set(after["blobs"])
        assert len(after["blobs"]) - len(before["blobs"]) <= 2  # the file and its skeleton
        job = svc.client.get(f"/v1/jobs/{new_jobs[0][1]}", headers=svc.headers).json()
        assert job["status"] == "failed" and job["attempts"] == 1  # parse errors are final
        assert job["error"] == clip["error"]
    # The service is still up and still ingests.
    assert svc.client.get("/healthz").status_code == 200
    svc.good_upload(tag)


@pytest.mark.parametrize("name", list(CORPUS))
def test_bad_upload_is_refused_or_fails_with_a_message(sqlite_service, name):
    check_case(sqlite_service, CORPUS[name], tag=list(CORPUS).index(name))


@pytest.mark.postgres
@pytest.mark.parametrize("name", POSTGRES_SUBSET)
def test_bad_upload_on_postgres(postgres_service, name):
    check_case(postgres_service, CORPUS[name], tag=POSTGRES_SUBSET.index(name))


def test_wrong_extension_does_not_matter(sqlite_service):
    """Formats are decided by content: a good BVH named .c3d is read as a BVH."""
    from kinemetric import synth

    bvh = synth.generate("walk", seed=77, n_frames=30).to_bvh().encode()
    r = sqlite_service.client.post("/v1/clips", files={"file": ("walk.c3d", bvh)})
    assert r.status_code == 202 and r.json()["format"] == "bvh"
    sqlite_service.drain()
    assert sqlite_service.client.get(f"/v1/clips/{r.json()['id']}").json()["status"] == "ready"


def test_search_upload_of_bad_files_gives_422_or_415(sqlite_service):
    """``POST /v1/search/upload`` parses on the fly: the parser's message comes back, nothing is
    stored."""
    svc = sqlite_service
    svc.good_upload(900)
    svc.good_upload(901)
    for name in ("nan-bvh", "truncated-bvh-mid-frame", "one-frame-bvh", "binary-garbage",
                 "c3d-without-head-markers", "amc-without-asf", "empty-file-part"):  # fmt: skip
        case = CORPUS[name]
        before = svc.snapshot()
        files = {k: (fn, data) for k, (fn, data) in case.files.items()}
        r = svc.client.post("/v1/search/upload", files=files, data={"k": "3"})
        assert r.status_code in (415, 422), (name, r.status_code, r.text)
        detail = r.json()["detail"]
        pattern = case.fail if r.status_code == 422 and case.fail else case.reject
        assert pattern is not None and __import__("re").search(pattern.lstrip("^"), detail), (
            name,
            detail,
        )
        assert svc.snapshot() == before


@pytest.mark.realdata
def test_real_clips_truncated_or_flipped_fail_with_the_place(sqlite_service, dev_manifest):
    """Cases made from real dev clips: a truncated BVH and AMC, a real AMC with a flipped value."""
    svc = sqlite_service
    bvh_row = next(r for r in dev_manifest if r["format"] == "bvh")
    amc_row = next(r for r in dev_manifest if r["format"] == "amc")
    bvh = Path(bvh_row["path"]).read_bytes()
    amc, asf = Path(amc_row["path"]).read_bytes(), Path(amc_row["skeleton"]).read_bytes()
    flipped = amc.replace(b"\n", b"\nx", 1)[: len(amc)]  # a junk token near the top
    cut_at = amc.index(b"\n", len(amc) // 2)
    amc_cut = amc[:cut_at] + b"\n" + b"lfemur 1.0\n"  # a frame cut off after one bone
    cases = [
        BadUpload("real-bvh-truncated", {"file": ("real.bvh", bvh[: len(bvh) * 3 // 5])},
                  fail=r"^real:\d+(:\d+)?: "),
        BadUpload("real-amc-flipped", {"file": ("real.amc", flipped), "skeleton": ("s.asf", asf)},
                  fail=r"^real:\d+(:\d+)?: ", status=(415, 422), reject=r"recognised|file"),
        BadUpload("real-amc-cut", {"file": ("realcut.amc", amc_cut), "skeleton": ("s.asf", asf)},
                  fail=r"^realcut:\d+(:\d+)?: .*(lfemur|bone|frame)"),
    ]  # fmt: skip
    for i, case in enumerate(cases):
        check_case(svc, case, tag=500 + i)


def test_a_broken_multipart_stream_leaves_the_api_up(sqlite_service):
    body = multipart([("file", "a.bvh", b"HIERARCHY\n")])[:-10]  # closing boundary cut off
    headers = {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}
    before = sqlite_service.snapshot()
    r = sqlite_service.client.post("/v1/clips", content=body, headers=headers)
    assert 400 <= r.status_code < 500 and r.json()["detail"]
    assert sqlite_service.snapshot() == before
    sqlite_service.good_upload(950)


def test_an_amc_that_failed_with_the_wrong_asf_can_be_sent_again_with_the_right_one(
    sqlite_service,
):
    """Uploads are deduplicated by the motion's hash; a failed AMC sent again with another
    skeleton is retried (202, same clip) instead of answering the failed duplicate."""
    from kinemetric import synth

    svc = sqlite_service
    asf, amc = (t.encode() for t in synth.generate("kick", seed=31, n_frames=30).to_asf_amc())
    wrong = CORPUS["amc-with-wrong-asf"].files["skeleton"][1]
    first = svc.client.post(
        "/v1/clips", files={"file": ("k.amc", amc), "skeleton": ("w.asf", wrong)}
    )
    assert first.status_code == 202
    svc.drain()
    clip_id = first.json()["id"]
    assert svc.client.get(f"/v1/clips/{clip_id}").json()["status"] == "failed"
    same = svc.client.post(
        "/v1/clips", files={"file": ("k.amc", amc), "skeleton": ("w.asf", wrong)}
    )
    assert same.status_code == 200 and same.json()["duplicate"] is True  # nothing new: duplicate
    again = svc.client.post("/v1/clips", files={"file": ("k.amc", amc), "skeleton": ("k.asf", asf)})
    assert again.status_code == 202, again.text
    assert again.json()["id"] == clip_id and again.json()["status"] == "queued"
    svc.drain()
    clip = svc.client.get(f"/v1/clips/{clip_id}").json()
    assert clip["status"] == "ready" and clip["error"] is None
    ready = svc.client.post(
        "/v1/clips", files={"file": ("k.amc", amc), "skeleton": ("w.asf", wrong)}
    )
    assert ready.status_code == 200 and ready.json()["status"] == "ready"  # a ready clip stays


@pytest.mark.parametrize(("route", "tag"), [("/v1/search/upload", 960), ("/v1/skeleton", 962)])
def test_readers_bounds_give_415_or_422_where_files_are_parsed_on_the_fly(
    sqlite_service, route, tag
):
    """The bounded-number cases (frame rates, magnitudes, strict numbers, a NUL in a name, JSON
    numbers, a PNG) were 500s on the two routes that parse in the API process."""
    svc = sqlite_service
    svc.good_upload(tag)
    svc.good_upload(tag + 1)
    for case in bounded_number_cases():
        before = svc.snapshot()
        files = {k: (fn, data) for k, (fn, data) in case.files.items()}
        data = {"k": "3"} if route == "/v1/search/upload" else {}
        r = svc.client.post(route, files=files, data=data, headers=svc.headers)
        assert r.status_code in (415, 422), (case.name, r.status_code, r.text)
        detail = r.json()["detail"]
        pattern = case.fail if r.status_code == 422 and case.fail else case.reject
        assert pattern is not None and re.search(pattern.lstrip("^"), detail), (case.name, detail)
        assert svc.snapshot() == before
