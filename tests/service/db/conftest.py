"""Fixtures of the database tests: a migrated database on SQLite and on Postgres."""

from __future__ import annotations

import pytest

from service.core.db.engine import make_engine, make_session_factory
from service.core.db.migrate import upgrade
from tests.harness import FrozenClock


@pytest.fixture
def migrated_url(database_url: str) -> str:
    """A fresh database (SQLite file, then Postgres) at the newest migration."""
    upgrade(database_url)
    return database_url


@pytest.fixture
def engine(migrated_url: str):
    """An engine on the migrated database, disposed afterwards."""
    eng = make_engine(migrated_url)
    yield eng
    eng.dispose()


@pytest.fixture
def session_factory(engine):
    """The service's session factory on the migrated database."""
    return make_session_factory(engine)


@pytest.fixture
def clock() -> FrozenClock:
    return FrozenClock()
