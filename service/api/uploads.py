"""Streaming upload handling: multipart bodies under a size limit, and zip archives in memory.

:func:`read_multipart` consumes the request body chunk by chunk and feeds a streaming multipart
parser, counting bytes as they arrive. The limit is enforced while reading, so an oversized
upload is refused with 413 before anything is stored, also for a chunked body that announces no
``Content-Length``; a ``Content-Length`` that is already too big is refused before the first
chunk is read.

:func:`read_amc_zip` reads a zip of one ``.asf`` and its ``.amc`` files without extracting it:
members are read into memory through bounded reads, their number and total uncompressed size are
capped (the sizes a zip header announces are not trusted), and names that try to leave the
archive (``../``, absolute paths) are refused.
"""

from __future__ import annotations

import io
import posixpath
import zipfile
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Literal, overload

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header

from service.api.errors import PayloadTooLarge, UnprocessableEntity

__all__ = [
    "FORM_OVERHEAD_BYTES",
    "MultipartForm",
    "UploadedFile",
    "ZipClip",
    "ZipLimits",
    "ZIP_MAGIC",
    "is_zip",
    "read_amc_zip",
    "read_multipart",
]

FORM_OVERHEAD_BYTES = 64 * 1024
"""Bytes allowed on top of ``max_upload_bytes`` for boundaries, part headers and text fields."""

ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_MAX_PARTS = 16
_MAX_FIELD_BYTES = 16 * 1024
_MAX_HEADER_BYTES = 8 * 1024
_IGNORED_ZIP_PREFIXES = ("__MACOSX/",)
_IGNORED_ZIP_NAMES = (".DS_Store", "Thumbs.db")


@dataclass(frozen=True)
class UploadedFile:
    """One file part of a multipart body, held in memory.

    Parameters
    ----------
    field : str
        The form field name (``file``, ``skeleton``).
    filename : str or None
        The client's file name, without any directory part.
    content_type : str or None
        The part's declared media type (informative only; formats are sniffed).
    data : bytes
        The content.
    """

    field: str
    filename: str | None
    content_type: str | None
    data: bytes


@dataclass
class MultipartForm:
    """The parts of a multipart body: files and text fields by field name."""

    files: dict[str, list[UploadedFile]] = field(default_factory=dict)
    fields: dict[str, list[str]] = field(default_factory=dict)

    def reject_unknown(self, allowed: tuple[str, ...]) -> None:
        """Refuse parts whose names are not in ``allowed`` (a typo should not pass silently).

        Raises
        ------
        UnprocessableEntity
            Naming the unknown parts and the accepted ones.
        """
        unknown = sorted((set(self.files) | set(self.fields)) - set(allowed))
        if unknown:
            raise UnprocessableEntity(
                f"unknown form field(s) {', '.join(map(repr, unknown))}; this endpoint accepts "
                f"{', '.join(allowed)}"
            )

    @overload
    def file(self, name: str, *, required: Literal[True]) -> UploadedFile: ...

    @overload
    def file(self, name: str, *, required: bool = False) -> UploadedFile | None: ...

    def file(self, name: str, *, required: bool = False) -> UploadedFile | None:
        """Return the single file part ``name``.

        Raises
        ------
        UnprocessableEntity
            When the part is required and absent, or sent more than once.
        """
        parts = self.files.get(name, [])
        if len(parts) > 1:
            raise UnprocessableEntity(f"send exactly one '{name}' file part, got {len(parts)}")
        if not parts:
            if name in self.fields:
                raise UnprocessableEntity(
                    f"'{name}' must be a file part (with a filename), not a text field"
                )
            if required:
                raise UnprocessableEntity(f"the multipart form needs a '{name}' file part")
            return None
        return parts[0]

    def text(self, name: str) -> str | None:
        """Return the single text field ``name`` (``None`` when absent).

        Raises
        ------
        UnprocessableEntity
            When the field is sent more than once.
        """
        values = self.fields.get(name, [])
        if len(values) > 1:
            raise UnprocessableEntity(f"send the '{name}' field at most once, got {len(values)}")
        return values[0] if values else None


def _safe_filename(raw: str | None) -> str | None:
    if raw is None:
        return None
    name = raw.replace("\\", "/").rsplit("/", 1)[-1].strip()
    name = "".join(ch for ch in name if ch.isprintable())
    return name or None


class _Collector:
    """Callbacks of :class:`MultipartParser` that build a :class:`MultipartForm`."""

    def __init__(self, max_file_bytes: int) -> None:
        self.form = MultipartForm()
        self.max_file_bytes = max_file_bytes
        self.file_bytes = 0
        self.n_parts = 0
        self._header_field = bytearray()
        self._header_value = bytearray()
        self._headers: dict[str, bytes] = {}
        self._buffer = bytearray()

    def on_part_begin(self) -> None:
        self.n_parts += 1
        if self.n_parts > _MAX_PARTS:
            raise UnprocessableEntity(f"a form may hold at most {_MAX_PARTS} parts")
        self._headers = {}
        self._buffer = bytearray()

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]
        if len(self._header_value) > _MAX_HEADER_BYTES:
            raise UnprocessableEntity("a multipart part header is too long")

    def on_header_end(self) -> None:
        self._headers[self._header_field.decode("latin-1").lower()] = bytes(self._header_value)
        self._header_field = bytearray()
        self._header_value = bytearray()

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        self._buffer += data[start:end]
        if self._is_file():
            self.file_bytes += end - start
            if self.file_bytes > self.max_file_bytes:
                raise PayloadTooLarge(
                    f"the upload is larger than the limit of {self.max_file_bytes} bytes "
                    "(KINEMETRIC_MAX_UPLOAD_BYTES)"
                )
        elif len(self._buffer) > _MAX_FIELD_BYTES:
            raise UnprocessableEntity(f"a text field may hold at most {_MAX_FIELD_BYTES} bytes")

    def _disposition(self) -> tuple[bytes, dict[bytes, bytes]]:
        return parse_options_header(self._headers.get("content-disposition", b""))

    def _is_file(self) -> bool:
        _, options = self._disposition()
        return b"filename" in options or b"filename*" in options

    def on_part_end(self) -> None:
        kind, options = self._disposition()
        name = options.get(b"name")
        if kind != b"form-data" or name is None:
            raise UnprocessableEntity("every multipart part needs 'Content-Disposition: form-data'")
        field_name = name.decode("utf-8", "replace")
        if self._is_file():
            raw_name = options.get(b"filename")
            ctype = self._headers.get("content-type")
            self.form.files.setdefault(field_name, []).append(
                UploadedFile(
                    field=field_name,
                    filename=_safe_filename(
                        raw_name.decode("utf-8", "replace") if raw_name else None
                    ),
                    content_type=ctype.decode("latin-1") if ctype else None,
                    data=bytes(self._buffer),
                )
            )
        else:
            try:
                value = self._buffer.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise UnprocessableEntity(f"the '{field_name}' field is not valid UTF-8") from exc
            self.form.fields.setdefault(field_name, []).append(value)
        self._buffer = bytearray()


async def read_multipart(
    content_type: str | None,
    content_length: str | None,
    chunks: AsyncIterator[bytes],
    *,
    max_file_bytes: int,
) -> MultipartForm:
    """Parse a ``multipart/form-data`` body while it streams in, under a size limit.

    Parameters
    ----------
    content_type : str or None
        The request's ``Content-Type`` header (must carry a boundary).
    content_length : str or None
        The request's ``Content-Length`` header, when sent.
    chunks : async iterator of bytes
        The body as it arrives (``request.stream()``).
    max_file_bytes : int
        Largest total size of the file parts; the whole body may exceed it only by
        :data:`FORM_OVERHEAD_BYTES`.

    Returns
    -------
    MultipartForm
        The files and fields, in memory.

    Raises
    ------
    PayloadTooLarge
        As soon as the limit is passed (or up front from ``Content-Length``).
    UnprocessableEntity
        When the body is not multipart/form-data or is malformed.
    """
    kind, options = parse_options_header(content_type or "")
    boundary = options.get(b"boundary")
    if kind != b"multipart/form-data" or not boundary:
        raise UnprocessableEntity(
            "send the upload as multipart/form-data with a 'file' part "
            f"(got Content-Type {content_type or 'none'!r})"
        )
    max_body = max_file_bytes + FORM_OVERHEAD_BYTES
    too_large = PayloadTooLarge(
        f"the upload is larger than the limit of {max_file_bytes} bytes "
        "(KINEMETRIC_MAX_UPLOAD_BYTES)"
    )
    if content_length is not None:
        try:
            announced = int(content_length)
        except ValueError as exc:
            raise UnprocessableEntity("the Content-Length header is not a number") from exc
        if announced > max_body:
            raise too_large
    collector = _Collector(max_file_bytes)
    parser = MultipartParser(
        boundary,
        callbacks={
            "on_part_begin": collector.on_part_begin,
            "on_part_data": collector.on_part_data,
            "on_part_end": collector.on_part_end,
            "on_header_field": collector.on_header_field,
            "on_header_value": collector.on_header_value,
            "on_header_end": collector.on_header_end,
        },
    )
    received = 0
    try:
        async for chunk in chunks:
            if not chunk:
                continue
            received += len(chunk)
            if received > max_body:
                raise too_large
            parser.write(chunk)
        parser.finalize()
    except MultipartParseError as exc:
        raise UnprocessableEntity(f"the multipart body is malformed: {exc}") from exc
    return collector.form


def is_zip(data: bytes) -> bool:
    """Whether ``data`` starts like a zip archive."""
    return data[:4] in ZIP_MAGIC


@dataclass(frozen=True)
class ZipLimits:
    """Caps on what a zip upload may hold.

    Parameters
    ----------
    max_entries : int
        Most members (directories included).
    max_total_bytes : int
        Most uncompressed bytes over all members read.
    max_member_bytes : int
        Most uncompressed bytes of one member (one clip is never larger than a direct upload).
    max_clips : int
        Most ``.amc`` members (each becomes a clip); counted before anything is unpacked.
    max_ratio : float
        Largest ratio of a member's uncompressed bytes to its compressed bytes, checked once
        the member has unpacked past ``ratio_floor_bytes``.
    ratio_floor_bytes : int
        Members that unpack to no more than this are never refused for their ratio (a small
        file of repeated lines packs well and costs nothing).
    """

    max_entries: int = 2000
    max_total_bytes: int = 256 * 1024 * 1024
    max_member_bytes: int = 64 * 1024 * 1024
    max_clips: int = 500
    max_ratio: float = 50.0
    ratio_floor_bytes: int = 1024 * 1024


@dataclass(frozen=True)
class ZipClip:
    """One AMC of a zip, with the archive's skeleton."""

    name: str
    amc: bytes
    asf_name: str
    asf: bytes


def _check_member_name(name: str) -> None:
    normalised = name.replace("\\", "/")
    parts = [p for p in normalised.split("/") if p not in ("", ".")]
    if normalised.startswith("/") or (len(normalised) > 1 and normalised[1] == ":"):
        raise UnprocessableEntity(f"the zip member {name!r} has an absolute path")
    if ".." in parts:
        raise UnprocessableEntity(f"the zip member {name!r} points outside the archive ('..')")


_READ_CHUNK_BYTES = 64 * 1024


def _inflate_member(
    archive: zipfile.ZipFile, info: zipfile.ZipInfo, limits: ZipLimits, budget: int, packed: int
) -> bytes:
    """Unpack one member chunk by chunk, refusing it as soon as it passes a limit.

    Parameters
    ----------
    archive : zipfile.ZipFile
        The open archive.
    info : zipfile.ZipInfo
        The member.
    limits : ZipLimits
        The caps.
    budget : int
        Uncompressed bytes the archive may still unpack to (what ``max_total_bytes`` leaves).
    packed : int
        Compressed bytes the member can consume: its header's size, but never more than the
        archive itself (so a header that lies upwards cannot hide a high ratio).

    Returns
    -------
    bytes
        The content.

    Raises
    ------
    PayloadTooLarge
        When the member passes ``max_member_bytes``, the archive's remaining budget, or the
        compression ratio; counted on the bytes actually unpacked, never on the header's sizes.
    UnprocessableEntity
        When the member cannot be read (bad CRC, unknown method, truncated data).
    """
    chunks: list[bytes] = []
    size = 0
    ratio_cap = max(limits.ratio_floor_bytes, limits.max_ratio * max(packed, 1))
    try:
        with archive.open(info) as member:
            while chunk := member.read(_READ_CHUNK_BYTES):
                size += len(chunk)
                if size > limits.max_member_bytes:
                    raise PayloadTooLarge(
                        f"the zip member {info.filename!r} unpacks to more than "
                        f"{limits.max_member_bytes} bytes (KINEMETRIC_MAX_UPLOAD_BYTES)"
                    )
                if size > budget:
                    raise PayloadTooLarge(
                        f"the zip unpacks to more than {limits.max_total_bytes} bytes in all "
                        "(KINEMETRIC_MAX_ZIP_INFLATED_BYTES)"
                    )
                if size > ratio_cap:
                    raise PayloadTooLarge(
                        f"the zip member {info.filename!r} unpacks more than "
                        f"{limits.max_ratio:g} times its packed size of {packed} bytes "
                        "(KINEMETRIC_MAX_ZIP_RATIO): motion files do not compress that well"
                    )
                chunks.append(chunk)
    except (zipfile.BadZipFile, NotImplementedError, OSError, EOFError) as exc:
        raise UnprocessableEntity(
            f"the zip member {info.filename!r} cannot be read: {exc}"
        ) from exc
    return b"".join(chunks)


def read_amc_zip(data: bytes, limits: ZipLimits = ZipLimits()) -> list[ZipClip]:
    """Read a zip of one ASF skeleton and its AMC motions, in memory.

    Parameters
    ----------
    data : bytes
        The archive.
    limits : ZipLimits
        Caps on the number of members and their total uncompressed size.

    Returns
    -------
    list of ZipClip
        One per ``.amc`` member, in archive order, each with the one ``.asf``.

    Raises
    ------
    UnprocessableEntity
        When the archive is broken or encrypted, a member name leaves the archive, it holds
        other files than one ``.asf`` and ``.amc`` files, or no AMC at all.
    PayloadTooLarge
        When it holds too many members or ``.amc`` motions, too many uncompressed bytes, or a
        member that unpacks more than ``limits.max_ratio`` times its packed size.
    """
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, ValueError) as exc:
        raise UnprocessableEntity(f"the zip archive cannot be read: {exc}") from exc
    with archive:
        infos = archive.infolist()
        if len(infos) > limits.max_entries:
            raise PayloadTooLarge(
                f"the zip holds {len(infos)} members; at most {limits.max_entries} are accepted"
            )
        n_amc = sum(1 for i in infos if i.filename.lower().endswith(".amc") and not i.is_dir())
        if n_amc > limits.max_clips:
            raise PayloadTooLarge(
                f"the zip holds {n_amc} .amc motions; one request may create at most "
                f"{limits.max_clips} clips (KINEMETRIC_MAX_CLIPS_PER_UPLOAD): split it into "
                "several zips"
            )
        asf: list[tuple[str, bytes]] = []
        amc: list[tuple[str, bytes]] = []
        others: list[str] = []
        budget = limits.max_total_bytes
        for info in infos:
            _check_member_name(info.filename)
            base = posixpath.basename(info.filename.replace("\\", "/"))
            if info.is_dir() or info.filename.startswith(_IGNORED_ZIP_PREFIXES):
                continue
            if base in _IGNORED_ZIP_NAMES:
                continue
            ext = posixpath.splitext(base)[1].lower()
            if ext not in (".asf", ".amc"):
                others.append(info.filename)
                continue
            if info.flag_bits & 0x1:
                raise UnprocessableEntity(f"the zip member {info.filename!r} is encrypted")
            # The header's sizes are only used to refuse early; the limits that count are
            # checked on the bytes actually unpacked, while they stream (_inflate_member).
            if info.file_size > limits.max_member_bytes:
                raise PayloadTooLarge(
                    f"the zip member {info.filename!r} unpacks to more than "
                    f"{limits.max_member_bytes} bytes (KINEMETRIC_MAX_UPLOAD_BYTES)"
                )
            if info.file_size > budget:
                raise PayloadTooLarge(
                    f"the zip unpacks to more than {limits.max_total_bytes} bytes in all "
                    "(KINEMETRIC_MAX_ZIP_INFLATED_BYTES)"
                )
            packed = min(info.compress_size, len(data))
            content = _inflate_member(archive, info, limits, budget, packed)
            budget -= len(content)
            (asf if ext == ".asf" else amc).append((base, content))
    if others:
        shown = ", ".join(repr(n) for n in others[:5]) + (" …" if len(others) > 5 else "")
        raise UnprocessableEntity(
            "a zip upload may hold only one .asf skeleton and its .amc files; "
            f"it also holds {shown}"
        )
    if len(asf) != 1:
        raise UnprocessableEntity(
            f"a zip upload needs exactly one .asf skeleton, it holds {len(asf)}"
        )
    if not amc:
        raise UnprocessableEntity("the zip holds no .amc motion")
    asf_name, asf_bytes = asf[0]
    return [ZipClip(name=n, amc=b, asf_name=asf_name, asf=asf_bytes) for n, b in amc]
