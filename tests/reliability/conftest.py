"""Fixtures of the reliability tests: one migrated database and app per module and backend.

The corpus tests send dozens of uploads; building a database per upload would cost minutes on
Postgres, so a module shares one service per backend and every check compares snapshots of the
database and blob store taken right before and after its own request."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from kinemetric import synth
from tests.harness import PG_ADMIN_URL, Deployment, PostgresDatabase
from tests.reliability.helpers import (
    Service,
    running_service,
)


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
    with (
        PostgresDatabase(postgres_server, prefix="kinemetric_rel") as url,
        running_service(url, tmp / "data") as svc,
    ):
        yield svc


@pytest.fixture
def deployments(tmp_path: Path):
    """Factory ``make(database_url, **options)`` of migrated :class:`tests.harness.Deployment`."""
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


@pytest.fixture
def target_url(database_url, tmp_path):
    """A second, empty database of the same kind as ``database_url`` (a restore's target)."""
    if database_url.startswith("sqlite"):
        yield f"sqlite:///{tmp_path / 'restored' / 'kinemetric.db'}"
        return
    with PostgresDatabase(PG_ADMIN_URL) as url:
        yield url


@pytest.fixture(scope="session")
def big_bvh(tmp_path_factory) -> bytes:
    """A long synthetic BVH (16,000 frames at 120 fps, about 15 MB): a few seconds to ingest."""
    path = tmp_path_factory.mktemp("big") / "long_walk.bvh"
    data = synth.generate("walk", seed=7, fps=120, n_frames=16_000).to_bvh().encode()
    path.write_bytes(data)
    return data
