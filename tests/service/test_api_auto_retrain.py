"""The auto-retrain policy seen through the API: labels changed with PATCH, jobs listed, races."""

from __future__ import annotations

import numpy as np

from service.db.base import utcnow
from tests.harness import wait_for
from tests.service.helpers import bvh_bytes, make_ready, upload
from worker.retrain_policy import check_retrain_policy

#: Real seconds: the API stamps changes with the real time, so the looks use it too.
DEBOUNCE_S = 3.0


def _look(app, settings):
    """One look at the policy, now."""
    policy = settings.model_copy(
        update={"auto_retrain": True, "auto_retrain_debounce_s": DEBOUNCE_S}
    )
    return check_retrain_policy(app.state.session_factory, policy, now=utcnow())


def _queued(app, settings):
    """Look until the debounce has passed and a training is queued; return the decision."""
    return wait_for(
        lambda: (d := _look(app, settings)).outcome == "queued" and d,
        timeout_s=10 * DEBOUNCE_S,
        what="an automatic training queued once the library is quiet",
    )


def _train_jobs(client):
    return client.get("/v1/jobs", params={"kind": "train"}).json()["items"]


def test_relabels_through_the_api_queue_one_automatic_training_at_a_time(
    client, app, settings, admin
):
    rng = np.random.default_rng(3)
    ids = []
    for i, label in enumerate(["walk"] * 5 + ["run"] * 5 + [None] * 2):
        clip = upload(client, bvh_bytes(700 + i), **({"label": label} if label else {})).json()
        make_ready(app, clip["id"], rng.random(1683))
        ids.append(clip["id"])
    assert _look(app, settings).outcome == "debounce"  # the clips just became ready

    first = _queued(app, settings)
    [job] = _train_jobs(client)
    assert (job["id"], job["trigger"], job["status"]) == (first.job_id, "auto", "queued")
    assert job["reason"] == job["message"] == "auto: no model yet; 10 labeled clips in 2 labels"

    # The same partial unique index holds the admin's retrain back, and the policy waits too.
    r = client.post("/v1/admin/retrain", json={}, headers=admin)
    assert r.status_code == 409 and first.job_id in r.json()["detail"]
    assert _look(app, settings).outcome == "pending"

    # Cancelled, its model ends failed: it saw these labels, so no new training is queued.
    assert client.post(f"/v1/jobs/{first.job_id}/cancel", headers=admin).status_code == 200
    assert _look(app, settings).outcome == "up_to_date"

    r = client.patch(f"/v1/clips/{ids[-1]}", json={"label": "run"})
    assert r.status_code == 200
    r = client.patch(f"/v1/clips/{ids[-2]}", json={"name": "renamed"})  # no label change
    assert r.status_code == 200
    assert _look(app, settings).outcome == "debounce"
    second = _queued(app, settings)
    assert second.reason == f"auto: 1 labels changed since model {first.model_version}"
    assert [j["trigger"] for j in _train_jobs(client)] == ["auto", "auto"]

    # A clip deleted with its label is a change too (once the pending job has ended).
    assert client.post(f"/v1/jobs/{second.job_id}/cancel", headers=admin).status_code == 200
    assert client.delete(f"/v1/clips/{ids[0]}").status_code == 204
    third = _queued(app, settings)
    assert third.reason == f"auto: 1 labels changed since model {second.model_version}"
