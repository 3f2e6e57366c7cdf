"""Run and inspect the Alembic migrations from code (``kinemetric serve``, ``/readyz``, tests)."""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy.engine import URL

import service
from service.core.db.engine import make_engine

__all__ = [
    "MIGRATIONS_DIR",
    "alembic_config",
    "current_revision",
    "downgrade",
    "head_revision",
    "is_up_to_date",
    "upgrade",
]

# The checkout (or image folder) holding the ``service`` package: alembic.ini and migrations/ sit
# beside it, wherever inside ``service`` this module lives.
_REPO = Path(service.__file__).resolve().parent.parent
#: Folder of the Alembic environment and revisions.
MIGRATIONS_DIR = _REPO / "migrations"


def alembic_config(url: str | URL) -> Config:
    """Return an Alembic configuration aimed at ``url``.

    Parameters
    ----------
    url : str or URL
        Database URL; it reaches ``migrations/env.py`` as ``config.attributes["url"]``.

    Returns
    -------
    Config
        Built from ``alembic.ini`` at the repository root when present, else from
        :data:`MIGRATIONS_DIR` alone; the logging setup of the ini file is skipped so the
        caller's logging stays as it is.
    """
    ini = _REPO / "alembic.ini"
    config = Config(str(ini)) if ini.is_file() else Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.attributes["url"] = url if isinstance(url, str) else url.render_as_string(False)
    config.attributes["configure_logger"] = False
    return config


def upgrade(url: str | URL, revision: str = "head") -> None:
    """Migrate the database at ``url`` up to ``revision`` (the newest by default)."""
    command.upgrade(alembic_config(url), revision)


def downgrade(url: str | URL, revision: str = "base") -> None:
    """Migrate the database at ``url`` down to ``revision`` (empty by default)."""
    command.downgrade(alembic_config(url), revision)


def head_revision() -> str | None:
    """Return the newest revision of the migration scripts."""
    script = ScriptDirectory.from_config(alembic_config("sqlite://"))
    return script.get_current_head()


def current_revision(url: str | URL) -> str | None:
    """Return the revision the database at ``url`` is at, or None when it was never migrated.

    Raises
    ------
    sqlalchemy.exc.OperationalError
        When the database does not answer.
    """
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()


def is_up_to_date(url: str | URL) -> bool:
    """Whether the database at ``url`` is at the newest migration (what ``/readyz`` checks)."""
    return current_revision(url) == head_revision()
