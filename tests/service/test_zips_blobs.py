"""Zips, blobs and re-sent AMCs: inflate caps, all-or-nothing zips, blob collection, 409 rule.

Every test runs on SQLite and on Postgres (the ``settings`` fixture of tests/service/conftest.py).
"""

from __future__ import annotations

import hashlib
import threading
import time

import pytest
import sqlalchemy as sa

from service.api.app import create_app
from service.api.services import clips as clip_service
from service.core.blobgc import collect_blobs, lock_blobs
from service.core.db.models import Clip, Job
from service.core.db.queue import begin_write
from service.core.db.repositories import ClipRepository
from tests.service.helpers import ASF, amc_bytes, bvh_bytes, make_zip, upload

ASF2 = ASF.replace(b"length 7", b"length 9")  # another skeleton, same shape


def _blob_files(settings) -> set[str]:
    root = settings.blob_dir
    return {p.name for p in root.glob("??/*")} if root.is_dir() else set()


def _counts(app) -> tuple[int, int]:
    with app.state.session_factory() as s:
        n_clips = s.scalar(sa.select(sa.func.count()).select_from(Clip))
        n_jobs = s.scalar(sa.select(sa.func.count()).select_from(Job))
    return n_clips, n_jobs


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture
def big_client(settings):
    """A client whose upload limit is the default 64 MiB, so only the zip caps stop a bomb."""
    from fastapi.testclient import TestClient

    app = create_app(settings.model_copy(update={"max_upload_bytes": 64 * 1024 * 1024}))
    with TestClient(app) as c:
        yield c, app


# ----------------------------------------------------------------------------- item 6: caps
def test_zip_of_blank_amcs_is_refused_on_its_ratio_and_stores_nothing(big_client, settings):
    """The reported bomb in small: AMCs padded with newlines pack ~1000:1; each 8 MiB member is
    under the 64 MiB member cap and the four under the total, so only the ratio stops them."""
    client, app = big_client
    blank = {f"m{i}.amc": amc_bytes(i) + b"\n" * (8 * 1024 * 1024) for i in range(4)}
    members = {"s.asf": ASF} | blank  # AMCs by their first lines, then blank lines
    archive = make_zip(members)
    assert len(archive) < 200 * 1024
    r = upload(client, archive, filename="blank.zip")
    assert r.status_code == 413, r.text
    assert "KINEMETRIC_MAX_ZIP_RATIO" in r.json()["detail"] and "m0.amc" in r.json()["detail"]
    assert _counts(app) == (0, 0)
    assert _blob_files(settings) == set()


def test_zip_over_the_inflated_total_is_refused_naming_the_setting(settings):
    from fastapi.testclient import TestClient

    app = create_app(settings.model_copy(update={"max_zip_inflated_bytes": 3000}))
    members = {"s.asf": ASF} | {f"m{i}.amc": amc_bytes(i) * 10 for i in range(6)}  # 4.6 kB
    with TestClient(app) as client:
        r = upload(client, make_zip(members), filename="big.zip")
    assert r.status_code == 413
    assert "KINEMETRIC_MAX_ZIP_INFLATED_BYTES" in r.json()["detail"]
    assert _counts(app) == (0, 0) and _blob_files(settings) == set()


def test_a_zip_of_more_clips_than_the_cap_is_413_naming_the_setting(settings):
    from fastapi.testclient import TestClient

    app = create_app(settings.model_copy(update={"max_clips_per_upload": 3}))
    members = {"s.asf": ASF} | {f"m{i}.amc": amc_bytes(i) for i in range(4)}
    with TestClient(app) as client:
        r = upload(client, make_zip(members), filename="four.zip")
        assert r.status_code == 413
        detail = r.json()["detail"]
        assert "KINEMETRIC_MAX_CLIPS_PER_UPLOAD" in detail and "4 .amc" in detail
        assert _counts(app) == (0, 0) and _blob_files(settings) == set()
        three = {"s.asf": ASF} | {f"m{i}.amc": amc_bytes(i) for i in range(3)}
        assert upload(client, make_zip(three), filename="three.zip").status_code == 202


def test_real_motion_zips_pass_the_ratio_cap(settings):
    """Text AMC packs 3-5:1: a zip of 2 MiB of real-looking frames is accepted."""
    from fastapi.testclient import TestClient

    from kinemetric import synth

    asf, amc = (t.encode() for t in synth.generate("walk", seed=3, n_frames=2400).to_asf_amc())
    assert len(amc) > 1024 * 1024  # past the ratio floor, so the ratio is checked
    app = create_app(settings.model_copy(update={"max_upload_bytes": 8 * 1024 * 1024}))
    with TestClient(app) as client:
        r = upload(client, make_zip({"w.asf": asf, "w.amc": amc}), filename="walk.zip")
    assert r.status_code == 202, r.text


# ------------------------------------------------------------------- item 7: all-or-nothing
def test_a_zip_whose_insert_fails_midway_leaves_no_clip_no_job_and_no_blob(
    client, app, settings, monkeypatch
):
    real = clip_service.enqueue_ingest
    calls = {"n": 0}

    def crash_on_third(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("simulated crash while inserting the third clip")
        return real(*args, **kwargs)

    monkeypatch.setattr(clip_service, "enqueue_ingest", crash_on_third)
    members = {"s.asf": ASF} | {f"m{i}.amc": amc_bytes(i) for i in range(5)}
    with pytest.raises(RuntimeError, match="simulated crash"):
        upload(client, make_zip(members), filename="five.zip")
    assert _counts(app) == (0, 0)  # per-clip commits used to leave the first two behind
    assert _blob_files(settings) == set()  # the blobs this upload wrote were collected again


def test_blobs_of_a_zip_killed_before_its_commit_are_collected_by_gc(
    client, app, settings, monkeypatch, admin
):
    """A kill -9 gets no chance to clean up: the orphan blobs stay until a collection."""
    keep = upload(client, bvh_bytes(1)).json()
    monkeypatch.setattr(
        clip_service, "_collect_quietly", lambda *a, **k: None
    )  # killed: no cleanup

    def killed(*args, **kwargs):
        raise RuntimeError("killed")  # what a kill leaves: blobs stored, no commit

    monkeypatch.setattr(clip_service, "enqueue_ingest", killed)
    members = {"s.asf": ASF} | {f"m{i}.amc": amc_bytes(i) for i in range(4)}
    with pytest.raises(RuntimeError, match="killed"):
        upload(client, make_zip(members), filename="four.zip")
    monkeypatch.undo()
    assert _counts(app) == (1, 1)
    assert len(_blob_files(settings)) == 1 + 5  # the kept BVH, four AMCs and the ASF
    r = client.post("/v1/admin/blobs/gc", headers=admin)  # default grace: they are too young
    assert r.status_code == 200 and r.json()["deleted"] == 0 and r.json()["kept_young"] == 5
    r = client.post("/v1/admin/blobs/gc", params={"grace_s": 0}, headers=admin)
    assert r.status_code == 200, r.text
    assert r.json() == {
        "checked": 6,
        "deleted": 5,
        "bytes_freed": r.json()["bytes_freed"],
        "kept_young": 0,
    }
    assert r.json()["bytes_freed"] == len(ASF) + sum(len(amc_bytes(i)) for i in range(4))
    assert _blob_files(settings) == {keep["sha256"]}
    assert client.get(f"/v1/clips/{keep['id']}/file").content == bvh_bytes(1)
    assert client.post("/v1/admin/blobs/gc").status_code == 401


# ----------------------------------------------------------------------- item 6: collection
def test_deleting_clips_frees_their_blobs_but_keeps_shared_ones(client, settings):
    bvh = upload(client, bvh_bytes(2)).json()
    a = upload(client, amc_bytes(1), filename="a.amc", skeleton=ASF).json()
    b = upload(client, amc_bytes(2), filename="b.amc", skeleton=ASF).json()
    assert _blob_files(settings) == {bvh["sha256"], a["sha256"], b["sha256"], _sha(ASF)}
    assert client.delete(f"/v1/clips/{bvh['id']}").status_code == 204
    assert _blob_files(settings) == {a["sha256"], b["sha256"], _sha(ASF)}
    assert client.delete(f"/v1/clips/{a['id']}").status_code == 204
    assert _blob_files(settings) == {b["sha256"], _sha(ASF)}  # b still needs the ASF
    assert client.delete(f"/v1/clips/{b['id']}").status_code == 204
    assert _blob_files(settings) == set()
    again = upload(client, bvh_bytes(2))  # the same bytes again: a new clip, its blob restored
    assert again.status_code == 202 and again.json()["id"] != bvh["id"]
    assert client.get(f"/v1/clips/{again.json()['id']}/file").content == bvh_bytes(2)


def test_a_deleted_clip_whose_ingest_is_running_keeps_its_blob(client, app, settings):
    clip = upload(client, bvh_bytes(3)).json()
    with app.state.session_factory() as s, s.begin():
        s.execute(sa.update(Job).values(status="running", worker_id="w1"))
    assert client.delete(f"/v1/clips/{clip['id']}").status_code == 204
    assert _blob_files(settings) == {clip["sha256"]}  # the worker may be reading it
    with app.state.session_factory() as s, s.begin():
        s.execute(sa.update(Job).values(status="done"))
    with app.state.session_factory() as s:
        assert collect_blobs(s, app.state.blobs).n_deleted == 1
    assert _blob_files(settings) == set()


def test_a_collection_between_storing_the_blob_and_the_commit_does_not_lose_it(
    client, app, settings, monkeypatch
):
    """The race: the upload stores its blob, a collector finds it unreferenced and deletes it,
    then the upload commits. Its transaction checks the blobs under the lock and stores again."""
    blobs = app.state.blobs
    real_put = type(blobs).put_bytes
    collected = []

    def put_then_collect(self, data, **kwargs):
        out = real_put(self, data, **kwargs)
        if not collected:
            with app.state.session_factory() as s:
                collected.append(collect_blobs(s, self).n_deleted)
        return out

    monkeypatch.setattr(type(blobs), "put_bytes", put_then_collect)
    r = upload(client, amc_bytes(5), filename="a.amc", skeleton=ASF)
    assert r.status_code == 202
    assert collected == [1]  # the collector did delete the freshly stored blob
    monkeypatch.undo()
    assert client.get(f"/v1/clips/{r.json()['id']}/file").content == amc_bytes(5)
    assert _blob_files(settings) == {_sha(amc_bytes(5)), _sha(ASF)}


def test_the_collector_waits_for_an_upload_transaction_holding_the_blob_lock(app):
    """A collector started while an upload's transaction (shared lock) is open waits for its
    commit, then sees the new reference and keeps the blob."""
    blobs = app.state.blobs
    data = bvh_bytes(9)
    sha, size = blobs.put_bytes(data)
    result = []
    with app.state.session_factory() as upload_session, begin_write(upload_session):
        lock_blobs(upload_session, exclusive=False)
        ClipRepository(upload_session).add(
            name="x", format="bvh", sha256=sha, size_bytes=size, now=clip_service.utcnow()
        )
        upload_session.flush()

        def run_collector():
            with app.state.session_factory() as s:
                result.append(collect_blobs(s, blobs))

        collector = threading.Thread(target=run_collector)
        collector.start()
        time.sleep(0.5)
        assert collector.is_alive() and result == []  # blocked on the lock
    collector.join(timeout=30)
    assert result and result[0].n_deleted == 0 and blobs.exists(sha)


# ----------------------------------------------------------- item 12: AMC with another ASF
def test_an_amc_sent_with_another_asf_while_queued_is_409_naming_the_clip(client, app, settings):
    first = upload(client, amc_bytes(7), filename="k.amc", skeleton=ASF)
    assert first.status_code == 202
    clip = first.json()
    same = upload(client, amc_bytes(7), filename="k.amc", skeleton=ASF)
    assert same.status_code == 200 and same.json()["duplicate"] is True
    for status in ("queued", "processing"):
        with app.state.session_factory() as s, s.begin():
            s.execute(sa.update(Clip).values(status=status))
        r = upload(client, amc_bytes(7), filename="k.amc", skeleton=ASF2)
        assert r.status_code == 409, r.text
        detail = r.json()["detail"]
        assert clip["id"] in detail and _sha(ASF) in detail and status in detail
    assert _counts(app) == (1, 1)  # no second clip, no second job
    with app.state.session_factory() as s:
        assert s.scalar(sa.select(Clip.skeleton_sha256)) == _sha(ASF)
    assert _blob_files(settings) == {clip["sha256"], _sha(ASF)}  # ASF2 not left behind


def test_a_zip_with_one_conflicting_amc_is_refused_whole(client, app, settings):
    upload(client, amc_bytes(8), filename="k.amc", skeleton=ASF)
    before = (_counts(app), _blob_files(settings))
    members = {"s.asf": ASF2, "new.amc": amc_bytes(20), "k.amc": amc_bytes(8)}
    r = upload(client, make_zip(members), filename="mixed.zip")
    assert r.status_code == 409 and "'k'" in r.json()["detail"]
    assert (_counts(app), _blob_files(settings)) == before


def test_a_failed_amc_in_a_zip_is_retried_with_the_zips_asf(client, app):
    """The retry rule for a failed AMC holds inside a zip too (same clip, queued again)."""
    first = upload(client, amc_bytes(9), filename="k.amc", skeleton=ASF).json()
    with app.state.session_factory() as s, s.begin():
        s.execute(sa.update(Clip).values(status="failed", error="wrong skeleton"))
        s.execute(sa.update(Job).values(status="failed"))
    r = upload(client, make_zip({"s.asf": ASF2, "k.amc": amc_bytes(9)}), filename="fix.zip")
    assert r.status_code == 202
    (item,) = r.json()["items"]
    assert item["id"] == first["id"] and item["status"] == "queued" and not item["duplicate"]
    with app.state.session_factory() as s:
        assert s.scalar(sa.select(Clip.skeleton_sha256)) == _sha(ASF2)
