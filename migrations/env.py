"""Alembic environment: the service's metadata, and the URL from the caller or the settings.

The URL comes, in order, from ``config.attributes["connection"]`` (an open connection, for
tests), ``config.attributes["url"]`` (what :mod:`service.core.db.migrate` passes), ``-x url=...`` on
the command line, and finally ``Settings().database_url`` (the ``DATABASE_URL`` variable).

On SQLite the foreign keys are turned off while the migrations run on a connection this file
opens: a batch operation rebuilds a table by copying it and dropping the original, and with
foreign keys on, dropping a table first deletes its rows and fires ``ON DELETE`` on the tables
that reference it (rebuilding ``job`` would set every ``model.job_id`` to NULL). The pragma is a
no-op inside a transaction, so it is set before the migration transaction begins.
"""

from __future__ import annotations

from logging.config import fileConfig

from alembic import context
from sqlalchemy.engine import Connection

from service.core.db import models  # noqa: F401  (registers the tables on Base.metadata)
from service.core.db.base import Base
from service.core.db.engine import make_engine

config = context.config
if config.config_file_name is not None and config.attributes.get("configure_logger", True):
    fileConfig(config.config_file_name, disable_existing_loggers=False)

target_metadata = Base.metadata


def _url() -> str:
    url = config.attributes.get("url") or context.get_x_argument(as_dictionary=True).get("url")
    if url:
        return str(url)
    from service.core.settings import Settings

    return Settings().database_url


def _configure(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        compare_type=True,
        render_as_batch=connection.dialect.name == "sqlite",
    )


def _sqlite_foreign_keys(connection: Connection, on: bool) -> None:
    if connection.dialect.name != "sqlite":
        return
    raw = connection.connection.driver_connection
    raw.execute(f"PRAGMA foreign_keys = {'ON' if on else 'OFF'}")  # type: ignore[union-attr]


def run_migrations_offline() -> None:
    """Emit the SQL of the migrations without a database."""
    context.configure(
        url=_url(),
        target_metadata=target_metadata,
        literal_binds=True,
        dialect_opts={"paramstyle": "named"},
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    """Run the migrations on a live connection."""
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        with context.begin_transaction():
            context.run_migrations()
        return
    engine = make_engine(_url())
    try:
        with engine.connect() as connection:
            _sqlite_foreign_keys(connection, False)
            try:
                _configure(connection)
                with context.begin_transaction():
                    context.run_migrations()
            finally:
                _sqlite_foreign_keys(connection, True)
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
