"""The installation id: proof that a database and a data folder belong together.

A database names clips whose bytes are blobs in the data folder, and models whose matrices are
files there. Pointed at another folder (``KINEMETRIC_DATA_DIR`` moved alone), the service would
list clips whose downloads 404 and searches that fail. So at first start a random id is written
both into the database (``catalog_state.installation_id``) and into ``$data_dir/installation_id``,
and every later start of the API or of a worker compares the two and refuses to start when they
differ, or when only one side has an id. ``KINEMETRIC_ADOPT_DATA_DIR=true`` is the explicit way
out: the data folder is declared to be the database's (its file gets the database's id).

A restore (:func:`service.ops.backup.restore_backup`) writes the file from the restored database.
"""

from __future__ import annotations

import logging
import os
import tempfile
import uuid
from pathlib import Path

from sqlalchemy import Engine, text
from sqlalchemy.exc import SQLAlchemyError

from service.core.settings import Settings

__all__ = [
    "INSTALLATION_FILE",
    "InstallationMismatch",
    "bind_installation",
    "read_database_id",
    "write_installation_file",
]

log = logging.getLogger(__name__)

#: Name of the file in the data folder that holds the installation id.
INSTALLATION_FILE = "installation_id"

_READ = text("SELECT installation_id FROM catalog_state WHERE id = 1")
_CLAIM = text(
    "UPDATE catalog_state SET installation_id = :iid WHERE id = 1 AND installation_id IS NULL"
)
_SET = text("UPDATE catalog_state SET installation_id = :iid WHERE id = 1")
_LIVE_CLIPS = text("SELECT count(*) FROM clip WHERE deleted_at IS NULL")
_OVERRIDE = "KINEMETRIC_ADOPT_DATA_DIR=true"


class InstallationMismatch(RuntimeError):
    """The database and the data folder are not of one installation; the message says why."""


def read_database_id(engine: Engine) -> str | None:
    """Return the installation id stored in the database, or None when it has none yet.

    Raises
    ------
    sqlalchemy.exc.SQLAlchemyError
        When the database cannot be read (or its schema predates the id).
    """
    with engine.connect() as conn:
        value = conn.execute(_READ).scalar()
    return None if value is None else str(value)


def _read_file(path: Path) -> str | None:
    if not path.exists():
        return None
    value = path.read_text(encoding="utf-8").strip()
    return value or None


def write_installation_file(data_dir: Path, installation_id: str) -> Path:
    """Write ``$data_dir/installation_id`` whole (temporary name, fsync, rename).

    Parameters
    ----------
    data_dir : Path
        The data folder (created when missing).
    installation_id : str
        The id to write.

    Returns
    -------
    Path
        The file.
    """
    data_dir.mkdir(parents=True, exist_ok=True)
    path = data_dir / INSTALLATION_FILE
    fd, tmp = tempfile.mkstemp(prefix=f".{INSTALLATION_FILE}-", dir=data_dir)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(installation_id + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _has_blobs(settings: Settings) -> bool:
    blobs = settings.blob_dir
    return blobs.is_dir() and any(p.is_file() for p in blobs.glob("??/*"))


def bind_installation(settings: Settings, engine: Engine) -> str | None:
    """Check that the database and the data folder belong together; tie them at first start.

    Parameters
    ----------
    settings : Settings
        ``data_dir``, ``database_url`` (for messages) and ``adopt_data_dir``.
    engine : Engine
        An engine on the service database.

    Returns
    -------
    str or None
        The installation id, or None when the database could not be read (unreachable, or not
        migrated yet: the check is skipped with a warning, and readiness reports the schema).

    Raises
    ------
    InstallationMismatch
        When the ids differ, when only one side has one, or when a database without an id
        holds clips while the data folder holds no blob; unless ``settings.adopt_data_dir``.
    """
    path = settings.data_dir / INSTALLATION_FILE
    where = f"database {engine.url.render_as_string(hide_password=True)}"
    try:
        db_id = read_database_id(engine)
        live_clips = 0
        if db_id is None:
            with engine.connect() as conn:
                live_clips = int(conn.execute(_LIVE_CLIPS).scalar() or 0)
    except SQLAlchemyError as exc:
        log.warning(
            "installation check skipped: cannot read the installation id from the %s (%s); "
            "is it reachable and migrated?",
            where,
            str(exc).splitlines()[0],
        )
        return None
    file_id = _read_file(path)
    if db_id is not None and file_id == db_id:
        return db_id
    if settings.adopt_data_dir:
        return _adopt(engine, settings, db_id, file_id, where)
    if db_id is not None and file_id is not None:
        raise InstallationMismatch(
            f"the {where} belongs to installation {db_id}, but the data folder "
            f"{settings.data_dir} belongs to installation {file_id} (its {INSTALLATION_FILE} "
            "file): DATABASE_URL and KINEMETRIC_DATA_DIR name two different installations. "
            "Point them at the database and the folder of one installation; if this folder "
            f"really holds this database's files, start once with {_OVERRIDE}"
        )
    if db_id is not None:
        raise InstallationMismatch(
            f"the {where} belongs to installation {db_id}, but the data folder "
            f"{settings.data_dir} has no {INSTALLATION_FILE} file: KINEMETRIC_DATA_DIR points "
            "at another folder than this database's (moved, or a fresh one?). Point it at the "
            f"folder whose {INSTALLATION_FILE} says {db_id}; if this folder really holds this "
            f"database's files, start once with {_OVERRIDE}"
        )
    if file_id is not None:
        raise InstallationMismatch(
            f"the data folder {settings.data_dir} belongs to installation {file_id}, but the "
            f"{where} has no installation id: DATABASE_URL points at another database than "
            "this folder's (a new, empty one?). Point it at that installation's database; to "
            f"start this database with these files anyway, start once with {_OVERRIDE}"
        )
    if live_clips and not _has_blobs(settings):
        raise InstallationMismatch(
            f"the {where} holds {live_clips} clip(s), but the data folder {settings.data_dir} "
            "holds no stored upload: KINEMETRIC_DATA_DIR probably points at another folder than "
            f"this database's. Point it at the folder holding blobs/; to start anyway, start "
            f"once with {_OVERRIDE}"
        )
    return _first_start(engine, path)


def _first_start(engine: Engine, path: Path) -> str:
    new_id = uuid.uuid4().hex
    with engine.begin() as conn:
        conn.execute(_CLAIM, {"iid": new_id})
        db_id = str(conn.execute(_READ).scalar())  # another process may have won the race
    write_installation_file(path.parent, db_id)
    log.info("installation %s: id written to the database and to %s", db_id, path)
    return db_id


def _adopt(
    engine: Engine, settings: Settings, db_id: str | None, file_id: str | None, where: str
) -> str:
    chosen = db_id or file_id or uuid.uuid4().hex
    if db_id is None:
        with engine.begin() as conn:
            conn.execute(_SET, {"iid": chosen})
    write_installation_file(settings.data_dir, chosen)
    log.warning(
        "KINEMETRIC_ADOPT_DATA_DIR: the data folder %s is now tied to the %s as installation "
        "%s (the folder said %s, the database %s); unset the setting for later starts",
        settings.data_dir,
        where,
        chosen,
        file_id or "nothing",
        db_id or "nothing",
    )
    return chosen
