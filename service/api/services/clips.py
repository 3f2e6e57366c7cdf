"""Use cases of clips: upload (single file or zip), read, list, relabel, delete, download.

Each use case does its reads and writes inside one ``with session.begin():`` block. An upload
stores its bytes in the blob store *before* the transaction that inserts its clips and their
ingest jobs (all the clips of a zip in one transaction), so a worker never sees a clip without
its file; the transaction checks the blobs again under the blob lock, and blobs that no clip
names (a failed insert, a deleted clip) are collected by :mod:`service.core.blobgc`.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import logging
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session

from kinemetric.errors import FormatError
from kinemetric.io import sniff_format
from service.api.errors import (
    Conflict,
    NotFound,
    PayloadTooLarge,
    UnprocessableEntity,
    UnsupportedFormat,
)
from service.api.inputs import has_control_characters, shown
from service.api.schemas import MAX_TEXT, ClipOut, ClipPatch, SearchFilter
from service.api.services.filters import check_known_labels
from service.api.uploads import UploadedFile, ZipLimits, is_zip, read_amc_zip
from service.core.blobgc import collect_blobs, ensure_blobs, lock_blobs
from service.core.blobstore import BlobNotFound, BlobStore
from service.core.db.base import new_public_id, utcnow
from service.core.db.enums import ClipStatus, LabelSource
from service.core.db.feedback import FeedbackRepository
from service.core.db.models import Clip
from service.core.db.queue import JobRepository, begin_write, enqueue_ingest
from service.core.db.repositories import UNSET, CatalogRepository, ClipRepository
from service.core.filters import ClipFilter, ClipMetadata, filter_mask
from service.core.settings import Settings
from service.core.suggestions import Suggestion, SuggestionSet

__all__ = [
    "CLIP_FORMATS",
    "ClipUpload",
    "StoredFile",
    "clip_file",
    "decode_cursor",
    "delete_clip",
    "encode_cursor",
    "get_clip",
    "list_clips",
    "patch_clip",
    "prepare_upload",
    "prepare_uploads",
    "prepare_zip_upload",
    "store_upload",
    "store_uploads",
    "zip_limits",
]

log = logging.getLogger(__name__)

CLIP_FORMATS = ("bvh", "amc", "c3d", "joints")
_EXTENSIONS = {"bvh": ".bvh", "amc": ".amc", "c3d": ".c3d", "joints": ".npz"}
_SHA256 = re.compile(r"[0-9a-f]{64}")
_CURSOR_PREFIX = "k1:"
_MAX_ID = 2**31 - 1  # clip.id is a 32-bit INTEGER column
MAX_NAME_CHARS = MAX_TEXT  # clip.name and clip.label columns


@dataclass(frozen=True)
class ClipUpload:
    """One clip about to be stored: its bytes, sniffed format and form fields."""

    data: bytes
    format: str
    name: str
    label: str | None
    skeleton: bytes | None = None


@dataclass(frozen=True)
class StoredFile:
    """The original bytes of a clip and a safe download name."""

    data: bytes
    filename: str
    filename_utf8: str = ""  # the name with its non-ASCII letters, for ``filename*``


def _default_name(filename: str | None, fmt: str) -> str:
    """Name a clip after its file when the client gave no ``name``: the file name's stem.

    The file name is the client's software's, not a value the client typed, so it is made to
    fit rather than refused: control characters are dropped and a stem over
    :data:`MAX_NAME_CHARS` characters is cut (it was a 422 for names over 255 characters).
    """
    if filename:
        cleaned = "".join(ch for ch in filename if not has_control_characters(ch)).strip()
        stem = cleaned.rsplit(".", 1)[0] if "." in cleaned[1:] else cleaned
        name = (stem.strip() or cleaned)[:MAX_NAME_CHARS].strip()
        if name:
            return name
    return f"upload.{fmt}"


def _sniff(data: bytes, what: str) -> str:
    if not data:
        raise UnprocessableEntity(f"the {what} is empty")
    try:
        return sniff_format(data)
    except FormatError as exc:
        raise UnsupportedFormat(
            f"the {what} is not a recognised motion format (BVH, ASF/AMC, C3D or joint "
            f"arrays, decided by content): {exc}"
        ) from exc


def prepare_upload(
    file: UploadedFile,
    skeleton: UploadedFile | None,
    *,
    label: str | None,
    name: str | None,
) -> ClipUpload:
    """Check one uploaded motion file (not a zip) and decide its format by content.

    Parameters
    ----------
    file : UploadedFile
        The ``file`` part.
    skeleton : UploadedFile or None
        The ``skeleton`` part (an ASF), needed by an AMC.
    label, name : str or None
        The form fields, already checked (:class:`~service.api.schemas.ClipUploadForm`): stripped,
        at most ``MAX_TEXT`` characters, no control character; None when not given.

    Returns
    -------
    ClipUpload
        What :func:`store_upload` stores.

    Raises
    ------
    UnsupportedFormat
        When the bytes are no known format (415).
    UnprocessableEntity
        For an ASF sent alone, an AMC without (or with a wrong) skeleton, or a skeleton sent
        with a format that has its skeleton inside.
    """
    fmt = _sniff(file.data, "file")
    if fmt == "asf":
        raise UnprocessableEntity(
            "an ASF file is a skeleton, not a clip: send the .amc as 'file' and the .asf as "
            "'skeleton', or upload a zip holding both"
        )
    skel_bytes = None
    if fmt == "amc":
        if skeleton is None:
            raise UnprocessableEntity(
                "an AMC motion needs its skeleton: add the .asf as a second file part named "
                "'skeleton', or upload a zip holding the .asf and its .amc files"
            )
        skel_fmt = _sniff(skeleton.data, "skeleton")
        if skel_fmt != "asf":
            raise UnprocessableEntity(
                f"the 'skeleton' part must be an ASF skeleton, it reads as {skel_fmt!r}"
            )
        skel_bytes = skeleton.data
    elif skeleton is not None:
        raise UnprocessableEntity(
            f"a {fmt!r} file carries its own skeleton: leave out the 'skeleton' part"
        )
    if fmt not in CLIP_FORMATS:
        raise UnsupportedFormat(f"the format {fmt!r} cannot be stored as a clip")
    return ClipUpload(
        data=file.data,
        format=fmt,
        name=name or _default_name(file.filename, fmt),
        label=label,
        skeleton=skel_bytes,
    )


def prepare_uploads(
    file: UploadedFile,
    skeleton: UploadedFile | None,
    *,
    label: str | None,
    name: str | None,
    zip_limits: ZipLimits,
) -> tuple[list[ClipUpload], bool]:
    """Turn the parts of ``POST /v1/clips`` into the clips to store.

    Returns
    -------
    uploads : list of ClipUpload
        One clip, or one per AMC of a zip.
    from_zip : bool
        Whether the file was a zip of ASF/AMC files (the answer is then ``{"items": [...]}``).
    """
    if is_zip(file.data):
        try:
            fmt = sniff_format(file.data)
        except FormatError:
            fmt = None
        if fmt != "joints":  # an NPZ joint array is a zip too; anything else is an AMC bundle
            if skeleton is not None:
                raise UnprocessableEntity(
                    "a zip upload carries its own .asf: leave out the 'skeleton' part"
                )
            if name is not None:
                raise UnprocessableEntity(
                    "'name' cannot be given for a zip upload: each clip is named after its .amc"
                )
            return prepare_zip_upload(file.data, label=label, limits=zip_limits), True
    return [prepare_upload(file, skeleton, label=label, name=name)], False


def prepare_zip_upload(data: bytes, *, label: str | None, limits: ZipLimits) -> list[ClipUpload]:
    """Read a zip of one ASF and its AMC files into one :class:`ClipUpload` per AMC.

    Raises
    ------
    UnprocessableEntity
        When the archive is not one ``.asf`` plus ``.amc`` files, or a member does not read as
        the format its extension says.
    PayloadTooLarge
        When the archive exceeds ``limits``.
    """
    members = read_amc_zip(data, limits)
    asf_fmt = _sniff(members[0].asf, f"zip member {members[0].asf_name!r}")
    if asf_fmt != "asf":
        raise UnprocessableEntity(
            f"the zip member {members[0].asf_name!r} is not an ASF skeleton (reads as {asf_fmt!r})"
        )
    uploads = []
    for member in members:
        fmt = _sniff(member.amc, f"zip member {member.name!r}")
        if fmt != "amc":
            raise UnprocessableEntity(
                f"the zip member {member.name!r} is not an AMC motion (reads as {fmt!r})"
            )
        uploads.append(
            ClipUpload(
                data=member.amc,
                format="amc",
                name=_default_name(member.name, "amc"),
                label=label,
                skeleton=member.asf,
            )
        )
    return uploads


def zip_limits(settings: Settings) -> ZipLimits:
    """Return the caps of a zip upload under ``settings``.

    Parameters
    ----------
    settings : Settings
        ``max_upload_bytes`` (one member), ``max_zip_inflated_bytes`` (all members),
        ``max_zip_ratio`` and ``max_clips_per_upload``.

    Returns
    -------
    ZipLimits
        What :func:`prepare_uploads` checks while it unpacks.
    """
    return ZipLimits(
        max_entries=max(ZipLimits.max_entries, settings.max_clips_per_upload + 64),
        max_total_bytes=settings.max_zip_inflated_bytes,
        max_member_bytes=settings.max_upload_bytes,
        max_clips=settings.max_clips_per_upload,
        max_ratio=settings.max_zip_ratio,
    )


@dataclass(frozen=True)
class _Planned:
    """One upload with its hashes."""

    upload: ClipUpload
    sha256: str
    skeleton_sha256: str | None


def store_upload(
    session: Session, blobs: BlobStore, settings: Settings, upload: ClipUpload
) -> tuple[ClipOut, bool]:
    """Store one clip and enqueue its ingest job, or find the clip that holds the same bytes.

    See :func:`store_uploads`, of which this is the one-clip case.

    Returns
    -------
    clip : ClipOut
        The new clip (``queued``), the failed clip queued again with a new skeleton, or the
        earlier one with ``duplicate`` true.
    created : bool
        False for a duplicate.
    """
    return store_uploads(session, blobs, settings, [upload])[0]


def store_uploads(
    session: Session, blobs: BlobStore, settings: Settings, uploads: Sequence[ClipUpload]
) -> list[tuple[ClipOut, bool]]:
    """Store the clips of one request, all of them or none, and queue their ingest fairly.

    Every blob is stored first (outside any transaction); then one write transaction takes
    the blob lock shared (:func:`service.core.blobgc.lock_blobs`), stores again any blob a
    collector removed meanwhile, and inserts every clip and its ingest job. A crash or an error
    before the commit leaves no clip and no job; the blobs this call wrote are removed again
    when it fails (and by ``kinemetric gc`` after a crash). The jobs share one batch id and
    take consecutive ranks of the fair order (:meth:`JobRepository.next_rank`).

    Sending again bytes a live clip holds (the dedup key is the motion's hash; for an AMC the
    skeleton decides what happens):

    - same skeleton (or a format without one): 200, that clip with ``duplicate`` true;
    - another skeleton, the clip ``failed``: the clip is queued again with the new skeleton
      (202, same id);
    - another skeleton, the clip ``queued`` or ``processing``: 409 naming the clip and the
      skeleton it will be ingested with (its outcome is not known yet: send again once it is
      ``failed`` to retry it with this skeleton);
    - another skeleton, the clip ``ready``: 200 duplicate (a ready clip stays as it is; delete
      it first to ingest the motion with another skeleton).

    Parameters
    ----------
    session : Session
        A fresh session; the use case opens and commits its own transactions.
    blobs : BlobStore
        Where the bytes (and the skeletons) go.
    settings : Settings
        The job attempt budget and ``max_clips_per_upload``.
    uploads : sequence of ClipUpload
        From :func:`prepare_upload` or :func:`prepare_zip_upload`.

    Returns
    -------
    list of (ClipOut, bool)
        Per upload, in order: the clip and whether this call created or requeued it.

    Raises
    ------
    PayloadTooLarge
        For more than ``max_clips_per_upload`` uploads.
    Conflict
        When an AMC is sent with another skeleton than the pending clip that holds it; nothing
        of the request is stored.
    """
    if len(uploads) > settings.max_clips_per_upload:
        raise PayloadTooLarge(
            f"the request holds {len(uploads)} clips; one request may create at most "
            f"{settings.max_clips_per_upload} (KINEMETRIC_MAX_CLIPS_PER_UPLOAD)"
        )
    planned = [
        _Planned(
            upload=u,
            sha256=hashlib.sha256(u.data).hexdigest(),
            skeleton_sha256=(
                hashlib.sha256(u.skeleton).hexdigest() if u.skeleton is not None else None
            ),
        )
        for u in uploads
    ]
    contents: dict[str, bytes] = {}
    for p in planned:
        contents.setdefault(p.sha256, p.upload.data)
        if p.skeleton_sha256 is not None:
            contents.setdefault(p.skeleton_sha256, p.upload.skeleton)  # type: ignore[arg-type]
    written = []
    try:
        for sha256, data in contents.items():
            if not blobs.exists(sha256):
                blobs.put_bytes(data)
                written.append(sha256)
        for attempt in range(_INSERT_ATTEMPTS):
            try:
                stored, replaced = _insert_clips(session, blobs, settings, planned, contents)
                break
            except IntegrityError:
                # A concurrent upload of the same bytes won the unique index: the next attempt
                # finds its clip and answers it as the duplicate.
                if attempt + 1 == _INSERT_ATTEMPTS:
                    raise
    except Exception:  # a kill gets no cleanup: `kinemetric gc` collects what it left
        _collect_quietly(session, blobs, written)  # nothing of the request stays behind
        raise
    if replaced:
        _collect_quietly(session, blobs, replaced)
    n_new = sum(1 for _, created in stored if created)
    log.info(
        "%d clip(s) stored or requeued, %d duplicate(s), ingest queued",
        n_new,
        len(stored) - n_new,
    )
    return stored


_INSERT_ATTEMPTS = 3


def _insert_clips(
    session: Session,
    blobs: BlobStore,
    settings: Settings,
    planned: Sequence[_Planned],
    contents: Mapping[str, bytes],
) -> tuple[list[tuple[ClipOut, bool]], list[str]]:
    """Insert the clips and jobs of one request in one transaction (see :func:`store_uploads`).

    Returns
    -------
    stored : list of (ClipOut, bool)
        Per upload, the clip and whether it was created or requeued.
    replaced : list of str
        Skeleton blobs that requeued clips no longer name (to collect after the commit).
    """
    now = utcnow()
    batch_id = new_public_id("b")
    results: list[tuple[Clip, bool]] = []
    replaced: list[str] = []
    with begin_write(session):
        lock_blobs(session, exclusive=False)
        repo = ClipRepository(session)
        rank = JobRepository(session).next_rank(now=now)
        needed: dict[str, bytes] = {}
        in_request: dict[str, Clip] = {}
        for p in planned:
            existing = in_request.get(p.sha256) or repo.get_by_sha256(p.sha256)
            if existing is None:
                clip = repo.add(
                    name=p.upload.name,
                    format=p.upload.format,
                    sha256=p.sha256,
                    size_bytes=len(p.upload.data),
                    now=now,
                    label=p.upload.label,
                    skeleton_sha256=p.skeleton_sha256,
                )
            elif _is_retry(existing, p):
                clip = existing
                if clip.skeleton_sha256 is not None:
                    replaced.append(clip.skeleton_sha256)
                clip.skeleton_sha256 = p.skeleton_sha256
                clip.status, clip.error, clip.updated_at = ClipStatus.QUEUED, None, now
            else:
                results.append((existing, False))
                continue
            enqueue_ingest(
                session,
                clip,
                now=now,
                max_attempts=settings.job_max_attempts,
                batch_id=batch_id,
                batch_rank=rank,
            )
            rank += 1
            in_request[p.sha256] = clip
            needed[p.sha256] = contents[p.sha256]
            if p.skeleton_sha256 is not None:
                needed[p.skeleton_sha256] = contents[p.skeleton_sha256]
            results.append((clip, True))
        session.flush()
        ensure_blobs(blobs, needed)
        stored = [(ClipOut.from_row(c, duplicate=not created), created) for c, created in results]
    return stored, [sha for sha in replaced if sha not in needed]


def _is_retry(clip: Clip, p: _Planned) -> bool:
    """Whether ``p`` queues ``clip`` again with another skeleton (see :func:`store_uploads`).

    Raises
    ------
    Conflict
        When the skeleton differs and the clip is still ``queued`` or ``processing``.
    """
    if p.skeleton_sha256 is None or p.skeleton_sha256 == clip.skeleton_sha256:
        return False
    if clip.status == ClipStatus.FAILED:
        return True
    if clip.status in (ClipStatus.QUEUED, ClipStatus.PROCESSING):
        raise Conflict(
            f"clip {clip.public_id} ({clip.name!r}) holds the AMC {p.upload.name!r} with "
            f"another skeleton (ASF sha256 {clip.skeleton_sha256}) and is still {clip.status}: "
            "it will be ingested with that skeleton. Send the AMC again once the clip is "
            "failed to retry it with this skeleton, or DELETE the clip first"
        )
    return False  # ready: the motion is searchable already; it keeps its skeleton


def _collect_quietly(session: Session, blobs: BlobStore, shas: Sequence[str]) -> None:
    """Collect ``shas`` if unreferenced; a failure is logged (``kinemetric gc`` retries it)."""
    if not shas:
        return
    try:
        collect_blobs(session, blobs, only=shas)
    except (OSError, SQLAlchemyError):
        log.exception("could not collect %d unreferenced blob(s); `kinemetric gc` will", len(shas))


def _get_live(session: Session, clip_id: str) -> Clip:
    clip = ClipRepository(session).get_by_public_id(clip_id)
    if clip is None:
        raise NotFound(f"no clip {shown(clip_id)}")
    return clip


def get_clip(
    session: Session,
    clip_id: str,
    suggestions: Callable[[], SuggestionSet | None] | None = None,
) -> ClipOut:
    """Return one live clip, with the descriptors it has vectors of (and its suggestion).

    ``suggestions`` is called only for a ready unlabeled clip, after the read: a bad id never
    builds the search index.

    Raises
    ------
    NotFound
        When no live clip has that id.
    """
    with session.begin():
        clip = _get_live(session, clip_id)
        descriptors = ClipRepository(session).descriptors_of(clip.id)
        out = ClipOut.from_row(clip, descriptors=descriptors)
        wants_hint = clip.label is None and clip.status == ClipStatus.READY
    if not wants_hint or suggestions is None:
        return out
    found = suggestions()
    hint = None if found is None else found.get(out.id)
    if hint is None:
        return out
    return out.model_copy(
        update={
            "suggested_label": hint.label,
            "suggestion_confidence": hint.confidence,
            "suggestion_model_version": hint.model_version,
        }
    )


def encode_cursor(after_id: int) -> str:
    """Encode the position after which the next page starts as an opaque string."""
    raw = f"{_CURSOR_PREFIX}{after_id}".encode("ascii")
    return base64.urlsafe_b64encode(raw).decode("ascii").rstrip("=")


def decode_cursor(cursor: str) -> int:
    """Decode a cursor made by :func:`encode_cursor`.

    Raises
    ------
    UnprocessableEntity
        When the cursor was not made by this server.
    """
    try:
        raw = base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)).decode("ascii")
    except (binascii.Error, UnicodeDecodeError, ValueError):
        raw = ""
    digits = raw[len(_CURSOR_PREFIX) :]
    # A cursor past the 32-bit id column was a 500 (OverflowError on SQLite, DataError on
    # Postgres); no page can start there, so it is as invalid as any other forged cursor.
    valid = (
        raw.startswith(_CURSOR_PREFIX)
        and digits.isascii()
        and digits.isdigit()
        and len(digits) <= 10
    )
    if not valid or int(digits) > _MAX_ID:
        raise UnprocessableEntity("cursor is not valid: pass the next_cursor of a previous page")
    return int(digits)


def list_clips(
    session: Session,
    *,
    limit: int,
    cursor: str | None = None,
    label: str | None = None,
    status: str | None = None,
    sha256: str | None = None,
    where: SearchFilter | None = None,
    hints: Callable[[], SuggestionSet | None] | None = None,
    suggested_label: str | None = None,
    min_confidence: float | None = None,
) -> tuple[list[ClipOut], str | None]:
    """Return one page of live clips in upload order.

    Parameters
    ----------
    session : Session
        The request's session.
    limit : int
        Page size (1..1000).
    cursor : str, optional
        ``next_cursor`` of the previous page.
    label, status : str, optional
        Filters.
    sha256 : str, optional
        Only the clip holding these bytes (what ``kinemetric import`` uses to resume).
    where : SearchFilter, optional
        Metadata conditions (as search's ``filter``), applied in the SQL query.
    hints : callable, optional
        Returns the suggestions to show on the clips (and to filter by); called once the
        cursor and hash are known to be valid.
    suggested_label, min_confidence : optional
        Only clips with this suggestion / a suggestion at least this confident (both: both).

    Returns
    -------
    items : list of ClipOut
        The page.
    next_cursor : str or None
        Cursor of the next page, None on the last.
    """
    after_id = decode_cursor(cursor) if cursor else None
    digest = None if sha256 is None else sha256.strip().lower()
    if digest is not None and not _SHA256.fullmatch(digest):
        raise UnprocessableEntity("sha256 must be 64 hexadecimal digits")
    core = None if where is None else where.to_core()
    if core is not None and core.labels is not None:
        with session.begin():
            check_known_labels(core.labels, ClipRepository(session).live_labels(), "labels")
    suggestions = None if hints is None else hints()  # once the request is known to be valid
    with session.begin():
        repo = ClipRepository(session)
        if digest is not None:
            clip = repo.get_by_sha256(digest)
            keep = (
                clip is not None
                and (label is None or clip.label == label)
                and (status is None or clip.status == status)
                and (after_id is None or clip.id > after_id)
                and (core is None or _meets(clip, core))
            )
            hint = None if clip is None or suggestions is None else suggestions.get(clip.public_id)
            if clip is None or not keep or not _matches(hint, suggested_label, min_confidence):
                return [], None
            return [ClipOut.from_row(clip, suggestion=hint)], None
        if suggested_label is None and min_confidence is None:
            rows, next_after = repo.page(
                limit=limit, after_id=after_id, label=label, status=status, where=core
            )
            found = [None if suggestions is None else suggestions.get(r.public_id) for r in rows]
        else:
            rows, found, next_after = _page_by_suggestion(
                repo,
                suggestions,
                limit,
                after_id,
                label,
                status,
                core,
                suggested_label,
                min_confidence,
            )
        items = [ClipOut.from_row(row, suggestion=h) for row, h in zip(rows, found, strict=True)]
    return items, (encode_cursor(next_after) if next_after is not None else None)


def _matches(
    hint: Suggestion | None, suggested_label: str | None, min_confidence: float | None
) -> bool:
    if suggested_label is None and min_confidence is None:
        return True
    if hint is None:
        return False
    return (suggested_label is None or hint.label == suggested_label) and (
        min_confidence is None or hint.confidence >= min_confidence
    )


_SCAN_ROWS = 1000  # rows read per query while filtering a page by suggestion


def _page_by_suggestion(
    repo: ClipRepository,
    suggestions: SuggestionSet | None,
    limit: int,
    after_id: int | None,
    label: str | None,
    status: str | None,
    where: ClipFilter | None,
    suggested_label: str | None,
    min_confidence: float | None,
) -> tuple[list[Any], list[Suggestion | None], int | None]:
    """One page of the clips whose suggestion passes the filters, in upload order.

    Suggestions live in memory (by public id), so the live clips are read in id order, a
    thousand at a time, and filtered until the page is full: at most one pass over the library.
    """
    rows: list[Any] = []
    hints: list[Suggestion | None] = []
    if suggestions is None or not suggestions.by_id:
        return rows, hints, None
    cursor = after_id
    while True:
        batch, more = repo.page(
            limit=_SCAN_ROWS, after_id=cursor, label=label, status=status, where=where
        )
        for row in batch:
            hint = suggestions.get(row.public_id)
            if row.label is None and _matches(hint, suggested_label, min_confidence):
                if len(rows) == limit:  # one more match exists: the page ends before it
                    return rows, hints, rows[-1].id
                rows.append(row)
                hints.append(hint)
        if more is None:
            return rows, hints, None
        cursor = more


def _meets(clip: Clip, where: ClipFilter) -> bool:
    """Whether one clip meets a filter (what the SQL conditions would say of its row)."""
    meta = ClipMetadata.build(
        labels=[clip.label],
        names=[clip.name],
        formats=[clip.format],
        source_joints=[(clip.skeleton or {}).get("source_joints")],
        duration_s=[clip.duration_s],
        fps=[clip.fps],
        created_at=[clip.created_at],
    )
    return bool(filter_mask(meta, where)[0])


def patch_clip(
    session: Session, clip_id: str, patch: ClipPatch, *, labeled_by: str | None = None
) -> ClipOut:
    """Change a clip's label and/or name; search sees the change at once.

    A label change is recorded as ``human``, by ``labeled_by``, now.

    Raises
    ------
    NotFound
        When no live clip has that id.
    """
    fields = patch.model_fields_set
    with begin_write(session):
        clip = _get_live(session, clip_id)
        now = utcnow()
        change = ClipRepository(session).update(
            clip,
            now=now,
            label=patch.label if "label" in fields else UNSET,
            name=patch.name if "name" in fields and patch.name is not None else UNSET,
            label_source=LabelSource.HUMAN,
            labeled_by=labeled_by,
        )
        if change.affects_search and clip.status == ClipStatus.READY:
            CatalogRepository(session).bump(now=now)
        session.flush()
        return ClipOut.from_row(clip)


def delete_clip(session: Session, clip_id: str, blobs: BlobStore | None = None) -> None:
    """Delete a clip: it leaves listings and search results at once.

    Parameters
    ----------
    session : Session
        A fresh session.
    clip_id : str
        The clip's public id.
    blobs : BlobStore, optional
        When given, the clip's file and skeleton blobs are removed after the delete commits,
        unless another clip (or a running ingest job of this one) still needs them.

    Raises
    ------
    NotFound
        When no live clip has that id.
    """
    with begin_write(session):
        clip = _get_live(session, clip_id)
        now = utcnow()
        was_ready = clip.status == ClipStatus.READY
        shas = [sha for sha in (clip.sha256, clip.skeleton_sha256) if sha is not None]
        shas += ClipRepository(session).window_blobs_of(clip.id)  # its window vectors
        ClipRepository(session).soft_delete(clip, now=now)
        FeedbackRepository(session).delete_for_clip(clip.id)  # its pairs go with it
        if was_ready:
            CatalogRepository(session).bump(now=now)
    log.info("clip %s deleted", clip_id)
    if blobs is not None:
        _collect_quietly(session, blobs, shas)


def _download_name(name: str, fmt: str, data: bytes, *, ascii_only: bool = True) -> str:
    # ASCII: letters, digits and ._- only. UTF-8: any letter, but never a path separator, a
    # quote, a control character or a leading dot.
    unsafe = r"[^A-Za-z0-9._-]+" if ascii_only else r"[\\/\"\x00-\x1f\x7f-\x9f;]+"
    safe = re.sub(unsafe, "_", name).strip("._ ") or "clip"
    ext = _EXTENSIONS.get(fmt, "")
    if fmt == "joints" and not is_zip(data):
        ext = ".json"
    return safe if safe.lower().endswith(ext) else safe + ext


def clip_file(session: Session, blobs: BlobStore, clip_id: str) -> StoredFile:
    """Return the original bytes of a clip.

    Raises
    ------
    NotFound
        When no live clip has that id, or its file is missing from the blob store.
    """
    with session.begin():
        clip = _get_live(session, clip_id)
        sha256, name, fmt = clip.sha256, clip.name, clip.format
    try:
        data = blobs.read_bytes(sha256)
    except BlobNotFound as exc:
        log.error("clip %s: blob %s is missing from the store", clip_id, sha256)
        raise NotFound(f"the file of clip {shown(clip_id)} is missing from the store") from exc
    return StoredFile(
        data=data,
        filename=_download_name(name, fmt, data),
        filename_utf8=_download_name(name, fmt, data, ascii_only=False),
    )
