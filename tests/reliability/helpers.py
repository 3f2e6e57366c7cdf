"""Helpers of the reliability tests (not fixtures): a service on a database, its snapshots."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient

from kinemetric import synth
from service.api.app import create_app
from service.core.db.base import Base
from service.core.db.migrate import upgrade
from service.core.settings import Settings
from worker.loop import Worker

ADMIN_TOKEN = "reliability-admin-token-6f1c9a2e0b7d4e3f"


API_KEY = "reliability-api-key-93b0c4d1e8f2a7b6"


MAX_UPLOAD = 1 << 20


@dataclass
class Service:
    """An app with its embedded worker off, a client on it, and a worker to run by hand."""

    settings: Settings
    app: FastAPI
    client: TestClient
    worker: Worker
    headers: dict[str, str]

    def drain(self) -> None:
        """Run queued jobs until none is left."""
        while self.worker.run_once():
            pass

    def snapshot(self) -> dict[str, list[tuple]]:
        """Every row of every table (by primary key) and the blob store's file names."""
        out: dict[str, list[tuple]] = {}
        with self.app.state.engine.connect() as conn:
            for table in Base.metadata.sorted_tables:
                order = list(table.primary_key.columns) or list(table.columns)
                rows = conn.execute(sa.select(table).order_by(*order)).all()
                out[table.name] = [tuple(r) for r in rows]
        blob_dir = self.settings.blob_dir
        out["blobs"] = (
            sorted((str(p.relative_to(blob_dir)),) for p in blob_dir.rglob("*") if p.is_file())
            if blob_dir.exists()
            else []
        )
        return out

    def good_upload(self, tag: int) -> dict:
        """Upload a valid clip with bytes unique to ``tag``, ingest it, return it (ready)."""
        bvh = synth.generate("wave", seed=1000 + tag, n_frames=30).to_bvh().encode()
        r = self.client.post(
            "/v1/clips",
            files={"file": (f"good{tag}.bvh", bvh, "application/octet-stream")},
            headers=self.headers,
        )
        assert r.status_code == 202, r.text
        self.drain()
        clip = self.client.get(f"/v1/clips/{r.json()['id']}", headers=self.headers).json()
        assert clip["status"] == "ready", clip
        return clip


def make_settings(url: str, data_dir: Path, **extra) -> Settings:
    upgrade(url)
    return Settings(
        database_url=url,
        data_dir=data_dir,
        admin_token=ADMIN_TOKEN,
        embedded_worker=False,
        env="test",
        max_upload_bytes=MAX_UPLOAD,
        **({"max_zip_inflated_bytes": 4 * MAX_UPLOAD} | extra),  # the corpus's wide zip bomb
    )


@contextmanager
def running_service(url: str, data_dir: Path, **extra) -> Iterator[Service]:
    """A migrated database at ``url``, the app on it (worker off), a client, a manual worker."""
    settings = make_settings(url, data_dir, **extra)
    app = create_app(settings)
    headers = {"X-API-Key": settings.api_keys[0]} if settings.api_keys else {}
    with TestClient(app) as client:
        worker = Worker(settings, app.state.session_factory, "w-reliability")
        yield Service(settings, app, client, worker, headers=headers)
