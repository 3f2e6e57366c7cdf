"""Issue 10 item 1: one clip with absurd values must never break anyone else's search.

Two ways a poisoned vector reaches the service: a crafted file ingested by the worker today
(a real or synthetic BVH with one root coordinate of one frame set to 1e25, 1e160 or 1e300), and a
features row written by an older version (inserted straight into the database). Either way every
other clip stays searchable, learned and Euclidean, by clip and by upload; the poisoned clip ends
``failed`` with a reason, and ``/metrics`` counts it.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from service.core.db.repositories import CatalogRepository
from tests.service.helpers import N_FEATURES, bvh_bytes, install_model, make_ready, upload
from tests.service.poison import dev_bvh, poison_bvh, synth_bvh
from worker.jobs import ingest
from worker.loop import Worker

POISON_VALUES = ("1e25", "1e160", "1e300")


def _work(app, settings) -> None:
    worker = Worker(settings, app.state.session_factory, "w1", handlers={"ingest": ingest.HANDLER})
    while worker.run_once():
        pass


def _catalog(app) -> int:
    with app.state.session_factory() as s:
        return CatalogRepository(s).version()


def _excluded_metric(client) -> float:
    text = client.get("/metrics").text
    match = re.search(r"^kinemetric_index_excluded_clips_total (\S+)$", text, re.M)
    assert match, text
    return float(match.group(1))


def _search_upload(client, data: bytes, **fields):
    files = {"file": ("query.bvh", data, "application/octet-stream")}
    return client.post("/v1/search/upload", files=files, data=fields)


def _assert_everyone_else_is_served(client, good_ids, bad_id, query: bytes) -> None:
    """Search by clip and by upload, both metrics: 200, and the bad clip in no answer."""
    for metric in ("learned", "euclidean"):
        for cid in good_ids:
            r = client.post("/v1/search", json={"clip_id": cid, "k": 50, "metric": metric})
            assert r.status_code == 200, r.text
            hits = [h["clip_id"] for h in r.json()["results"]]
            assert bad_id not in hits and set(hits) == set(good_ids) - {cid}
            assert all(np.isfinite(h["distance"]) for h in r.json()["results"])
        r = _search_upload(client, query, k="50", metric=metric)
        assert r.status_code == 200, r.text
        assert {h["clip_id"] for h in r.json()["results"]} == set(good_ids)


@pytest.mark.parametrize("value", POISON_VALUES)
def test_a_bvh_with_an_absurd_root_coordinate_fails_and_search_still_answers(
    client, app, settings, value
):
    good = [upload(client, synth_bvh(seed=s).encode(), filename=f"walk{s}.bvh") for s in (1, 2, 3)]
    poisoned = poison_bvh(synth_bvh(seed=4), value)
    bad = upload(client, poisoned.encode(), filename="poisoned.bvh")
    assert all(r.status_code == 202 for r in (*good, bad))
    _work(app, settings)
    good_ids = [r.json()["id"] for r in good]
    bad_id = bad.json()["id"]
    for cid in good_ids:
        assert client.get(f"/v1/clips/{cid}").json()["status"] == "ready"
    clip = client.get(f"/v1/clips/{bad_id}").json()
    assert clip["status"] == "failed"
    assert clip["error"].startswith("poisoned") and re.search(
        r"finite|float32|range|absurd|magnitude", clip["error"]
    ), clip["error"]
    query = synth_bvh(seed=5).encode()
    _assert_everyone_else_is_served(client, good_ids, bad_id, query)
    rng = np.random.default_rng(0)
    install_model(app, rng.standard_normal((3, N_FEATURES)), rng.random(N_FEATURES))
    _assert_everyone_else_is_served(client, good_ids, bad_id, query)
    # The poisoned file as a query is refused with a reason, not a 500.
    r = _search_upload(client, poisoned.encode())
    assert r.status_code == 422, r.text
    assert re.search(r"finite|float32|range|absurd|magnitude", r.json()["detail"])
    r = client.post("/v1/search", json={"clip_id": bad_id})
    assert r.status_code == 409 and "failed" in r.json()["detail"]


def test_a_real_dev_bvh_with_a_root_coordinate_of_1e25_fails(client, app, settings, mocap_dev):
    real = dev_bvh(mocap_dev)
    good = [
        upload(client, synth_bvh(seed=s).encode(), filename=f"walk{s}.bvh").json()["id"]
        for s in (1, 2)
    ]
    good.append(upload(client, real.encode(), filename="bow.bvh").json()["id"])
    bad_id = upload(client, poison_bvh(real, "1e25").encode(), filename="bow_1e25.bvh").json()["id"]
    _work(app, settings)
    clip = client.get(f"/v1/clips/{bad_id}").json()
    assert clip["status"] == "failed", clip
    assert clip["error"].startswith("bow_1e25")
    _assert_everyone_else_is_served(client, good, bad_id, synth_bvh(seed=5).encode())


def _bad_vgpd(kind: str) -> np.ndarray:
    vgpd = np.random.default_rng(11).random(N_FEATURES)
    if kind == "beyond_float32":  # what a root coordinate of 1e25 gives: finite in float64
        vgpd[17] = 4.76e43
    elif kind == "inf":  # 1e160 and above
        vgpd[17] = np.inf
    elif kind == "nan":
        vgpd[17] = np.nan
    elif kind == "huge_norm":  # every value is a float32, but |x|^2 overflows float32
        vgpd[:] = 1e18
    return vgpd


@pytest.mark.parametrize("kind", ["beyond_float32", "inf", "nan", "huge_norm"])
def test_a_bad_vector_written_by_an_older_version_is_left_out_and_failed(
    client, app, ready_clips, kind
):
    ids, _vgpd, _labels = ready_clips
    bad_id = upload(client, bvh_bytes(900), filename="old.bvh").json()["id"]
    make_ready(app, bad_id, _bad_vgpd(kind))  # as an older version stored it: ready
    before = _catalog(app)
    query = synth_bvh(seed=5).encode()
    _assert_everyone_else_is_served(client, ids, bad_id, query)
    clip = client.get(f"/v1/clips/{bad_id}").json()
    assert clip["status"] == "failed"
    assert clip["error"].startswith("old: left out of search: its stored vgpd@1 vector"), clip[
        "error"
    ]
    assert "feature" in clip["error"]
    assert _catalog(app) == before + 1  # one bump, so every replica drops it
    assert _excluded_metric(client) == 1.0
    # Once failed it is no longer read: a new model's index does not count it again.
    rng = np.random.default_rng(1)
    install_model(app, rng.standard_normal((3, N_FEATURES)), rng.random(N_FEATURES))
    _assert_everyone_else_is_served(client, ids, bad_id, query)
    assert _excluded_metric(client) == 1.0


def test_a_vector_whose_embedding_overflows_is_left_out_under_that_model(client, app, ready_clips):
    ids, _vgpd, _labels = ready_clips
    bad_id = upload(client, bvh_bytes(901), filename="loud.bvh").json()["id"]
    make_ready(app, bad_id, np.full(N_FEATURES, 1e15))  # fine raw (|x|^2 = 1.7e33) ...
    version = install_model(app, np.full((3, N_FEATURES), 1e5), np.ones(N_FEATURES))
    _assert_everyone_else_is_served(client, ids, bad_id, synth_bvh(seed=5).encode())
    clip = client.get(f"/v1/clips/{bad_id}").json()  # ... but 1.7e23 per embedded coordinate
    assert clip["status"] == "failed"
    assert f"its embedding under model {version} cannot be indexed" in clip["error"]


def test_a_second_replica_does_not_fail_the_clip_twice(client, app, settings, ready_clips):
    from service.api.app import create_app

    ids, _vgpd, _labels = ready_clips
    bad_id = upload(client, bvh_bytes(902), filename="old.bvh").json()["id"]
    make_ready(app, bad_id, _bad_vgpd("inf"))
    other = create_app(settings)
    first = other.state.index.current()  # replica 2 builds first and fails the clip
    assert bad_id not in first and set(first.names) == set(ids)
    version = _catalog(app)
    _assert_everyone_else_is_served(client, ids, bad_id, synth_bvh(seed=5).encode())
    assert _catalog(app) == version  # replica 1 read it failed already: nothing to write
    other.state.engine.dispose()


def test_a_clip_reingested_meanwhile_is_not_failed(app, client, ready_clips, monkeypatch):
    """The failing write rechecks that the stored vector is still the one judged."""
    import service.core.index

    ids, vgpd, _labels = ready_clips
    bad_id = upload(client, bvh_bytes(903), filename="fixed.bvh").json()["id"]
    make_ready(app, bad_id, _bad_vgpd("beyond_float32"))
    settle = service.core.index.SearchIndex._settle_left_out

    def reingest_first(self, snapshot, left_out):
        make_ready(app, bad_id, vgpd[0] + 0.5)  # a corrected copy lands in between
        settle(self, snapshot, left_out)

    monkeypatch.setattr(service.core.index.SearchIndex, "_settle_left_out", reingest_first)
    r = client.post("/v1/search", json={"clip_id": ids[0], "k": 50})
    assert r.status_code == 200
    assert client.get(f"/v1/clips/{bad_id}").json()["status"] == "ready"
    monkeypatch.setattr(service.core.index.SearchIndex, "_settle_left_out", settle)
    r = client.post("/v1/search", json={"clip_id": ids[0], "k": 50})
    assert bad_id in {h["clip_id"] for h in r.json()["results"]}


def test_running_out_of_memory_on_the_upload_routes_is_413(client, ready_clips, monkeypatch):
    """Issue 10 item 2: /v1/search/upload answered 500 after 35 s on a MemoryError."""
    import kinemetric.pipeline

    def too_big(*args, **kwargs):
        raise MemoryError("Unable to allocate 5.02 GiB for an array")

    monkeypatch.setattr(kinemetric.pipeline, "extract_features", too_big)
    monkeypatch.setattr(kinemetric.pipeline, "canonical_positions", too_big)
    query = synth_bvh(seed=5).encode()
    r = _search_upload(client, query)
    assert r.status_code == 413 and "ran out of memory" in r.json()["detail"], r.text
    files = {"file": ("query.bvh", query, "application/octet-stream")}
    r = client.post("/v1/skeleton", files=files)
    assert r.status_code == 413 and "ran out of memory" in r.json()["detail"], r.text
