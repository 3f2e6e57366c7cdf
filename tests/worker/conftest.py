"""Fixtures of the worker tests: a migrated database, settings on tmp_path, a frozen clock."""

from __future__ import annotations

import pytest

from service.core.db.engine import make_engine, make_session_factory
from service.core.db.migrate import upgrade
from service.core.settings import Settings
from tests.harness import FrozenClock


@pytest.fixture
def settings(database_url: str, tmp_path) -> Settings:
    upgrade(database_url)
    return Settings(
        database_url=database_url,
        data_dir=tmp_path / "var",
        worker_poll_s=0.01,
        worker_lease_s=30,
        job_max_attempts=3,
        job_backoff_s=10,
        job_backoff_max_s=1000,
    )


@pytest.fixture
def engine(settings: Settings):
    eng = make_engine(settings.database_url)
    yield eng
    eng.dispose()


@pytest.fixture
def session_factory(engine):
    return make_session_factory(engine)


@pytest.fixture
def clock() -> FrozenClock:
    return FrozenClock()
