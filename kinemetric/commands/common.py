"""Helpers shared by the file commands (``inspect``, ``features``): flag names, ASF lookup."""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["as_flags", "nearby_skeleton"]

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
    """Find the ASF of an AMC file the way ``kinemetric import`` does for a folder.

    The candidates are the ASF files of the AMC's folder, of its parent folder and of that
    parent's subfolders (the HDM05 layout ``asf/HDM_bd.asf`` beside ``kick/HDM_bd_….amc``);
    :func:`kinemetric.client.find_skeleton` chooses: the only one of the AMC's folder, else the
    longest whose name begins the AMC's.

    Parameters
    ----------
    amc : Path
        The motion file.

    Returns
    -------
    Path or None
        The skeleton found, or None.
    """
    from kinemetric.client import find_skeleton

    folder = amc.resolve().parent
    candidates: set[Path] = set()
    for pattern_root, pattern in ((folder, "*"), (folder.parent, "*"), (folder.parent, "*/*")):
        candidates.update(
            p for p in pattern_root.glob(pattern) if p.is_file() and p.suffix.lower() == ".asf"
        )
    return find_skeleton(amc.resolve(), sorted(candidates))
