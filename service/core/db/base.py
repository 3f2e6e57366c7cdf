"""Declarative base, the UTC timestamp type and public-id generation shared by the models."""

from __future__ import annotations

import re
import secrets
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import DateTime, MetaData
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase
from sqlalchemy.types import TypeDecorator

__all__ = [
    "Base",
    "NAMING_CONVENTION",
    "PUBLIC_ID_ALPHABET",
    "PUBLIC_ID_LENGTH",
    "UTCDateTime",
    "is_public_id",
    "new_public_id",
    "public_id_format",
    "utcnow",
]

PUBLIC_ID_ALPHABET = "0123456789abcdefghijklmnopqrstuvwxyz"
PUBLIC_ID_LENGTH = 16
_PUBLIC_ID = re.compile(rf"[a-z]_[0-9a-z]{{{PUBLIC_ID_LENGTH}}}")

NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    """Return the current time as a timezone-aware UTC datetime."""
    return datetime.now(UTC)


def new_public_id(prefix: str) -> str:
    """Return a new opaque public id such as ``"c_3k9x0q1v7m2a8d4f"``.

    Parameters
    ----------
    prefix : str
        Resource letter: ``"c"`` for clips, ``"j"`` for jobs.

    Returns
    -------
    str
        ``prefix``, an underscore and 16 random characters of ``[0-9a-z]`` (80 bits).
    """
    chars = (secrets.choice(PUBLIC_ID_ALPHABET) for _ in range(PUBLIC_ID_LENGTH))
    return prefix + "_" + "".join(chars)


def is_public_id(value: object, prefix: str) -> bool:
    """Whether ``value`` has the form :func:`new_public_id` gives for ``prefix``.

    Lookups check this before any query: a value of another form names no row, and sending it
    to the database is what made a NUL in an id a 500 on Postgres.

    Parameters
    ----------
    value : object
        What a client sent as an id.
    prefix : str
        ``"c"`` for clips, ``"j"`` for jobs.

    Returns
    -------
    bool
        True for ``prefix``, ``_`` and 16 characters of ``[0-9a-z]``.
    """
    return (
        isinstance(value, str)
        and value.startswith(prefix + "_")
        and _PUBLIC_ID.fullmatch(value) is not None
    )


def public_id_format(prefix: str) -> str:
    """Describe the id format for messages: ``"c_ and 16 characters of [0-9a-z]"``."""
    return f"{prefix}_ and {PUBLIC_ID_LENGTH} characters of [0-9a-z]"


class UTCDateTime(TypeDecorator[datetime]):
    """A timestamp stored in UTC and always read back timezone-aware.

    Postgres keeps ``timestamptz``; SQLite has no time zones, so the value is stored as naive
    UTC text and given ``tzinfo=UTC`` on the way out. Naive datetimes are refused on the way in,
    because their zone would be a guess.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        """Convert an aware datetime to UTC (naive UTC for SQLite)."""
        if value is None:
            return None
        if value.tzinfo is None or value.utcoffset() is None:
            raise ValueError(f"naive datetime {value!r}: pass a timezone-aware value")
        value = value.astimezone(UTC)
        if dialect.name == "sqlite":
            return value.replace(tzinfo=None)
        return value

    def process_result_value(self, value: Any, dialect: Dialect) -> datetime | None:
        """Return the stored value as an aware UTC datetime."""
        if value is None:
            return None
        if isinstance(value, str):  # a server default on SQLite comes back as text
            value = datetime.fromisoformat(value)
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


class Base(DeclarativeBase):
    """Declarative base of every table; constraint names follow :data:`NAMING_CONVENTION`."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime()}
