"""Shared fixtures: where the real data lives, and the Postgres server.

On a developer's machine a missing ``../shared`` or Postgres skips the tests that need it, with
the reason shown by ``-ra``. Under ``CI=true`` the same absence fails the run instead, so CI always
runs them.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.harness import MOCAP_DEV, PG_ADMIN_URL, PostgresDatabase, skip_or_fail
from tests.markers import mark_by_resources


@pytest.fixture(scope="session")
def mocap_dev() -> Path:
    """The folder of real labeled clips (``../shared/data/mocap-dev``)."""
    if not (MOCAP_DEV / "manifest.csv").is_file():
        skip_or_fail(f"real dev clips not found at {MOCAP_DEV}")
    return MOCAP_DEV


@pytest.fixture(scope="session")
def dev_manifest(mocap_dev: Path) -> list[dict[str, str]]:
    """Rows of the dev manifest, with ``path`` and ``skeleton`` made absolute."""
    with (mocap_dev / "manifest.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    for row in rows:
        row["path"] = str(mocap_dev / row["path"])
        if row.get("skeleton"):
            row["skeleton"] = str(mocap_dev / row["skeleton"])
    return rows


def _postgres_available() -> str | None:
    try:
        import sqlalchemy as sa

        engine = sa.create_engine(PG_ADMIN_URL, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
        engine.dispose()
    except Exception as exc:  # any failure to connect means "not here"
        return f"PostgreSQL not reachable at {PG_ADMIN_URL}: {type(exc).__name__}: {exc}"
    return None


@pytest.fixture(scope="session")
def postgres_server() -> str:
    """The admin URL of a reachable Postgres server, or skip (fail under CI)."""
    problem = _postgres_available()
    if problem:
        skip_or_fail(problem)
    return PG_ADMIN_URL


@pytest.fixture
def postgres_url(postgres_server: str) -> Iterator[str]:
    """A fresh, empty Postgres database for one test, dropped afterwards."""
    with PostgresDatabase(postgres_server) as url:
        yield url


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request, tmp_path: Path) -> str:
    """A fresh database URL: a SQLite file in ``tmp_path``, then a fresh Postgres database."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'kinemetric.db'}"
    return request.getfixturevalue("postgres_url")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark each test postgres, browser and server from what it uses (tests/markers.py)."""
    mark_by_resources(items)
