"""Fixtures of the database tests: a migrated database on SQLite and on Postgres."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import pytest

from service.db.engine import make_engine, make_session_factory
from service.db.migrate import upgrade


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


class FrozenClock:
    """A clock that moves only when told to (``advance``)."""

    def __init__(self, start: datetime | None = None) -> None:
        self.now = start or datetime(2026, 12, 13, 21, 0, tzinfo=UTC)

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> datetime:
        self.now += timedelta(seconds=seconds)
        return self.now


@pytest.fixture
def clock() -> FrozenClock:
    return FrozenClock()
