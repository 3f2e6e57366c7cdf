"""Upgrading a database made by an older version's code: the migration, then the reindex.

The database is created and filled by the code of main before descriptors, at schema revision
0001 and at 0003 (the version just before this one; ``tests/service/db/rev0001.py``): clips
uploaded, ingested, one failed, one deleted, a model trained and active. Today's code then
migrates it, checks that nothing was lost and that searches answer exactly as before, reindexes
it to the configured descriptor while searches keep answering from the old model, and switches
search to the new descriptor only once a model trained on it is active.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
from fastapi.testclient import TestClient

from service.app import create_app
from service.db import migrate
from service.db.engine import make_engine
from service.settings import Settings
from tests.service.db.rev0001 import ADMIN_TOKEN, OLD_VERSIONS, build_old_database
from worker.jobs import ingest
from worker.jobs.reindex import ReindexHandler
from worker.jobs.train import TrainHandler
from worker.loop import Worker

pytestmark = pytest.mark.slow

AUTH = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
FAST_TRAIN = TrainHandler(grid=[{"beta_g": 0.3, "beta_sr": 0.03}])


def _rows(url: str, sql: str) -> list[tuple]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return [tuple(r) for r in conn.execute(sa.text(sql)).all()]
    finally:
        engine.dispose()


def _state(url: str) -> dict[str, list[tuple]]:
    """Every row the upgrade must keep, read with plain SQL (column lists of revision 0001)."""
    return {
        "clip": _rows(
            url,
            "SELECT id, public_id, name, label, format, sha256, size_bytes, skeleton_sha256, "
            "status, error, frames, fps, duration_s, skeleton, created_at, updated_at, "
            "deleted_at FROM clip ORDER BY id",
        ),
        "features": _rows(
            url,
            "SELECT clip_id, sketch, n_levels, n_features, n_frames_used, body_size_m, "
            "config_version, created_at FROM clip_features ORDER BY clip_id",
        ),
        "job": _rows(
            url,
            "SELECT id, public_id, kind, payload, status, attempts, max_attempts, run_after, "
            "lease_until, worker_id, last_error, progress, progress_message, clip_id, "
            "created_at, started_at, finished_at FROM job ORDER BY id",
        ),
        "model": _rows(
            url,
            "SELECT id, version, status, active, params, metrics, n_labeled, n_unlabeled, "
            "n_classes, error, activation_note, file_path, job_id, created_at, finished_at, "
            "activated_at FROM model ORDER BY id",
        ),
        "catalog": _rows(url, "SELECT id, version FROM catalog_state"),
    }


def _same_answer(got: dict, want: dict) -> None:
    assert got["model_version"] == want["model_version"] and got["metric"] == want["metric"]
    assert [h["clip_id"] for h in got["results"]] == [h["clip_id"] for h in want["results"]]
    np.testing.assert_allclose(
        [h["distance"] for h in got["results"]],
        [h["distance"] for h in want["results"]],
        rtol=1e-5,
        atol=1e-6,
    )


def _search(client: TestClient, key: str) -> dict:
    clip_id, metric = key.split("/")
    r = client.post("/v1/search", json={"clip_id": clip_id, "k": 5, "metric": metric})
    assert r.status_code == 200, r.text
    return r.json()


@pytest.fixture(params=sorted(OLD_VERSIONS))
def old_db(request, database_url: str, tmp_path: Path) -> tuple[str, Path, dict]:
    """A database made by the code of main at schema revision ``request.param``."""
    data_dir = tmp_path / "data"
    made = build_old_database(database_url, data_dir, request.param)
    return database_url, data_dir, {**made, "revision": request.param}


def test_an_old_database_upgrades_with_nothing_lost(old_db):
    url, data_dir, made = old_db
    before = _state(url)
    vgpd_before = _rows(url, "SELECT clip_id, vgpd FROM clip_features ORDER BY clip_id")
    assert len(vgpd_before) == len(made["ids"]) + 1  # the deleted clip keeps its features row

    migrate.upgrade(url)

    assert migrate.is_up_to_date(url)
    assert _state(url) == before  # clips, features, jobs (rebuilt table), models, catalog
    vectors = _rows(
        url, "SELECT clip_id, descriptor, vector, n_features FROM clip_vector ORDER BY clip_id"
    )
    assert [(cid, vec) for cid, _d, vec, _n in vectors] == [(cid, v) for cid, v in vgpd_before]
    assert {(d, n) for _c, d, _v, n in vectors} == {("vgpd@1", 1683)}
    assert _rows(url, "SELECT version, descriptor FROM model") == [
        (made["model_version"], "vgpd@1")
    ]
    assert _rows(url, "SELECT descriptor FROM catalog_state") == [("vgpd@1",)]
    # model.job_id still names the train job (rebuilding ``job`` on SQLite must not null it)
    assert _rows(url, "SELECT j.public_id FROM model m JOIN job j ON j.id = m.job_id") == [
        (made["train_job"],)
    ]

    migrate.downgrade(url, made["revision"])  # and back: the VGPD returns to clip_features
    assert migrate.current_revision(url) == made["revision"]
    assert _state(url) == before
    assert _rows(url, "SELECT clip_id, vgpd FROM clip_features ORDER BY clip_id") == vgpd_before
    migrate.upgrade(url)

    settings = Settings(
        database_url=url, data_dir=data_dir, admin_token=ADMIN_TOKEN, embedded_worker=False
    )
    assert settings.descriptor != "vgpd@1"  # the new default: search must not follow it yet
    with TestClient(create_app(settings)) as client:
        for key, want in made["searches"].items():
            got = _search(client, key)
            _same_answer(got, want)
            assert got["descriptor"] == "vgpd@1"
        clip = client.get(f"/v1/clips/{made['ids'][0]}").json()
        assert clip["status"] == "ready" and clip["descriptors"] == ["vgpd@1"]
        assert client.get(f"/v1/clips/{made['failed']}").json()["status"] == "failed"
        assert client.get(f"/v1/clips/{made['deleted']}").status_code == 404
        models = client.get("/v1/models").json()["items"]
        assert [(m["version"], m["descriptor"], m["active"]) for m in models] == [
            (made["model_version"], "vgpd@1", True)
        ]


class _SearchingReindex(ReindexHandler):
    """A reindex that asks every old search again after each committed batch."""

    def __init__(self, client: TestClient, searches: dict, batch_size: int) -> None:
        super().__init__(batch_size=batch_size)
        self.client, self.searches, self.batches = client, searches, 0

    def _commit(self, ctx, key, results, tally) -> None:
        super()._commit(ctx, key, results, tally)
        self.batches += 1
        for search_key, want in self.searches.items():
            got = _search(self.client, search_key)
            _same_answer(got, want)
            assert got["descriptor"] == "vgpd@1"


def test_reindex_switches_search_only_once_a_model_on_the_new_descriptor_is_active(old_db):
    url, data_dir, made = old_db
    migrate.upgrade(url)
    settings = Settings(
        database_url=url, data_dir=data_dir, admin_token=ADMIN_TOKEN, embedded_worker=False
    )
    new = settings.descriptor
    app = create_app(settings)
    with TestClient(app) as client:
        r = client.post("/v1/admin/reindex", headers=AUTH)
        assert r.status_code == 202, r.text
        body = r.json()
        assert body["descriptor"] == new and body["clips"] == len(made["ids"])
        job_id = body["job_id"]
        assert client.post("/v1/admin/reindex", headers=AUTH).status_code == 409
        assert client.post("/v1/admin/retrain", json={}, headers=AUTH).status_code == 409

        reindex = _SearchingReindex(client, made["searches"], batch_size=4)
        handlers = {"ingest": ingest.HANDLER, "train": FAST_TRAIN, "reindex": reindex}
        worker = Worker(settings, app.state.session_factory, "w-reindex", handlers=handlers)
        assert worker.run_once()  # the reindex job, batch by batch
        assert reindex.batches == 3  # 11 clips in batches of 4

        job = client.get(f"/v1/jobs/{job_id}").json()
        assert job["kind"] == "reindex" and job["status"] == "done", job
        assert job["progress"] == 1.0 and job["descriptor"] == new
        assert f"{len(made['ids'])}/{len(made['ids'])} ready clips have {new}" in job["message"]
        assert "train job" in job["message"] and "queued for model 2" in job["message"]
        trains = client.get("/v1/jobs", params={"kind": "train"}).json()["items"]
        assert [(t["model_version"], t["trigger"], t["reason"]) for t in trains] == [
            (2, "reindex", f"queued by the reindex to {new}"),
            (1, None, None),  # queued before the jobs said who queued them
        ]
        for clip_id in made["ids"]:
            assert client.get(f"/v1/clips/{clip_id}").json()["descriptors"] == sorted(
                [new, "vgpd@1"]
            )
        assert client.get(f"/v1/clips/{made['failed']}").json()["descriptors"] == []
        for key, want in made["searches"].items():  # the new model is not trained yet
            _same_answer(_search(client, key), want)

        assert worker.run_once()  # the train job the reindex queued
        assert not worker.run_once()
        models = {m["version"]: m for m in client.get("/v1/models").json()["items"]}
        assert models[2]["descriptor"] == new and models[2]["status"] == "ready", models[2]
        assert models[2]["n_labeled"] + models[2]["n_unlabeled"] == len(made["ids"])
        if not models[2]["active"]:  # "auto" found it worse on validation: the old one stays
            assert models[2]["activation_note"].startswith("not activated"), models[2]
            for key, want in made["searches"].items():
                _same_answer(_search(client, key), want)
            assert client.post("/v1/admin/models/2/activate", headers=AUTH).status_code == 200
        for key in made["searches"]:
            got = _search(client, key)
            assert got["model_version"] == 2 and got["descriptor"] == new
            assert len(got["results"]) == 5

        # a rollback to the VGPD model still answers as before (its vectors are kept)
        r = client.post(f"/v1/admin/models/{made['model_version']}/activate", headers=AUTH)
        assert r.status_code == 200, r.text
        for key, want in made["searches"].items():
            _same_answer(_search(client, key), want)
