"""Shared fixtures: where the real data lives, and the Postgres server.

On a developer's machine a missing ``../shared`` or Postgres skips the tests that need it, with
the reason shown by ``-ra``. Under ``CI=true`` the same absence fails the run instead, so CI always
runs them.
"""

from __future__ import annotations

import csv
import os
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("KINEMETRIC_SHARED", REPO.parent / "shared"))
MOCAP_DEV = SHARED / "data" / "mocap-dev"
PG_ADMIN_URL = os.environ.get(
    "KINEMETRIC_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


def in_ci() -> bool:
    """Whether the suite runs under CI, where missing data or services are failures."""
    return os.environ.get("CI", "").strip().lower() in {"1", "true", "yes"}


def skip_or_fail(reason: str) -> None:
    """Skip with ``reason``, or fail under CI."""
    if in_ci():
        pytest.fail(f"CI=true and {reason}", pytrace=False)
    pytest.skip(reason)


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
def postgres_url(postgres_server: str):
    """A fresh, empty Postgres database for one test, dropped afterwards."""
    import sqlalchemy as sa

    name = f"kinemetric_test_{uuid.uuid4().hex[:12]}"
    admin = sa.create_engine(postgres_server, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    url = sa.engine.make_url(postgres_server).set(database=name)
    try:
        yield url.render_as_string(hide_password=False)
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


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request, tmp_path: Path) -> str:
    """A fresh database URL: a SQLite file in ``tmp_path``, then a fresh Postgres database."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'kinemetric.db'}"
    return request.getfixturevalue("postgres_url")


def wait_for_server(url: str, process, log: Path, timeout_s: float = 120.0) -> None:
    """Wait until the server process at ``url`` answers ``GET /healthz``, or fail with its log.

    Parameters
    ----------
    url : str
        The server's base URL.
    process : subprocess.Popen
        Its process (the wait ends at once when it exits).
    log : Path
        Where it writes its output, shown on failure.
    timeout_s : float
        Seconds before giving up.
    """
    from kinemetric.client import Client, ServerUnreachable

    with Client(url, retries=0, timeout_s=2.0) as probe:
        try:
            probe.wait_until_up(timeout_s=timeout_s, alive=lambda: process.poll() is None)
        except ServerUnreachable as exc:
            tail = log.read_text(errors="replace")[-3000:] if log.exists() else ""
            pytest.fail(f"{exc.detail}:\n{tail}", pytrace=False)
