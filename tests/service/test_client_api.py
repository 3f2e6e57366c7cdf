"""``kinemetric.client.Client`` against the real app: the whole session, and ``GET /v1/jobs``."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from kinemetric.client import Client, ClientError
from kinemetric.synth import generate
from tests.service.helpers import ADMIN_TOKEN
from worker.loop import Worker

KINDS = ("walk", "squat", "wave", "jump")


def _drain(app, settings) -> int:
    worker = Worker(settings, session_factory=app.state.session_factory)
    n = 0
    while worker.run_once():
        n += 1
    return n


@pytest.fixture
def km(app):
    with TestClient(app) as http:
        yield Client("", admin_token=ADMIN_TOKEN, http=http, retries=0)


def test_upload_retrain_search_through_the_client(app, settings, km, tmp_path):
    ids: dict[str, str] = {}
    for kind in KINDS:
        for seed in range(3):
            path = tmp_path / f"{kind}_{seed}.bvh"
            path.write_text(generate(kind, seed=seed, n_frames=40).to_bvh())
            clip = km.upload(path, label=kind)
            assert clip["status"] == "queued" and clip["label"] == kind
            ids[clip["id"]] = kind
    again = km.upload(tmp_path / "walk_0.bvh", label="walk")
    assert again["duplicate"] is True
    assert km.health()["status"] == "ok"
    _drain(app, settings)
    final = km.wait_for_clips(list(ids), poll_s=0.0)
    assert {c["status"] for c in final.values()} == {"ready"}
    assert {c["id"] for c in km.clips(label="squat")} == {i for i, k in ids.items() if k == "squat"}

    query = next(i for i, k in ids.items() if k == "wave")
    answer = km.search(query, k=3, metric="euclidean")
    assert answer["model_version"] is None and len(answer["results"]) == 3
    by_file = km.search_by_file(tmp_path / "wave_1.bvh", k=2, label="wave")
    assert {h["label"] for h in by_file["results"]} == {"wave"}
    by_name = km.search_by_name("wave_0", k=3, metric="euclidean")
    assert by_name["query"]["clip_name"] == "wave_0" and len(by_name["results"]) == 3
    waves = [i for i, k in ids.items() if k == "wave"]
    walk = next(i for i, k in ids.items() if k == "walk")
    like = km.search_like(waves[:2], [walk], k=2, metric="euclidean")
    assert like["query"] == {"positive": waves[:2], "negative": [walk]}
    assert not {h["clip_id"] for h in like["results"]} & {*waves[:2], walk}
    assert {c["label"]: c["n_ready"] for c in km.labels()} == dict.fromkeys(KINDS, 3)

    queued = km.retrain(activate="always")
    assert queued["model_version"] == 1
    _drain(app, settings)
    seen = []
    job = km.wait_for_job(queued["job_id"], progress=lambda j: seen.append(j["status"]))
    assert job["status"] == "done" and job["model_version"] == 1 and seen == ["done"]
    assert [m["version"] for m in km.models()] == [1]
    assert km.active_model()["version"] == 1
    learned = km.search(query, k=2)
    assert (learned["metric"], learned["model_version"]) == ("learned", 1)

    trains = km.jobs(kind="train")
    assert [j["id"] for j in trains] == [queued["job_id"]]
    ingests = km.jobs(kind="ingest", status="done", limit=5)
    assert len(ingests) == 5 and all(j["clip_id"] in ids for j in ingests)
    everything = km.jobs(limit=1000)
    assert everything[0]["id"] == queued["job_id"]  # newest first
    assert len(everything) == len(ids) + 1


def test_client_errors_carry_the_service_detail(km):
    with pytest.raises(ClientError) as info:
        km.search("c_nope")
    assert info.value.status == 404 and "c_nope" in info.value.detail
    with pytest.raises(ClientError) as info:
        km.upload(("notes.txt", b"not a motion file at all, sorry\n" * 3))
    assert info.value.status == 415
    with pytest.raises(ClientError) as info:
        km.jobs(kind="dance")
    assert info.value.status == 422 and "kind: must be one of" in info.value.detail
    assert km.active_model() is None
    tokenless = Client("", http=km._http, retries=0)
    with pytest.raises(ClientError) as info:
        tokenless.retrain()
    assert info.value.status == 401 and "Bearer" in info.value.detail


def test_the_client_sends_filters_pages_and_batches(app, settings, km, tmp_path):
    ids: dict[str, str] = {}
    for kind in ("walk", "wave"):
        for seed in range(3):
            path = tmp_path / f"{kind}_{seed}.bvh"
            path.write_text(generate(kind, seed=seed, n_frames=40).to_bvh())
            ids[km.upload(path, label=kind)["id"]] = kind
    _drain(app, settings)
    km.wait_for_clips(list(ids), poll_s=0.0)
    query = next(iter(ids))
    waves = {i for i, k in ids.items() if k == "wave"}
    answer = km.search(query, k=2, filter={"labels": ["wave"]})
    assert {h["clip_id"] for h in answer["results"]} <= waves and answer["offset"] == 0
    page2 = km.search(query, k=2, filter={"labels": ["wave"]}, cursor=answer["next_cursor"])
    assert page2["offset"] == 2 and len(page2["results"]) == 1
    assert km.search(query, k=2, filter={"labels": ["wave"]}, offset=2) == page2
    by_file = km.search_by_file(tmp_path / "walk_1.bvh", k=5, filter={"labels": ["wave"]})
    assert {h["clip_id"] for h in by_file["results"]} == waves
    batch = km.search_batch([{"clip_id": c, "k": 2} for c in ids])
    assert [a["query"]["clip_id"] for a in batch["answers"]] == list(ids)
    assert batch["answers"][0] == km.search(query, k=2)
    with pytest.raises(ClientError) as info:
        km.search(query, filter={"labels": ["wve"]})
    assert info.value.status == 422 and "closest labels: 'wave'" in info.value.detail
