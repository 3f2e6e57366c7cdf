"""Tell a motion file's format from its content.

Text formats are recognised by their keywords (a BVH starts with ``HIERARCHY``; an ASF has
``:bonedata``/``:hierarchy``/``:root`` sections; an AMC has ``:FULLY-SPECIFIED``, ``:DEGREES`` or
``:RADIANS``, or a frame-number line followed by a ``root`` line), the JSON joint format by a
top-level object holding ``"positions"``, NPZ by a zip archive with a ``positions…`` member, and C3D
by its header: the key byte ``0x50`` at byte 2, a parameter-section pointer of at least block 2
that lies inside the file, there a parameter header with at least one block and a known processor
type (Intel, DEC or MIPS), a data block after the parameters, and a first parameter-group record
with an ASCII name.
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
_C3D_PROCESSORS = (84, 85, 86)  # Intel, DEC, MIPS (SGI): byte 4 of the parameter section
_C3D_NAME = re.compile(rb"[A-Za-z0-9_]+")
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
    if _looks_like_c3d(data):
        return "c3d"
    raise FormatError(
        f"unknown motion format: the file starts with {data[:24]!r}; expected a BVH "
        "('HIERARCHY'), an ASF or AMC, a C3D (a 512-byte header with key byte 0x50 and a "
        "parameter section), or an NPZ/JSON joint array",
        path=where,
    )


def _looks_like_c3d(data: bytes) -> bool:
    """Whether the bytes start like a C3D file: header, key byte and parameter section.

    Byte 1 of a C3D is the key ``0x50`` and byte 0 the 512-byte block where the parameter
    section starts (2 or more: block 1 is the header). That section's 4-byte header holds, at
    its bytes 2 and 3, the number of parameter blocks (at least 1) and the processor type: 84
    (Intel), 85 (DEC) or 86 (MIPS). The header's data-block pointer (word 9) lies after the
    parameter blocks, and the first group or parameter record that follows has a name of 1-127
    ASCII letters, digits or underscores and a non-zero group id. A PNG (whose byte 1 is ``P``),
    JPEG, PDF, gzip or ELF file may have 0x50 at byte 1 by chance, but not this structure.
    """
    if len(data) < 512 or data[1] != 0x50:
        return False
    block = data[0]
    start = (block - 1) * 512
    if block < 2 or len(data) < start + 512:
        return False
    n_blocks, processor = data[start + 2], data[start + 3]
    if n_blocks < 1 or processor not in _C3D_PROCESSORS:
        return False
    order = ">" if processor == 86 else "<"  # MIPS is big-endian
    (data_block,) = struct.unpack_from(order + "H", data, 16)
    if data_block < block + n_blocks:
        return False
    name_length, group_id = struct.unpack_from("bb", data, start + 4)
    name = data[start + 6 : start + 6 + abs(name_length)]
    return group_id != 0 and name_length != 0 and _C3D_NAME.fullmatch(name) is not None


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
