"""Crashes of real processes: SIGKILL of the worker (mid-ingest, mid-training) and of the API.

Each test runs the service as separate processes (``uvicorn service.api.app:app`` or ``kinemetric
serve``, ``python -m worker``) with a 3 s lease, kills one with SIGKILL at a moment read from the
database (the job row says ``running``, the clip ``processing``, the training's progress has
moved), restarts it and checks what must survive any crash:

- every clip the client got a 202 for ends ``ready`` or ``failed``, none stays queued or
  processing (the expired lease is reclaimed), no job is left queued or running;
- no clip is duplicated, and the server lists exactly the accepted clips;
- SQLite passes ``PRAGMA integrity_check``;
- every final-named blob's SHA-256 equals its name, other files are the store's temporaries,
  and every clip's file is served with the bytes it was uploaded with;
- the active model keeps serving while a new training is killed and run again.
"""

from __future__ import annotations

import hashlib
import re
import sqlite3
import threading
import time
from pathlib import Path

import httpx
import pytest
import sqlalchemy as sa

from kinemetric.client import Client, ClientError
from service.core.db.engine import make_engine
from service.core.modelstore import ModelStore
from tests.harness import Deployment, synthetic_clip, upload_new, wait_for

LEASE_S = 3.0
BLOB_NAME = re.compile(r"[0-9a-f]{64}")

pytestmark = pytest.mark.slow


def rows(url: str, sql: str, **params) -> list[tuple]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return [tuple(r) for r in conn.execute(sa.text(sql), params).all()]
    finally:
        engine.dispose()


def job_of(url: str, clip_id: str) -> tuple:
    (row,) = rows(
        url,
        "SELECT j.status, j.worker_id, j.attempts, c.status FROM job j "
        "JOIN clip c ON c.id = j.clip_id WHERE c.public_id = :c",
        c=clip_id,
    )
    return row


def settled(url: str, accepted: list[str]) -> bool:
    statuses = dict(rows(url, "SELECT public_id, status FROM clip WHERE deleted_at IS NULL"))
    return all(statuses.get(c) in ("ready", "failed") for c in accepted)


def check_invariants(d: Deployment, accepted: list[str]) -> None:
    """What must hold after any crash and restart (see the module docstring)."""
    url = d.database_url
    clips = rows(url, "SELECT public_id, status, sha256 FROM clip WHERE deleted_at IS NULL")
    by_id = {c[0]: c for c in clips}
    assert len(set(accepted)) == len(accepted), "one id answered 202 twice"
    assert sorted(by_id) == sorted(accepted), "clips without a 202, or 202s without a clip"
    stuck = {c: by_id[c][1] for c in accepted if by_id[c][1] not in ("ready", "failed")}
    assert not stuck, f"clips left unfinished: {stuck}"
    shas = [c[2] for c in clips]
    assert len(set(shas)) == len(shas), "the same bytes are stored as two live clips"
    pending = rows(
        url, "SELECT public_id, kind, status FROM job WHERE status IN ('queued', 'running')"
    )
    assert pending == [], f"jobs left pending: {pending}"
    ready_without = rows(
        url,
        "SELECT c.public_id FROM clip c LEFT JOIN clip_features f ON f.clip_id = c.id "
        "WHERE c.status = 'ready' AND f.clip_id IS NULL",
    )
    assert ready_without == []
    if url.startswith("sqlite"):
        path = sa.engine.make_url(url).database
        assert path is not None
        conn = sqlite3.connect(path)
        try:
            assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        finally:
            conn.close()
    scan_blobs(d.data_dir / "blobs", {c[2] for c in clips})
    with d.client() as client:
        assert sorted(c["id"] for c in client.clips(page_size=1000)) == sorted(accepted)
        for clip_id, _status, sha in clips:
            assert hashlib.sha256(client.download(clip_id)).hexdigest() == sha


def scan_blobs(blob_dir: Path, clip_shas: set[str]) -> None:
    """Every final-named blob holds the content its name says; anything else is a temporary."""
    finals = set()
    for path in blob_dir.rglob("*"):
        if path.is_dir():
            assert path.parent == blob_dir and re.fullmatch(r"[0-9a-f]{2}", path.name), path
            continue
        if path.parent != blob_dir and BLOB_NAME.fullmatch(path.name):
            assert path.parent.name == path.name[:2], path
            digest = hashlib.sha256(path.read_bytes()).hexdigest()
            assert digest == path.name, f"partial or wrong content under a final name: {path}"
            finals.add(path.name)
        else:  # only the store's temporaries, at its root, which nothing serves
            assert path.parent == blob_dir and path.name.startswith(".incoming-"), path
    assert clip_shas <= finals, f"clips without their blob: {clip_shas - finals}"


def upload_small(client: Client, first: int, n: int, accepted: list[str]) -> None:
    for i in range(first, first + n):
        accepted.append(upload_new(client, *synthetic_clip(i)))


# --------------------------------------------------------------------------------- worker kills
def test_worker_killed_mid_ingest_the_lease_expires_and_the_clip_ends_once(
    database_url, deployments, big_bvh
):
    d = deployments(database_url, lease_s=LEASE_S)
    d.start_api()
    accepted: list[str] = []
    with d.client(timeout_s=120) as client:
        upload_small(client, 0, 4, accepted)
        big = upload_new(client, "long_walk.bvh", big_bvh, "walk")
        accepted.append(big)

        first = d.start_worker("w-first")
        wait_for(
            lambda: job_of(database_url, big)[::3] == ("running", "processing"),
            timeout_s=120,
            what="the long clip's ingest to run",
        )
        first.kill()
        status, holder, attempts, clip_status = job_of(database_url, big)
        assert (status, holder, attempts, clip_status) == ("running", "w-first", 1, "processing")

        upload_small(client, 100, 2, accepted)  # accepted while no worker runs
        d.start_worker("w-second")
        wait_for(
            lambda: settled(database_url, accepted),
            timeout_s=120,
            what="every clip to settle",
            interval_s=0.3,
        )

    status, holder, attempts, clip_status = job_of(database_url, big)
    assert (status, holder, attempts, clip_status) == ("done", "w-second", 2, "ready")
    (n_features,) = rows(
        database_url,
        "SELECT count(*) FROM clip_features f JOIN clip c ON c.id = f.clip_id "
        "WHERE c.public_id = :c",
        c=big,
    )[0]
    assert n_features == 1
    check_invariants(d, accepted)


def test_worker_killed_mid_training_the_active_model_serves_until_a_new_one_is_done(
    deployments, dev_manifest, tmp_path
):
    database_url = f"sqlite:///{tmp_path / 'train.db'}"  # Postgres: the ingest kill above
    d = deployments(database_url, lease_s=LEASE_S)
    d.start_api()
    labels = sorted({r["label"] for r in dev_manifest if r["format"] == "bvh"})[:6]
    picked = [r for lab in labels for r in [x for x in dev_manifest if x["label"] == lab][:7]]
    accepted: list[str] = []
    searches: list[tuple[float, int, int | None]] = []
    stop = threading.Event()
    with d.client(timeout_s=120) as client:
        for row in picked:
            data = Path(row["path"]).read_bytes()
            accepted.append(upload_new(client, Path(row["path"]).name, data, row["label"]))
        worker = d.start_worker("w-first")
        wait_for(
            lambda: settled(database_url, accepted),
            timeout_s=120,
            what="the clips to be ingested",
            interval_s=0.3,
        )

        def train() -> tuple[str, int]:
            queued = client.retrain(activate="always")
            return queued["job_id"], queued["model_version"]

        job = client.job
        job1, v1 = train()
        wait_for(
            lambda: job(job1)["status"] == "done", timeout_s=120, what="model 1", interval_s=0.3
        )
        assert client.active_model()["version"] == v1

        def searcher() -> None:
            with d.client() as c:
                while not stop.is_set():
                    try:
                        version, status = c.search(accepted[0], k=5)["model_version"], 200
                    except ClientError as exc:
                        version, status = None, exc.status or 0
                    searches.append((time.time(), status, version))
                    time.sleep(0.02)

        thread = threading.Thread(target=searcher)
        thread.start()
        try:
            job2, v2 = train()
            wait_for(
                lambda: job(job2)["status"] == "running" and 0.1 <= job(job2)["progress"] < 0.9,
                timeout_s=120,
                what="training 2 to be midway",
                interval_s=0.05,
            )
            worker.kill()
            killed_at = time.time()
            assert job(job2)["status"] == "running"
            d.start_worker("w-second")
            # The reclaimed training has used its only attempt: it ends failed, never active.
            wait_for(
                lambda: job(job2)["status"] == "failed",
                timeout_s=120,
                what="training 2 to be given up",
            )
            model2 = next(m for m in client.models() if m["version"] == v2)
            assert model2["status"] == "failed" and not model2["active"]
            assert "lease expired" in model2["error"]
            assert client.active_model()["version"] == v1

            job3, v3 = train()  # run again
            wait_for(
                lambda: job(job3)["status"] in ("done", "failed"),
                timeout_s=120,
                what="model 3",
                interval_s=0.3,
            )
            assert job(job3)["status"] == "done"
            done_at = time.time()
            wait_for(
                lambda: searches and searches[-1][2] == v3,
                timeout_s=30,
                what="a search answered under model 3",
            )
        finally:
            stop.set()
            thread.join(timeout=60)

    assert searches and all(status == 200 for _t, status, _v in searches)
    before = [v for t, _s, v in searches if t < done_at - 0.5]
    assert before and set(before) <= {v1, v3}
    assert any(t > killed_at and v == v1 for t, _s, v in searches)  # served through the crash
    assert v2 not in {v for _t, _s, v in searches}
    versions = [v for _t, _s, v in searches]
    assert versions == sorted(versions)  # never back to an older model
    assert versions[-1] == v3
    store = ModelStore(d.data_dir / "models")
    for path in (d.data_dir / "models").iterdir():
        if re.fullmatch(r"[0-9]+\.npz", path.name):
            store.load(path)  # a final name is always a whole model file
        else:
            assert path.name.startswith("."), path  # the store's temporaries
    assert store.exists(v1) and store.exists(v3)
    check_invariants(d, accepted)


# ------------------------------------------------------------------------------------ API kill
def test_api_killed_mid_upload_and_mid_ingest_loses_nothing_it_accepted(
    deployments, tmp_path, big_bvh
):
    url = f"sqlite:///{tmp_path / 'crash.db'}"
    d = deployments(url, lease_s=LEASE_S, embedded_worker=True)  # kinemetric serve, one process
    api = d.start_api(command="serve")
    accepted: list[str] = []
    slow_name, slow_data, _ = synthetic_clip(500)
    slow_data = slow_data * 3  # same motion, other bytes: never uploaded whole
    sent = threading.Event()
    outcome: list[object] = []

    def slow_body():
        boundary = "crashboundary"
        yield (
            f'--{boundary}\r\nContent-Disposition: form-data; name="file"; '
            f'filename="{slow_name}"\r\nContent-Type: application/octet-stream\r\n\r\n'
        ).encode()
        step = max(len(slow_data) // 300, 1)
        for i in range(0, len(slow_data), step):
            yield slow_data[i : i + step]
            if i >= 10 * step:  # well begun, and 25 s from its end
                sent.set()
            time.sleep(0.1)
        yield f"\r\n--{boundary}--\r\n".encode()

    def slow_upload() -> None:
        try:
            r = httpx.post(
                f"{d.base_url}/v1/clips",
                content=slow_body(),
                headers={"Content-Type": "multipart/form-data; boundary=crashboundary"},
                timeout=120,
            )
            outcome.append(r.status_code)
        except httpx.TransportError as exc:
            outcome.append(exc)

    with d.client(timeout_s=120) as client:
        upload_small(client, 200, 3, accepted)
        wait_for(
            lambda: settled(url, accepted), timeout_s=120, what="the first clips", interval_s=0.2
        )
        thread = threading.Thread(target=slow_upload)
        thread.start()
        try:
            assert sent.wait(60), "the slow upload did not get going"
            big = upload_new(client, "long_walk.bvh", big_bvh, "walk")
            accepted.append(big)
            wait_for(
                lambda: job_of(url, big)[::3] == ("running", "processing"),
                timeout_s=120,
                what="the long clip's ingest",
            )
            assert thread.is_alive()  # the slow upload is still being sent
            api.kill()
        finally:
            thread.join(timeout=60)
        assert len(outcome) == 1 and isinstance(outcome[0], httpx.TransportError), outcome
        assert job_of(url, big)[0] == "running"  # the dead process's job, lease still held

        d.start_api(command="serve")
        wait_for(
            lambda: settled(url, accepted),
            timeout_s=120,
            what="every accepted clip to settle",
            interval_s=0.3,
        )
    assert job_of(url, big)[::3] == ("done", "ready")
    assert job_of(url, big)[2] == 2
    slow_sha = hashlib.sha256(slow_data).hexdigest()
    assert rows(url, "SELECT count(*) FROM clip WHERE sha256 = :s", s=slow_sha) == [(0,)]
    assert not (d.data_dir / "blobs" / slow_sha[:2] / slow_sha).exists()
    check_invariants(d, accepted)
