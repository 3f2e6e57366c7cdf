"""Helpers shared by the commands: flag names, ASF lookup, argument types that refuse nonsense."""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

__all__ = ["as_flags", "nearby_skeleton", "positive_int", "seconds", "server_url"]


def positive_int(text: str) -> int:
    """Argument type: an integer >= 1 (``-k``, ``--limit``, ``--jobs``).

    Raises
    ------
    argparse.ArgumentTypeError
        Otherwise, so that argparse prints the usage and exits with 2.
    """
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not >= 1")
    return value


def seconds(text: str) -> float:
    """Argument type: a finite number of seconds > 0 (``--timeout``).

    Raises
    ------
    argparse.ArgumentTypeError
        For ``nan``, ``inf``, zero, negative numbers and non-numbers.
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number of seconds > 0")
    return value


def time_s(text: str) -> float:
    """Argument type: a finite time in seconds >= 0 (``--start``, ``--end``).

    Raises
    ------
    argparse.ArgumentTypeError
        For ``nan``, ``inf``, negative numbers and non-numbers.
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number of seconds >= 0")
    return value


def server_url(text: str) -> str:
    """Argument type: a server base URL, ``http://`` or ``https://`` with a host (``--url``).

    Raises
    ------
    argparse.ArgumentTypeError
        With :func:`kinemetric.client.check_url`'s reason.
    """
    from kinemetric.client import check_url

    try:
        return check_url(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


_FLAGS = {"skeleton": "--skeleton", "units": "--units", "fps": "--fps", "up_axis": "--up-axis"}
_KEYWORD = re.compile(r"\b(skeleton|units|fps|up_axis)=")


def as_flags(message: str) -> str:
    """Say a library message in the command line's words: ``fps=`` becomes ``--fps``.

    The readers name their keyword arguments (``pass skeleton=<path or bytes of the .asf>``,
    ``units= and up_axis= apply to BVH files only``); on the command line the same option is a
    flag, so the message names the flag.

    Parameters
    ----------
    message : str
        The error's text.

    Returns
    -------
    str
        The text with every ``skeleton=``, ``units=``, ``fps=``, ``up_axis=`` as a flag.

    Examples
    --------
    >>> as_flags("fps=0.0: expected a positive number")
    '--fps 0.0: expected a positive number'
    >>> as_flags("pass skeleton=<path or bytes of the .asf>")
    'pass --skeleton ASF'
    >>> as_flags("units= and up_axis= apply to BVH files only")
    '--units and --up-axis apply to BVH files only'
    """
    message = message.replace("skeleton=<path or bytes of the .asf>", "skeleton=ASF")

    def flag(match: re.Match[str]) -> str:
        end = match.end()
        follows_value = end < len(message) and message[end] not in " ,.;:)"
        return _FLAGS[match.group(1)] + (" " if follows_value else "")

    return _KEYWORD.sub(flag, message)


def nearby_skeleton(amc: Path) -> Path | None:
    """Find the ASF of an AMC file (:func:`kinemetric.client.nearby_skeleton`)."""
    from kinemetric.client import nearby_skeleton as find  # httpx only when a command needs it

    return find(amc)
