"""Feedback pairs survive ``kinemetric backup`` / ``kinemetric restore`` on SQLite and Postgres."""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from fastapi.testclient import TestClient

from kinemetric.client import Client
from service.api.app import create_app
from service.core.db.engine import make_engine
from service.core.db.migrate import upgrade
from service.core.settings import Settings
from service.ops.backup import read_manifest
from tests.harness import synthetic_clip, upload_new
from worker.loop import Worker

ADMIN = "backup-feedback-admin-token-0123456789"


def _settings(url: str, data_dir: Path) -> Settings:
    return Settings(
        database_url=url, data_dir=data_dir, admin_token=ADMIN, embedded_worker=False, env="test"
    )


def _pairs(url: str) -> list[tuple]:
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            return [
                tuple(r)
                for r in conn.execute(
                    sa.text(
                        "SELECT f.public_id, lo.public_id, hi.public_id, q.public_id, f.relevant, "
                        "f.model_version, f.principal, f.created_at, f.updated_at "
                        "FROM feedback_pair f JOIN clip lo ON lo.id = f.clip_lo_id "
                        "JOIN clip hi ON hi.id = f.clip_hi_id JOIN clip q ON q.id = "
                        "f.query_clip_id ORDER BY f.id"
                    )
                )
            ]
    finally:
        engine.dispose()


def test_feedback_pairs_round_trip_through_backup_and_restore(database_url, target_url, tmp_path):
    from kinemetric.cli import main

    source = tmp_path / "source"
    upgrade(database_url)
    settings = _settings(database_url, source)
    app = create_app(settings)
    with TestClient(app) as client:
        km = Client(http=client)
        ids = [upload_new(km, *synthetic_clip(i)) for i in range(4)]
        worker = Worker(settings, app.state.session_factory, "w-feedback")
        while worker.run_once():
            pass
        r = client.post(
            "/v1/feedback",
            json={
                "query_clip_id": ids[2],
                "items": [
                    {"clip_id": ids[0], "relevant": True},
                    {"clip_id": ids[3], "relevant": False},
                ],
            },
            headers={"Authorization": f"Bearer {ADMIN}"},
        )
        assert r.status_code == 200, r.text
        listed = client.get("/v1/feedback").json()["items"]
    before = _pairs(database_url)
    assert len(before) == 2

    archive = tmp_path / "kinemetric.tar.gz"
    common = ["--database-url", database_url, "--data-dir", str(source)]
    assert main(["backup", *common, str(archive)]) == 0
    assert read_manifest(archive).counts["feedback_pair"] == 2

    restored = tmp_path / "restored-data"
    assert (
        main(["restore", "--database-url", target_url, "--data-dir", str(restored), str(archive)])
        == 0
    )
    assert _pairs(target_url) == before
    with TestClient(create_app(_settings(target_url, restored))) as client:
        assert client.get("/v1/feedback").json()["items"] == listed
