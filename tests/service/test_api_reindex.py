"""``POST /v1/admin/reindex`` and the descriptors the API shows (models, clips, jobs, search)."""

from __future__ import annotations

import numpy as np
import sqlalchemy as sa

from kinemetric.features.descriptor import DEFAULT_DESCRIPTOR, get_descriptor
from kinemetric.synth import generate
from service.core.db.base import utcnow
from service.core.db.queue import enqueue_training
from service.core.db.repositories import CatalogRepository, ClipRepository
from tests.service.helpers import install_model

NEW = get_descriptor(DEFAULT_DESCRIPTOR)


def test_reindex_needs_the_admin_token(client):
    assert client.post("/v1/admin/reindex").status_code == 401
    r = client.post("/v1/admin/reindex", headers={"Authorization": "Bearer wrong-token-000000"})
    assert r.status_code == 401


def test_reindex_is_queued_once_and_followed_as_a_job(client, admin, ready_clips, settings):
    r = client.post("/v1/admin/reindex", headers=admin)
    assert r.status_code == 202, r.text
    body = r.json()
    # every ready clip has its vgpd@1 vector: nothing to compute for the "vgpd" configuration
    assert body["descriptor"] == settings.descriptor == "vgpd@1" and body["clips"] == 0
    job = client.get(f"/v1/jobs/{body['job_id']}").json()
    assert job["kind"] == "reindex" and job["status"] == "queued"
    assert job["descriptor"] == "vgpd@1" and job["model_version"] is None

    again = client.post("/v1/admin/reindex", headers=admin)
    assert again.status_code == 409 and body["job_id"] in again.json()["detail"]
    retrain = client.post("/v1/admin/retrain", json={}, headers=admin)
    assert retrain.status_code == 409 and "reindex" in retrain.json()["detail"]


def test_reindex_counts_the_clips_to_compute_and_waits_for_a_training(
    app, client, admin, ready_clips
):
    app.state.settings.descriptor = NEW.key  # as if KINEMETRIC_DESCRIPTOR named the new one
    with app.state.session_factory() as session, session.begin():
        enqueue_training(session, now=utcnow(), descriptor="vgpd@1")
    r = client.post("/v1/admin/reindex", headers=admin)
    assert r.status_code == 409 and "training job" in r.json()["detail"]
    with app.state.session_factory() as session:
        train_id = session.scalar(sa.text("SELECT public_id FROM job WHERE kind = 'train'"))
    assert client.get(f"/v1/jobs/{train_id}").json()["descriptor"] == "vgpd@1"
    with app.state.session_factory() as session, session.begin():
        session.execute(sa.text("UPDATE job SET status = 'done' WHERE kind = 'train'"))
    r = client.post("/v1/admin/reindex", headers=admin)
    assert r.status_code == 202, r.text
    assert r.json() | {"job_id": None} == {
        "job_id": None,
        "descriptor": NEW.key,
        "clips": 6,
        "windows": 6,  # hand-made ready clips: no windows either (issue 16)
    }


def test_models_and_clips_say_which_descriptor(client, app, ready_clips):
    ids, _, _ = ready_clips
    rng = np.random.default_rng(1)
    version = install_model(app, rng.standard_normal((3, 1683)), rng.random(1683))
    models = client.get("/v1/models").json()["items"]
    assert [(m["version"], m["descriptor"]) for m in models] == [(version, "vgpd@1")]
    assert client.get("/v1/models/active").json()["descriptor"] == "vgpd@1"
    assert client.get(f"/v1/clips/{ids[0]}").json()["descriptors"] == ["vgpd@1"]
    assert all(c["descriptors"] is None for c in client.get("/v1/clips").json()["items"])
    body = client.post("/v1/search", json={"clip_id": ids[0], "k": 2}).json()
    assert body["descriptor"] == "vgpd@1" and body["model_version"] == version


def _give_new_vectors(app, public_ids, rng) -> dict[str, np.ndarray]:
    out = {}
    with app.state.session_factory() as session, session.begin():
        repo = ClipRepository(session)
        for pid in public_ids:
            clip = repo.get_by_public_id(pid)
            assert clip is not None, pid
            out[pid] = rng.random(NEW.n_features)
            repo.upsert_vector(clip.id, NEW.key, out[pid], now=utcnow())
        CatalogRepository(session).bump(now=utcnow())
    return out


def test_a_model_on_another_descriptor_searches_only_clips_that_have_its_vectors(
    client, app, ready_clips
):
    ids, vgpd, _ = ready_clips
    rng = np.random.default_rng(2)
    components, scale = rng.standard_normal((3, NEW.n_features)), rng.random(NEW.n_features)
    version = install_model(app, components, scale, descriptor=NEW.key)

    # No clip has a vector of the model's descriptor: the VGPD vectors are never fed to it.
    r = client.post("/v1/search", json={"clip_id": ids[0], "k": 3})
    assert r.status_code == 409
    assert f"no {NEW.key} vector" in r.json()["detail"]
    metrics = client.get("/metrics").text
    assert "kinemetric_index_size 0.0" in metrics
    assert "kinemetric_index_missing_vectors 6.0" in metrics
    assert f'kinemetric_index_descriptor{{descriptor="{NEW.key}"}} 1.0' in metrics

    vectors = _give_new_vectors(app, ids[:4], rng)
    body = client.post("/v1/search", json={"clip_id": ids[0], "k": 5}).json()
    assert body["model_version"] == version and body["descriptor"] == NEW.key
    emb = {p: (v * scale) @ components.T for p, v in vectors.items()}
    d = {p: float(np.linalg.norm(emb[p] - emb[ids[0]])) for p in ids[1:4]}
    want = sorted(d, key=lambda p: (d[p], p))
    assert [h["clip_id"] for h in body["results"]] == want  # the 2 clips without: left out
    np.testing.assert_allclose(
        [h["distance"] for h in body["results"]], [d[p] for p in want], rtol=1e-5
    )
    assert "kinemetric_index_missing_vectors 2.0" in client.get("/metrics").text

    # An uploaded query is extracted under the model's descriptor too.
    query = generate("walk", seed=3).to_bvh().encode()
    r = client.post(
        "/v1/search/upload",
        files={"file": ("query.bvh", query, "application/octet-stream")},
        data={"k": "4"},
    )
    assert r.status_code == 200, r.text
    from kinemetric.pipeline import FeatureConfig, extract_features

    q_vec = extract_features(query, format="bvh", config=FeatureConfig(descriptor=NEW.name))
    q = (q_vec.vector * scale) @ components.T
    d = {p: float(np.linalg.norm(emb[p] - q)) for p in ids[:4]}
    want = sorted(d, key=lambda p: (d[p], p))
    assert [h["clip_id"] for h in r.json()["results"]] == want
    np.testing.assert_allclose(
        [h["distance"] for h in r.json()["results"]], [d[p] for p in want], rtol=1e-4
    )


def test_a_retrain_without_vectors_of_the_configured_descriptor_points_to_the_reindex(
    app, client, admin, ready_clips
):
    app.state.settings.descriptor = NEW.key  # the clips hold vgpd@1 vectors only
    r = client.post("/v1/admin/retrain", json={}, headers=admin)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert f"with a {NEW.key} vector" in detail and "6 ready clips have none" in detail
    assert "POST /v1/admin/reindex" in detail


def test_reindex_refuses_a_descriptor_it_cannot_compute(client, admin, ready_clips):
    r = client.post("/v1/admin/reindex", json={"descriptor": "fancy"}, headers=admin)
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert "unknown descriptor 'fancy'" in detail and "motion, vgpd" in detail
    r = client.post("/v1/admin/reindex", json={"descriptor": "motion@2"}, headers=admin)
    assert r.status_code == 422 and f"computes {NEW.key} only" in r.json()["detail"]
    r = client.post("/v1/admin/reindex", json={"descriptr": "motion"}, headers=admin)
    assert r.status_code == 422 and "descriptr" in r.text
    r = client.post("/v1/admin/reindex", json={"descriptor": "mo\x00tion"}, headers=admin)
    assert r.status_code == 422 and "control characters" in r.text
    r = client.post("/v1/admin/reindex", json={"descriptor": 3}, headers=admin)
    assert r.status_code == 422
    with client.app.state.session_factory() as session:  # nothing was queued
        assert session.scalar(sa.text("SELECT count(*) FROM job WHERE kind = 'reindex'")) == 0


def test_reindex_and_retrain_take_a_descriptor_by_name(client, admin, ready_clips, settings):
    assert settings.descriptor == "vgpd@1"
    r = client.post("/v1/admin/retrain", json={"descriptor": "fancy"}, headers=admin)
    assert r.status_code == 422 and "known descriptors" in r.json()["detail"]
    r = client.post("/v1/admin/reindex", json={"descriptor": NEW.name}, headers=admin)
    assert r.status_code == 202, r.text
    assert r.json() | {"job_id": None} == {
        "job_id": None,
        "descriptor": NEW.key,
        "clips": 6,
        "windows": 6,  # hand-made ready clips: no windows either (issue 16)
    }
    job = client.get(f"/v1/jobs/{r.json()['job_id']}").json()
    assert job["kind"] == "reindex" and job["descriptor"] == NEW.key
    with client.app.state.session_factory() as session, session.begin():
        session.execute(sa.text("UPDATE job SET status = 'done' WHERE kind = 'reindex'"))
    # the clips hold no motion@1 vectors (the job did not run): a training on it points there
    r = client.post("/v1/admin/retrain", json={"descriptor": NEW.key}, headers=admin)
    assert r.status_code == 422 and "POST /v1/admin/reindex" in r.json()["detail"]
    assert "the configured descriptor" not in r.json()["detail"]
    # every clip has its vgpd@1 vector: the only shortfall left is the labels (5 of 8)
    r = client.post("/v1/admin/retrain", json={"descriptor": "vgpd"}, headers=admin)
    assert r.status_code == 422 and "too few labeled clips" in r.json()["detail"]
    assert "reindex" not in r.json()["detail"]
