"""Checks every request input goes through: text, numbers, and how values are echoed back.

- **Text.** :func:`has_control_characters` is the one rule for request text (ids, labels, names,
  filters, query and path parameters, form fields): a character that is not printable (NUL and
  the other C0/C1 controls, lone surrogates, line and paragraph separators) is refused with 422.
  Postgres cannot store NUL in text at all (it was a 500), and such characters break logs and
  file names.
- **Numbers.** :func:`parse_ascii_int` and :func:`parse_ascii_float` read a number written in
  ASCII decimal only. Python's ``int`` and ``float`` also accept other scripts' digits
  (``int("٣") == 3``), underscores (``int("1_0") == 10``) and surrounding blanks, so a form or
  query value that no client means as a number was accepted.
- **Echoes.** :func:`shown` is how a client's value appears in an error message: quoted and cut
  to :data:`ECHO_CHARS` characters with an ellipsis, so a 20 MB id does not come back as a
  20 MB answer.
"""

from __future__ import annotations

import math
import re
from typing import Annotated, Any

from pydantic import BeforeValidator, ValidationInfo

__all__ = [
    "AsciiFloat",
    "ASCII_FORM_INT",
    "AsciiInt",
    "ECHO_CHARS",
    "FormFloat",
    "FormInt",
    "MAX_DETAIL_CHARS",
    "has_control_characters",
    "parse_ascii_float",
    "parse_ascii_int",
    "shorten",
    "shown",
]

ECHO_CHARS = 80
"""Most characters of a client's value repeated in an error message."""

MAX_DETAIL_CHARS = 2000
"""Most characters of any error ``detail`` (a last bound on what a message can echo)."""

_ASCII_INT = re.compile(r"[+-]?[0-9]+")
_ASCII_FLOAT = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")


def has_control_characters(value: str) -> bool:
    """Whether ``value`` holds a character that is not printable.

    Parameters
    ----------
    value : str
        The text to check.

    Returns
    -------
    bool
        True when any character fails :meth:`str.isprintable` (NUL, tabs, newlines, the C1
        controls, lone surrogates, U+2028/U+2029 and the like); the ASCII space is printable.
    """
    return not value.isprintable()


def shorten(value: str, limit: int = ECHO_CHARS) -> str:
    """Return ``value`` cut to ``limit`` characters, the last one an ellipsis when it was cut."""
    return value if len(value) <= limit else value[: limit - 1] + "…"


def shown(value: object, limit: int = ECHO_CHARS) -> str:
    """Return how a client's value is quoted in a message: ``repr`` cut to ``limit`` characters.

    Parameters
    ----------
    value : object
        What the client sent (usually a str).
    limit : int
        Most characters of the result.

    Returns
    -------
    str
        ``repr(value)`` when short enough, else its first characters, an ellipsis and the
        closing quote (``'c_aaaa…'``), so a long id still reads as a quoted value.
    """
    text = repr(value)
    if len(text) <= limit:
        return text
    if isinstance(value, str):
        return text[: limit - 2] + "…" + text[-1]
    return text[: limit - 1] + "…"


def _read_int(value: str) -> int | None:
    text = value.strip()
    if len(text) > 20 or not _ASCII_INT.fullmatch(text):
        return None
    return int(text)


def _read_float(value: str) -> float | None:
    text = value.strip()
    if len(text) > 40 or not _ASCII_FLOAT.fullmatch(text):
        return None
    number = float(text)
    return number if math.isfinite(number) else None  # 1e999 overflows to inf


def parse_ascii_int(value: str, field: str) -> int:
    """Read an integer written in ASCII decimal digits (an optional sign, no blanks inside).

    Parameters
    ----------
    value : str
        The text sent; blanks around it are ignored.
    field : str
        The field's name, for the message.

    Returns
    -------
    int
        The number.

    Raises
    ------
    ValueError
        When ``value`` is anything else (other scripts' digits, ``1_0``, ``1.0``, ``0x10``, more
        than 20 characters); the message names ``field`` and quotes the value.
    """
    number = _read_int(value)
    if number is None:
        raise ValueError(f"{field} must be an integer in ASCII digits, got {shown(value)}")
    return number


def parse_ascii_float(value: str, field: str) -> float:
    """Read a finite decimal number written in ASCII (``30``, ``29.97``, ``.5``, ``1e2``).

    Parameters
    ----------
    value : str
        The text sent; blanks around it are ignored.
    field : str
        The field's name, for the message.

    Returns
    -------
    float
        The number.

    Raises
    ------
    ValueError
        When ``value`` is anything else (other scripts' digits, ``1_0``, ``inf``, ``nan``,
        ``0x10``, a value that overflows); the message names ``field`` and quotes the value.
    """
    number = _read_float(value)
    if number is None:
        raise ValueError(f"{field} must be a decimal number in ASCII digits, got {shown(value)}")
    return number


def _ascii_int_param(value: Any) -> Any:
    if isinstance(value, str):
        number = _read_int(value)
        if number is None:
            raise ValueError(f"expected an integer in ASCII digits, got {shown(value)}")
        return number
    return value


def _ascii_float_param(value: Any) -> Any:
    if isinstance(value, str):
        number = _read_float(value)
        if number is None:
            raise ValueError(f"expected a decimal number in ASCII digits, got {shown(value)}")
        return number
    return value


AsciiInt = Annotated[int, BeforeValidator(_ascii_int_param)]
"""An ``int`` query or path parameter that must be written in ASCII digits (pydantic alone also
takes ``1_0`` and ``3.0``)."""

AsciiFloat = Annotated[float, BeforeValidator(_ascii_float_param)]
"""A ``float`` query parameter that must be a decimal number in ASCII (not ``1_0`` or ``inf``)."""


def _form_int(value: Any, info: ValidationInfo) -> Any:
    return parse_ascii_int(value, info.field_name or "value") if isinstance(value, str) else value


def _form_float(value: Any, info: ValidationInfo) -> Any:
    return parse_ascii_float(value, info.field_name or "value") if isinstance(value, str) else value


ASCII_FORM_INT = BeforeValidator(_form_int)
"""The validator of :data:`FormInt`, to put after a field's own constraints
(``Annotated[int, Field(ge=1), ASCII_FORM_INT]`` keeps ``minimum`` in the JSON schema)."""

FormInt = Annotated[int, ASCII_FORM_INT]
"""An ``int`` multipart form field written in ASCII digits; a bad one is refused with
:func:`parse_ascii_int`'s message, which names the field ("k must be an integer in ASCII …")."""

FormFloat = Annotated[float, BeforeValidator(_form_float)]
"""A ``float`` multipart form field: a finite decimal number in ASCII
(:func:`parse_ascii_float`)."""
