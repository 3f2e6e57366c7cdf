"""Tell a motion file's format from its content.

Text formats are recognised by their keywords (a BVH starts with ``HIERARCHY``; an ASF has
``:bonedata``/``:hierarchy``/``:root`` sections; an AMC has ``:FULLY-SPECIFIED``, ``:DEGREES`` or
``:RADIANS``, or a frame-number line followed by a ``root`` line), the JSON joint format by a
top-level object holding ``"positions"``, NPZ by a zip archive with a ``positions…`` member, and C3D
by the parameter-section signature (byte 2 is ``0x50``) of a binary file.
"""

from __future__ import annotations

import io
import re
import struct
import zipfile

from kinemetric.errors import FormatError

__all__ = ["FORMATS", "sniff_format"]

FORMATS = ("bvh", "amc", "asf", "c3d", "joints")
"""Every name :func:`sniff_format` can return."""

_HEAD_BYTES = 4096
_ASF_HEAD_BYTES = 65536  # an ASF's :documentation may run long before :root
_ASF_KEYS = re.compile(rb"^[ \t]*:(bonedata|hierarchy|root)\b", re.MULTILINE | re.IGNORECASE)
_AMC_KEYS = re.compile(
    rb"^[ \t]*:(fully-specified|degrees|radians)\b", re.MULTILINE | re.IGNORECASE
)
_AMC_FRAME = re.compile(rb"^[ \t]*\d+[ \t]*\r?\n[ \t]*root[ \t]", re.MULTILINE)


def sniff_format(data: bytes, *, path: str | None = None) -> str:
    r"""Return the format name of a motion file from its bytes.

    Parameters
    ----------
    data : bytes
        The file's content (only the start is read, except to find a zip's member names).
    path : str, optional
        File name for the error message.

    Returns
    -------
    str
        One of ``"bvh"``, ``"amc"``, ``"asf"``, ``"c3d"``, ``"joints"``.

    Raises
    ------
    FormatError
        When the bytes are none of these; the message shows what the file starts with.

    Examples
    --------
    >>> sniff_format(b"HIERARCHY\nROOT Hips\n{")
    'bvh'
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"sniff_format expects bytes, got {type(data).__name__}")
    data = bytes(data)
    where = path if path is not None else "<bytes>"
    if not data:
        raise FormatError("empty file: no motion format to recognise", path=where)
    if data.startswith(b"PK\x03\x04"):
        return _sniff_zip(data, where)
    head = data[:_HEAD_BYTES]
    text = head.lstrip(b"\xef\xbb\xbf \t\r\n")
    if text[:9].upper() == b"HIERARCHY":
        return "bvh"
    if text.startswith(b"{") and b'"positions"' in data:
        return "joints"
    if _ASF_KEYS.search(data[:_ASF_HEAD_BYTES]):
        return "asf"
    if _AMC_KEYS.search(head) or _AMC_FRAME.search(head):
        return "amc"
    if len(data) >= 2 and data[1] == 0x50 and not _looks_like_text(data[:1]):
        return "c3d"
    raise FormatError(
        f"unknown motion format: the file starts with {data[:24]!r}; expected a BVH "
        "('HIERARCHY'), an ASF or AMC, a C3D (byte 2 = 0x50), or an NPZ/JSON joint array",
        path=where,
    )


def _looks_like_text(first: bytes) -> bool:
    return first.isalpha() or first in (b"#", b":", b"{", b"[")


def _sniff_zip(data: bytes, where: str) -> str:
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            names = archive.namelist()
    except (
        zipfile.BadZipFile,
        zipfile.LargeZipFile,
        OSError,
        ValueError,
        EOFError,
        struct.error,
        NotImplementedError,
    ) as exc:
        raise FormatError(f"zip archive that cannot be read: {exc}", path=where) from exc
    if any(n.startswith("positions") for n in names):
        return "joints"
    shown = ", ".join(names[:8]) or "no members"
    raise FormatError(
        f"zip archive without a 'positions' array (members: {shown}); expected an NPZ joint array",
        path=where,
    )
