"""Engine and session factories for SQLite (WAL) and Postgres (psycopg 3)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.orm import Session, sessionmaker

__all__ = ["SQLITE_BEGIN_OPTION", "make_engine", "make_session_factory", "normalize_url"]

#: Execution option naming the BEGIN statement of a SQLite transaction ("IMMEDIATE" for the
#: job claim). Pass it through ``Session.connection(execution_options=...)`` before any statement.
SQLITE_BEGIN_OPTION = "sqlite_begin"

_SQLITE_BUSY_TIMEOUT_MS = 30_000


def normalize_url(url: str | URL) -> URL:
    """Return the URL with Postgres pointed at the psycopg 3 driver.

    Parameters
    ----------
    url : str or URL
        A SQLAlchemy URL; ``postgres://`` and ``postgresql://`` become ``postgresql+psycopg://``.

    Returns
    -------
    URL
        The URL to give :func:`sqlalchemy.create_engine`.
    """
    if isinstance(url, str) and url.startswith("postgres://"):
        url = "postgresql://" + url[len("postgres://") :]
    parsed = make_url(url)
    if parsed.drivername == "postgresql":
        parsed = parsed.set(drivername="postgresql+psycopg")
    return parsed


def _install_sqlite_pragmas(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # The driver's own implicit BEGIN is turned off; _on_begin below emits it, so that
        # SAVEPOINT works and a claim can BEGIN IMMEDIATE.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute(f"PRAGMA busy_timeout = {_SQLITE_BUSY_TIMEOUT_MS}")
            cursor.execute("PRAGMA foreign_keys = ON")
            cursor.execute("PRAGMA journal_mode = WAL")
            cursor.execute("PRAGMA synchronous = NORMAL")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        mode = connection.get_execution_options().get(SQLITE_BEGIN_OPTION, "DEFERRED")
        if mode not in {"DEFERRED", "IMMEDIATE", "EXCLUSIVE"}:
            raise ValueError(
                f"{SQLITE_BEGIN_OPTION}={mode!r}: use DEFERRED, IMMEDIATE or EXCLUSIVE"
            )
        connection.exec_driver_sql(f"BEGIN {mode}")


def make_engine(url: str | URL, **kwargs: Any) -> Engine:
    """Create an engine for the service database.

    SQLite runs in WAL mode with a 30 s busy timeout and foreign keys on, set on every new
    connection; Postgres goes through psycopg 3 with pre-ping.

    Parameters
    ----------
    url : str or URL
        Database URL (``Settings.database_url``).
    **kwargs
        Passed on to :func:`sqlalchemy.create_engine`.

    Returns
    -------
    Engine
        The engine; dispose of it when done.
    """
    parsed = normalize_url(url)
    if parsed.get_backend_name() == "sqlite":
        connect_args = {"check_same_thread": False, **kwargs.pop("connect_args", {})}
        engine = create_engine(parsed, connect_args=connect_args, **kwargs)
        _install_sqlite_pragmas(engine)
        return engine
    kwargs.setdefault("pool_pre_ping", True)
    return create_engine(parsed, **kwargs)


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    """Return the session factory of the service.

    Sessions do not expire objects on commit, so a use case can return the rows it wrote.

    Parameters
    ----------
    engine : Engine
        From :func:`make_engine`.

    Returns
    -------
    sessionmaker
        Factory of :class:`~sqlalchemy.orm.Session`.
    """
    return sessionmaker(bind=engine, expire_on_commit=False)
