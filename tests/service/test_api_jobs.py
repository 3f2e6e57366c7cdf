"""POST /v1/jobs/{id}/cancel: who may cancel, what a cancel changes, and what it refuses."""

from __future__ import annotations

import numpy as np
import pytest

from service.db.models import Clip, Job
from service.db.queue import JobQueue
from service.db.repositories import ModelRepository
from tests.service.helpers import bvh_bytes, make_ready, upload


def _labeled(client, app):
    rng = np.random.default_rng(5)
    for i, label in enumerate(["walk"] * 5 + ["run"] * 5):
        clip = upload(client, bvh_bytes(900 + i), label=label).json()
        make_ready(app, clip["id"], rng.random(1683))


def _ingest_job(app, clip_id: str) -> str:
    with app.state.session_factory() as session:
        clip = session.query(Clip).filter_by(public_id=clip_id).one()
        return session.query(Job).filter_by(clip_id=clip.id).one().public_id


def _clip(client, clip_id):
    return client.get(f"/v1/clips/{clip_id}").json()


def test_cancel_needs_the_admin_token(client, app):
    clip = upload(client, bvh_bytes(1)).json()
    job_id = _ingest_job(app, clip["id"])
    for headers in ({}, {"Authorization": "Bearer wrong-token-0123456789"}):
        r = client.post(f"/v1/jobs/{job_id}/cancel", headers=headers)
        assert r.status_code == 401 and r.headers["WWW-Authenticate"].startswith("Bearer")
    assert client.get(f"/v1/jobs/{job_id}").json()["status"] == "queued"


def test_cancel_a_queued_ingest_job_fails_its_clip_and_no_worker_claims_it(client, app, admin):
    clip = upload(client, bvh_bytes(2)).json()
    job_id = _ingest_job(app, clip["id"])
    r = client.post(f"/v1/jobs/{job_id}/cancel", headers=admin)
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["status"], body["error"], body["clip_id"]) == (
        "cancelled",
        "cancelled by an admin",
        clip["id"],
    )
    assert body["finished_at"] is not None
    assert client.get(f"/v1/jobs/{job_id}").json()["status"] == "cancelled"
    got = _clip(client, clip["id"])
    assert (got["status"], got["error"]) == ("failed", "cancelled by an admin")
    assert JobQueue(app.state.session_factory).claim("w1") is None


def test_cancel_a_queued_train_job_fails_its_model_and_allows_a_new_retrain(client, app, admin):
    _labeled(client, app)
    first = client.post("/v1/admin/retrain", json={"activate": "never"}, headers=admin).json()
    r = client.post(f"/v1/jobs/{first['job_id']}/cancel", headers=admin)
    assert r.status_code == 200 and r.json()["model_version"] == first["model_version"]
    with app.state.session_factory() as session:
        model = ModelRepository(session).get(first["model_version"])
        assert (model.status, model.error, model.active) == (
            "failed",
            "cancelled by an admin",
            False,
        )
    again = client.post("/v1/admin/retrain", json={"activate": "never"}, headers=admin)
    assert again.status_code == 202  # the cancelled job no longer blocks a retrain
    listed = client.get("/v1/jobs", params={"kind": "train"}).json()["items"]
    assert [(j["trigger"], j["reason"]) for j in listed] == [("admin", None)] * 2


def test_cancel_a_running_job_ends_it_and_fences_its_worker_out(client, app, admin):
    clip = upload(client, bvh_bytes(3)).json()
    job_id = _ingest_job(app, clip["id"])
    queue = JobQueue(app.state.session_factory)
    claimed = queue.claim("w1")
    assert claimed.public_id == job_id
    r = client.post(f"/v1/jobs/{job_id}/cancel", headers=admin)
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert queue.heartbeat(claimed) is False  # what the worker's next beat sees
    assert queue.progress(claimed, 0.5) is False
    written = []
    assert queue.complete(claimed, lambda session, now: written.append(1)) is False
    assert written == []
    job = client.get(f"/v1/jobs/{job_id}").json()
    assert (job["status"], job["error"]) == ("cancelled", "cancelled by an admin")
    assert _clip(client, clip["id"])["status"] == "failed"


def test_cancel_leaves_a_ready_clip_ready(client, app, admin):
    clip = upload(client, bvh_bytes(4)).json()
    job_id = _ingest_job(app, clip["id"])
    make_ready(app, clip["id"], np.random.default_rng(0).random(1683))  # an earlier run made it
    assert client.post(f"/v1/jobs/{job_id}/cancel", headers=admin).status_code == 200
    assert _clip(client, clip["id"])["status"] == "ready"


@pytest.mark.parametrize("end", ["done", "failed", "cancelled"])
def test_cancel_an_ended_job_is_409_and_changes_nothing(client, app, admin, end):
    clip = upload(client, bvh_bytes(5)).json()
    job_id = _ingest_job(app, clip["id"])
    queue = JobQueue(app.state.session_factory)
    claimed = queue.claim("w1")
    if end == "done":
        queue.complete(claimed)
    elif end == "failed":
        queue.fail(claimed, "walk.bvh:3: bad")
    else:
        client.post(f"/v1/jobs/{job_id}/cancel", headers=admin)
    before = client.get(f"/v1/jobs/{job_id}").json()
    r = client.post(f"/v1/jobs/{job_id}/cancel", headers=admin)
    assert r.status_code == 409
    assert r.json()["detail"] == (
        f"job {job_id} is already {end}: only a queued or running job can be cancelled"
    )
    assert client.get(f"/v1/jobs/{job_id}").json() == before


def test_cancel_an_unknown_job_is_404(client, admin):
    r = client.post("/v1/jobs/j_0000000000000000/cancel", headers=admin)
    assert r.status_code == 404 and "j_0000000000000000" in r.json()["detail"]
