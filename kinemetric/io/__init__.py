"""Reading motion files: one entry point over every format, and the canonical skeleton.

:func:`load_motion` takes a path or bytes, tells the format from the content (:func:`sniff_format`)
unless told, and returns a :class:`Motion` in metres, Y-up. :func:`to_canonical` maps it onto the
15 joints of METHOD.md section 1.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from kinemetric.errors import AMCParseError, FormatError
from kinemetric.io.limits import check_fps
from kinemetric.io.motion import Motion
from kinemetric.io.skeleton import (
    CANONICAL_JOINTS,
    CANONICAL_PARENTS,
    CanonicalMotion,
    to_canonical,
)
from kinemetric.io.sniff import FORMATS, sniff_format

__all__ = [
    "CANONICAL_JOINTS",
    "CANONICAL_PARENTS",
    "FORMATS",
    "CanonicalMotion",
    "Motion",
    "load_motion",
    "sniff_format",
    "to_canonical",
]

Source = str | os.PathLike | bytes | bytearray | memoryview


def _read_source(source: Source, what: str) -> tuple[bytes, str | None]:
    if isinstance(source, bytes | bytearray | memoryview):
        return bytes(source), None
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        return path.read_bytes(), str(path)
    raise TypeError(f"{what} must be a path or bytes, got {type(source).__name__}")


def load_motion(
    source: Source,
    format: str | None = None,
    skeleton: Source | None = None,
    *,
    fps: float | None = None,
    name: str | None = None,
    units: str | None = None,
    up_axis: str | None = None,
) -> Motion:
    """Read a motion file of any supported format.

    Parameters
    ----------
    source : str, path-like or bytes
        The clip: a file path or the file's bytes.
    format : {"bvh", "amc", "c3d", "joints"}, optional
        The format; told from the content when not given (the extension is not trusted).
    skeleton : str, path-like or bytes, optional
        The ASF skeleton, required for an AMC clip.
    fps : float, optional
        Frame rate, 0.1-10,000 fps. Needed for AMC (which has none; 120 is assumed otherwise, a
        diagnostic); for the other formats it overrides the file's rate, noted in the
        diagnostics.
    name : str, optional
        Clip name; the file name when ``source`` is a path.
    units : {"m", "cm", "mm", "inch"}, optional
        BVH only: the file's length unit, instead of the guess from the skeleton size.
    up_axis : {"y", "z"}, optional
        BVH only: the file's up axis, instead of the guess from the motion.

    Returns
    -------
    Motion
        World joint positions of the file's skeleton, metres, Y-up.

    Raises
    ------
    FormatError
        When the format cannot be told, is unknown, or is an ASF skeleton given as the clip.
    MotionParseError
        The format's own subclass for malformed content.
    OSError
        When a path cannot be read.
    ValueError
        When ``fps``, ``units`` or ``up_axis`` is not a valid value, or ``units``/``up_axis`` is
        given for a format other than BVH.
    """
    data, path = _read_source(source, "source")
    where = path if path is not None else (name or "<bytes>")
    if name is None and path is not None:
        name = Path(path).name
    if fps is not None:
        fps = check_fps(fps)
    fmt = format.lower() if format is not None else sniff_format(data, path=where)
    if fmt not in FORMATS:
        raise FormatError(f"unknown format {format!r}: expected one of {FORMATS}", path=where)
    if fmt == "asf":
        raise FormatError(
            "this is an ASF skeleton, not a clip: load its AMC motion and pass the ASF as "
            "skeleton=",
            path=where,
        )
    if fmt != "bvh" and (units is not None or up_axis is not None):
        raise ValueError(f"units= and up_axis= apply to BVH files only, not to {fmt!r}")
    if fmt == "bvh":
        from kinemetric.io.bvh import read_bvh

        motion = read_bvh(data, path=where, name=name, units=units, up_axis=up_axis)
    elif fmt == "amc":
        from kinemetric.io.asfamc import read_amc, read_asf

        if skeleton is None:
            raise AMCParseError(
                "an AMC clip needs its ASF skeleton: pass skeleton=<path or bytes of the .asf>",
                path=where,
            )
        asf_data, asf_path = _read_source(skeleton, "skeleton")
        if asf_path is None:  # name the clip the skeleton belongs to, so a message says where
            asf_path = f"skeleton of {name}" if name else "<skeleton bytes>"
        asf = read_asf(asf_data, path=asf_path)
        return read_amc(data, asf, path=where, fps=fps, name=name)
    elif fmt == "c3d":
        from kinemetric.io.c3d import read_c3d

        motion = read_c3d(data, path=where)
    else:
        from kinemetric.io.joints import read_joint_array

        motion = read_joint_array(data, path=where)
    changes: dict = {}
    if motion.name is None and name is not None:
        changes["name"] = name
    if fps is not None and fps != motion.fps:
        changes["fps"] = float(fps)
        note = f"frame rate {fps:g} fps given by the caller overrides the file's {motion.fps:g} fps"
        changes["diagnostics"] = (*motion.diagnostics, note)
    return dataclasses.replace(motion, **changes) if changes else motion
