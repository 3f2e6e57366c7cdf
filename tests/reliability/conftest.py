"""Fixtures of the reliability tests: one migrated database and app per module and backend.

The corpus tests send dozens of uploads; building a database per upload would cost minutes on
Postgres, so a module shares one service per backend and every check compares snapshots of the
database and blob store taken right before and after its own request.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest
import sqlalchemy as sa
from fastapi import FastAPI
from fastapi.testclient import TestClient

from kinemetric import synth
from service.app import create_app
from service.db.base import Base
from service.db.migrate import upgrade
from service.settings import Settings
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


def _postgres_database(server_url: str) -> Iterator[str]:
    name = f"kinemetric_rel_{uuid.uuid4().hex[:12]}"
    admin = sa.create_engine(server_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    try:
        yield sa.engine.make_url(server_url).set(database=name).render_as_string(False)
    finally:
        with admin.connect() as conn:
            conn.execute(
                sa.text(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE datname = :n AND pid <> pg_backend_pid()"
                ),
                {"n": name},
            )
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}"'))
        admin.dispose()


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


@pytest.fixture(scope="module")
def sqlite_service(tmp_path_factory) -> Iterator[Service]:
    """One service on a SQLite file for the whole module."""
    tmp = tmp_path_factory.mktemp("sqlite")
    with running_service(f"sqlite:///{tmp / 'kinemetric.db'}", tmp / "data") as svc:
        yield svc


@pytest.fixture(scope="module")
def postgres_service(postgres_server: str, tmp_path_factory) -> Iterator[Service]:
    """One service on a fresh Postgres database for the whole module."""
    tmp = tmp_path_factory.mktemp("postgres")
    for url in _postgres_database(postgres_server):
        with running_service(url, tmp / "data") as svc:
            yield svc


# ------------------------------------------------------------------ real processes (crash, load)
# The crash, load and backup tests run the service as real processes through bench.load's
# Deployment; every process a test starts is stopped at teardown, also when the test fails.


@pytest.fixture
def deployments(tmp_path: Path):
    """Factory ``make(database_url, **options)`` of migrated :class:`bench.load.Deployment`."""
    from bench.load import Deployment

    made: list[Deployment] = []

    def make(database_url: str, **options) -> Deployment:
        deployment = Deployment(tmp_path / f"deployment{len(made)}", database_url, **options)
        made.append(deployment)
        deployment.migrate()
        return deployment

    try:
        yield make
    finally:
        for deployment in made:
            deployment.close()


@pytest.fixture(scope="session")
def big_bvh(tmp_path_factory) -> bytes:
    """A long synthetic BVH (16,000 frames at 120 fps, about 15 MB): a few seconds to ingest."""
    path = tmp_path_factory.mktemp("big") / "long_walk.bvh"
    data = synth.generate("walk", seed=7, fps=120, n_frames=16_000).to_bvh().encode()
    path.write_bytes(data)
    return data
