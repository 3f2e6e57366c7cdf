"""Repositories: the queries of the service, over a caller's :class:`~sqlalchemy.orm.Session`.

A repository builds ``select``/``update`` statements, flushes when it needs a generated key, and
never commits: the use case that calls it owns ``with session.begin():``. Times are passed in
(``now``) so that callers with an injected clock stay deterministic.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Final, cast

import numpy as np
from sqlalchemy import Table, and_, case, delete, func, insert, or_, select, update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import CursorResult
from sqlalchemy.orm import Session

from service.core.db.base import is_public_id
from service.core.db.enums import ClipStatus, JobStatus, ModelStatus
from service.core.db.models import (
    CatalogState,
    Clip,
    ClipFeatures,
    ClipVector,
    ClipWindow,
    ClipWindowSet,
    Job,
    Model,
)
from service.core.filters import ClipFilter

__all__ = [
    "DELETED_DURING_INGEST",
    "FETCH_CHUNK",
    "UNSET",
    "CatalogRepository",
    "ClipRepository",
    "ClipUpdate",
    "ModelRepository",
    "ReadyClip",
    "StoredWindowSet",
    "TrainingCounts",
    "VGPD_KEY",
    "filter_conditions",
]

#: Key of the VGPD descriptor: every ingested clip stores this vector (extraction computes VGPD
#: whatever the descriptor), and every vector of revision 0001 was one.
VGPD_KEY: Final = "vgpd@1"


FETCH_CHUNK: Final = 500
"""Ids per ``IN (...)`` statement when reading vectors or sketches of many clips."""


def filter_conditions(where: ClipFilter) -> list[Any]:
    """Return the SQL conditions (to AND) of a metadata filter on :class:`Clip`.

    The same meaning as :func:`service.core.filters.filter_mask` on the index, with one
    difference: on SQLite ``name_contains`` ignores the case of ASCII letters only (SQLite's
    ``lower``), where Postgres (``ILIKE``) and search fold every letter.
    """
    out: list[Any] = []
    if where.labels is not None:
        out.append(Clip.label.in_(where.labels))
    if where.unlabeled is not None:
        out.append(Clip.label.is_(None) if where.unlabeled else Clip.label.is_not(None))
    if where.formats is not None:
        out.append(Clip.format.in_(where.formats))
    if where.source_joints is not None:
        out.append(Clip.skeleton["source_joints"].as_integer().in_(where.source_joints))
    for column, low, high in (
        (Clip.duration_s, where.min_duration_s, where.max_duration_s),
        (Clip.fps, where.min_fps, where.max_fps),
    ):
        if low is not None:
            out.append(column >= low)
        if high is not None:
            out.append(column <= high)
    if where.created_after is not None:
        out.append(Clip.created_at > where.created_after)
    if where.created_before is not None:
        out.append(Clip.created_at < where.created_before)
    if where.name_contains is not None:
        out.append(Clip.name.icontains(where.name_contains, autoescape=True))
    return out


class _Unset:
    def __repr__(self) -> str:
        return "UNSET"


#: Marker of an argument left out, where ``None`` is a meaningful value (``label=None`` clears).
UNSET: Final = _Unset()

#: The error of a clip deleted before its ingestion finished (its final status is ``failed``).
DELETED_DURING_INGEST: Final = "deleted before its ingestion finished"


@dataclass(frozen=True)
class ClipUpdate:
    """What :meth:`ClipRepository.update` changed.

    Attributes
    ----------
    label_changed, name_changed : bool
        Whether the label (which feeds search filters and training) or the name changed.
    """

    label_changed: bool
    name_changed: bool

    @property
    def affects_search(self) -> bool:
        """Whether search results change (labels and names are shown in them)."""
        return self.label_changed or self.name_changed


@dataclass(frozen=True, eq=False)
class ReadyClip:
    """A ready clip and its stored features, as read for the index or a training snapshot.

    Attributes
    ----------
    id : int
        Internal primary key.
    public_id, name : str
        The clip's public id and name.
    label : str or None
        Its label, None when unlabeled.
    vector : ndarray of shape (n_features,)
        Raw vector of the descriptor asked for, float64.
    sketch : ndarray of shape (n_levels, 1683)
        Frame sketch of the raw GPD, float32.
    n_frames_used : int
        Frames after resampling (weight in merged percentiles).
    duration_s : float or None
        The clip's duration in seconds (None when unknown); the training snapshot leaves out the
        unlabeled clips much longer than every labeled one (long takes).
    """

    id: int
    public_id: str
    name: str
    label: str | None
    vector: np.ndarray
    sketch: np.ndarray
    n_frames_used: int
    duration_s: float | None = None


@dataclass(frozen=True, eq=False)
class StoredWindowSet:
    """The stored windows of one clip under one descriptor (times here, vectors in a blob).

    Attributes
    ----------
    clip_id : int
        Internal id of the clip.
    windows : str
        Key of the window layout that made them.
    sha256 : str or None
        Blob of the raw vectors (``.npy``, float32, (n_windows, n_features)); None without any.
    n_features : int
        Length of each vector.
    start_s, end_s, scale_s : ndarray of shape (n_windows,)
        float64 seconds from the clip's first frame, in the order of the blob's rows.
    """

    clip_id: int
    windows: str
    sha256: str | None
    n_features: int
    start_s: np.ndarray
    end_s: np.ndarray
    scale_s: np.ndarray

    @property
    def n_windows(self) -> int:
        """Number of windows."""
        return int(self.start_s.shape[0])


@dataclass(frozen=True)
class TrainingCounts:
    """Ready, live clips available to a training job.

    Attributes
    ----------
    n_labeled, n_unlabeled, n_classes : int
        Labeled clips, unlabeled clips and distinct labels.
    """

    n_labeled: int
    n_unlabeled: int
    n_classes: int


class ClipRepository:
    """Queries on clips and their features.

    Parameters
    ----------
    session : Session
        The caller's session (the caller commits).
    """

    def __init__(self, session: Session) -> None:
        self.session = session

    def get(self, clip_id: int, *, include_deleted: bool = False) -> Clip | None:
        """Return the clip of primary key ``clip_id``, or None."""
        clip = self.session.get(Clip, clip_id)
        if clip is None or (clip.is_deleted and not include_deleted):
            return None
        return clip

    def get_by_public_id(self, public_id: str, *, include_deleted: bool = False) -> Clip | None:
        """Return the clip whose public id is ``public_id`` (``"c_…"``), or None.

        A value that is not of the public-id form names no clip and is not sent to the database.
        """
        if not is_public_id(public_id, "c"):
            return None
        stmt = select(Clip).where(Clip.public_id == public_id)
        if not include_deleted:
            stmt = stmt.where(Clip.deleted_at.is_(None))
        return self.session.scalars(stmt).one_or_none()

    def get_many_by_public_id(self, public_ids: Sequence[str]) -> dict[str, Clip]:
        """Return the live clips among ``public_ids``, keyed by public id."""
        public_ids = [pid for pid in public_ids if is_public_id(pid, "c")]
        if not public_ids:
            return {}
        stmt = select(Clip).where(Clip.public_id.in_(public_ids), Clip.deleted_at.is_(None))
        return {clip.public_id: clip for clip in self.session.scalars(stmt)}

    def get_by_sha256(self, sha256: str) -> Clip | None:
        """Return the live clip holding the bytes of hash ``sha256``, or None."""
        stmt = select(Clip).where(Clip.sha256 == sha256, Clip.deleted_at.is_(None))
        return self.session.scalars(stmt).one_or_none()

    def add(
        self,
        *,
        name: str,
        format: str,
        sha256: str,
        size_bytes: int,
        now: datetime,
        label: str | None = None,
        skeleton_sha256: str | None = None,
    ) -> Clip:
        """Insert a new ``queued`` clip and flush it, so its ids are set.

        Raises
        ------
        sqlalchemy.exc.IntegrityError
            When a live clip already holds ``sha256`` (a concurrent upload of the same bytes);
            the caller rolls back and returns the existing clip as a duplicate.
        """
        clip = Clip(
            name=name,
            label=label,
            format=format,
            sha256=sha256,
            size_bytes=size_bytes,
            skeleton_sha256=skeleton_sha256,
            status=ClipStatus.QUEUED,
            created_at=now,
            updated_at=now,
        )
        self.session.add(clip)
        self.session.flush()
        return clip

    def page(
        self,
        *,
        limit: int = 100,
        after_id: int | None = None,
        label: str | None = None,
        status: str | None = None,
        where: ClipFilter | None = None,
    ) -> tuple[list[Clip], int | None]:
        """Return one page of live clips in creation order.

        Parameters
        ----------
        limit : int
            Page size.
        after_id : int, optional
            Internal id of the last clip of the previous page (decoded from the cursor).
        label, status : str, optional
            Filters.
        where : ClipFilter, optional
            Metadata conditions, applied in the query (:func:`filter_conditions`), so pages
            stay full and the cursor keeps its meaning.

        Returns
        -------
        clips : list of Clip
            At most ``limit`` clips.
        next_after_id : int or None
            The ``after_id`` of the next page, None on the last page.

        Raises
        ------
        ValueError
            When ``limit`` is below 1.
        """
        if limit < 1:
            raise ValueError(f"limit={limit} must be at least 1")
        stmt = select(Clip).where(Clip.deleted_at.is_(None))
        if after_id is not None:
            stmt = stmt.where(Clip.id > after_id)
        if label is not None:
            stmt = stmt.where(Clip.label == label)
        if status is not None:
            stmt = stmt.where(Clip.status == status)
        if where is not None:
            stmt = stmt.where(*filter_conditions(where))
        rows = list(self.session.scalars(stmt.order_by(Clip.id).limit(limit + 1)))
        if len(rows) > limit:
            return rows[:limit], rows[limit - 1].id
        return rows, None

    def live_labels(self) -> list[str]:
        """Return the distinct labels of the live clips (any status), sorted."""
        stmt = (
            select(Clip.label)
            .where(Clip.deleted_at.is_(None), Clip.label.is_not(None))
            .group_by(Clip.label)
            .order_by(Clip.label)
        )
        return [str(label) for label in self.session.scalars(stmt)]

    def mark_processing(self, clip: Clip, *, now: datetime) -> None:
        """Set ``clip`` to ``processing`` (clearing an earlier error)."""
        clip.status, clip.error, clip.updated_at = ClipStatus.PROCESSING, None, now

    def mark_ready(
        self,
        clip: Clip,
        *,
        frames: int,
        fps: float,
        duration_s: float,
        skeleton: Mapping[str, Any],
        now: datetime,
    ) -> None:
        """Set ``clip`` to ``ready`` with what its file told; a labeled one joins training."""
        clip.status, clip.error = ClipStatus.READY, None
        clip.frames, clip.fps, clip.duration_s = int(frames), float(fps), float(duration_s)
        clip.skeleton = dict(skeleton)
        clip.updated_at = now
        if clip.label is not None:
            clip.label_changed_at = now

    def mark_failed(self, clip: Clip, error: str, *, now: datetime) -> None:
        """Set ``clip`` to ``failed`` with a message a person can act on."""
        clip.status, clip.error, clip.updated_at = ClipStatus.FAILED, error, now

    def update(
        self,
        clip: Clip,
        *,
        now: datetime,
        label: str | None | _Unset = UNSET,
        name: str | _Unset = UNSET,
        label_source: str | None = None,
        labeled_by: str | None = None,
    ) -> ClipUpdate:
        """Change the label and/or the name of ``clip``; an argument left out is kept.

        A label change also records ``label_source``, ``labeled_by`` and ``labeled_at = now``
        (who made it and how; None when the caller does not say).
        """
        label_changed = not isinstance(label, _Unset) and label != clip.label
        name_changed = not isinstance(name, _Unset) and name != clip.name
        if label_changed:
            clip.label = label  # type: ignore[assignment]
            clip.label_changed_at = now
            clip.label_source, clip.labeled_by, clip.labeled_at = label_source, labeled_by, now
        if name_changed:
            clip.name = name  # type: ignore[assignment]
        if label_changed or name_changed:
            clip.updated_at = now
        return ClipUpdate(label_changed=label_changed, name_changed=name_changed)

    def soft_delete(self, clip: Clip, *, now: datetime) -> None:
        """Mark ``clip`` deleted; it leaves listings and search, its blob stays (shared).

        A clip still ``queued`` or ``processing`` is settled at once (see
        :meth:`settle_deleted`), so a deleted row never keeps a status that promises work. A
        labeled ready clip leaves the training set (``label_changed_at``).
        """
        clip.deleted_at, clip.updated_at = now, now
        if clip.label is not None and clip.status == ClipStatus.READY:
            clip.label_changed_at = now
        self.settle_deleted(clip, now=now)

    def settle_deleted(self, clip: Clip, *, now: datetime) -> bool:
        """Give a deleted clip that was waiting for or in its ingestion a final status.

        A clip deleted while ``queued`` or ``processing`` becomes ``failed`` with
        :data:`DELETED_DURING_INGEST`; ``ready`` and ``failed`` stay. The ingest job calls
        this too when it finds its clip deleted, since a worker that was already processing
        it may have written ``processing`` after the delete.

        Returns
        -------
        bool
            Whether the status changed.
        """
        if not clip.is_deleted or clip.status not in (ClipStatus.QUEUED, ClipStatus.PROCESSING):
            return False
        clip.status, clip.error, clip.updated_at = ClipStatus.FAILED, DELETED_DURING_INGEST, now
        return True

    def referenced_blobs(self, candidates: Collection[str] | None = None) -> set[str]:
        """Return the blob hashes that a clip still needs (its file or its skeleton).

        A clip needs its blobs while it is live, and also after it was deleted while an ingest
        job of it is ``running`` (the worker may be reading them). A ``queued`` job of a
        deleted clip does not need them: the ingest handler drops a deleted clip's job before
        it reads anything.

        Parameters
        ----------
        candidates : collection of str, optional
            Only look at these hashes (the blobs of a deleted clip); every reference when left
            out.

        Returns
        -------
        set of str
            The referenced hashes (among ``candidates`` when given).
        """
        reading = select(Job.clip_id).where(
            Job.status == JobStatus.RUNNING, Job.clip_id.is_not(None)
        )
        needed = or_(Clip.deleted_at.is_(None), Clip.id.in_(reading))
        # the window vectors of a clip (issue 16): needed while the clip is; a reindex
        # replacing them runs under a job without clip_id, and stores the new blob first
        windows = (
            select(ClipWindowSet.sha256)
            .join(Clip, Clip.id == ClipWindowSet.clip_id)
            .where(needed, ClipWindowSet.sha256.is_not(None))
        )
        if candidates is None:
            files = select(Clip.sha256).where(needed)
            skeletons = select(Clip.skeleton_sha256).where(
                needed, Clip.skeleton_sha256.is_not(None)
            )
            found_all = set(self.session.scalars(files))
            found_all.update(str(s) for s in self.session.scalars(skeletons))
            found_all.update(str(s) for s in self.session.scalars(windows))
            return found_all
        found: set[str] = set()
        wanted = sorted(set(candidates))
        for start in range(0, len(wanted), 500):  # bounded IN lists
            part = wanted[start : start + 500]
            found.update(
                self.session.scalars(select(Clip.sha256).where(needed, Clip.sha256.in_(part)))
            )
            found.update(
                self.session.scalars(
                    select(Clip.skeleton_sha256).where(needed, Clip.skeleton_sha256.in_(part))
                )
            )
            found.update(
                str(s) for s in self.session.scalars(windows.where(ClipWindowSet.sha256.in_(part)))
            )
        return found

    def internal_ids(self, public_ids: Sequence[str]) -> dict[str, int]:
        """Return ``{public id: internal id}`` of the given clips (deleted ones too)."""
        out: dict[str, int] = {}
        wanted = [p for p in public_ids if is_public_id(p, "c")]
        for start in range(0, len(wanted), FETCH_CHUNK):
            chunk = wanted[start : start + FETCH_CHUNK]
            stmt = select(Clip.public_id, Clip.id).where(Clip.public_id.in_(chunk))
            out.update({str(p): int(i) for p, i in self.session.execute(stmt)})
        return out

    def window_blobs_of(self, clip_id: int) -> list[str]:
        """Return the blobs of a clip's window vectors, every descriptor (for its deletion)."""
        stmt = select(ClipWindowSet.sha256).where(
            ClipWindowSet.clip_id == clip_id, ClipWindowSet.sha256.is_not(None)
        )
        return sorted({str(s) for s in self.session.scalars(stmt)})

    def replace_windows(
        self,
        clip_id: int,
        descriptor: str,
        *,
        windows: str,
        sha256: str | None,
        n_features: int,
        size_bytes: int,
        start_s: np.ndarray,
        end_s: np.ndarray,
        scale_s: np.ndarray,
        now: datetime,
    ) -> str | None:
        """Store a clip's windows of ``descriptor``, replacing any it had.

        Parameters
        ----------
        clip_id : int
            Internal id of the clip.
        descriptor : str
            The descriptor's key.
        windows : str
            Key of the window layout.
        sha256 : str or None
            Blob of the vectors, already stored; None when there is no window.
        n_features, size_bytes : int
            Length of each vector, size of the blob.
        start_s, end_s, scale_s : ndarray of shape (n_windows,)
            The windows' times in seconds.
        now : datetime
            Time of the write.

        Returns
        -------
        str or None
            The blob the clip named before under this descriptor when it differs (the caller
            may collect it), else None.

        Raises
        ------
        ValueError
            When the times disagree in length, are not finite, or a window does not end after
            it starts.
        """
        starts = np.asarray(start_s, dtype=np.float64).reshape(-1)
        ends = np.asarray(end_s, dtype=np.float64).reshape(-1)
        scales = np.asarray(scale_s, dtype=np.float64).reshape(-1)
        if not starts.shape == ends.shape == scales.shape:
            raise ValueError(
                f"window times of clip {clip_id} disagree in length: {starts.shape[0]} starts, "
                f"{ends.shape[0]} ends, {scales.shape[0]} scales"
            )
        times = np.concatenate([starts, ends, scales])
        if not np.all(np.isfinite(times)) or bool(np.any(ends <= starts)):
            raise ValueError(f"the window times of clip {clip_id} are not finite or reversed")
        if (sha256 is None) != (starts.size == 0):
            raise ValueError(f"clip {clip_id}: a blob is named exactly when there are windows")
        old = self.session.get(ClipWindowSet, (clip_id, descriptor))
        previous = None if old is None or old.sha256 == sha256 else old.sha256
        self.session.execute(
            delete(ClipWindow).where(
                ClipWindow.clip_id == clip_id, ClipWindow.descriptor == descriptor
            )
        )
        values = {
            "clip_id": clip_id,
            "descriptor": descriptor,
            "windows": windows,
            "sha256": sha256,
            "n_windows": int(starts.size),
            "n_features": int(n_features),
            "size_bytes": int(size_bytes),
            "created_at": now,
        }
        self._upsert(ClipWindowSet, values, [ClipWindowSet.clip_id, ClipWindowSet.descriptor])
        self._forget(ClipWindowSet, (clip_id, descriptor))
        if starts.size:
            self.session.execute(  # Core executemany: the ORM's bulk insert took 3x longer
                insert(cast(Table, ClipWindow.__table__)),
                [
                    {
                        "clip_id": clip_id,
                        "descriptor": descriptor,
                        "position": i,
                        "start_s": float(a),
                        "end_s": float(b),
                        "scale_s": float(c),
                    }
                    for i, (a, b, c) in enumerate(
                        zip(starts.tolist(), ends.tolist(), scales.tolist(), strict=True)
                    )
                ],
            )
        return previous

    def window_blobs(self, descriptor: str) -> list[tuple[int, str]]:
        """Return ``(clip id, blob)`` of the windows of ``descriptor`` of live ready clips."""
        stmt = (
            select(ClipWindowSet.clip_id, ClipWindowSet.sha256)
            .join(Clip, Clip.id == ClipWindowSet.clip_id)
            .where(
                self._ready(),
                ClipWindowSet.descriptor == descriptor,
                ClipWindowSet.sha256.is_not(None),
            )
            .order_by(ClipWindowSet.clip_id)
        )
        return [(int(cid), str(sha)) for cid, sha in self.session.execute(stmt)]

    def drop_windows(self, clip_id: int, descriptor: str) -> None:
        """Delete a clip's windows of ``descriptor`` (its rows; the blob is the caller's)."""
        for model in (ClipWindow, ClipWindowSet):
            self.session.execute(
                delete(model).where(model.clip_id == clip_id, model.descriptor == descriptor)
            )
        self._forget(ClipWindowSet, (clip_id, descriptor))

    def window_sets(self, descriptor: str, clip_ids: Sequence[int]) -> dict[int, StoredWindowSet]:
        """Return the stored windows of ``descriptor`` of the given clips, by internal id.

        A clip without windows of that descriptor is absent. Read ``FETCH_CHUNK`` ids per
        statement.
        """
        out: dict[int, StoredWindowSet] = {}
        for start in range(0, len(clip_ids), FETCH_CHUNK):
            chunk = [int(i) for i in clip_ids[start : start + FETCH_CHUNK]]
            sets = self.session.execute(
                select(
                    ClipWindowSet.clip_id,
                    ClipWindowSet.windows,
                    ClipWindowSet.sha256,
                    ClipWindowSet.n_features,
                    ClipWindowSet.n_windows,
                ).where(ClipWindowSet.descriptor == descriptor, ClipWindowSet.clip_id.in_(chunk))
            ).all()
            times: dict[int, list[tuple[int, float, float, float]]] = {}
            stmt = select(
                ClipWindow.clip_id,
                ClipWindow.position,
                ClipWindow.start_s,
                ClipWindow.end_s,
                ClipWindow.scale_s,
            ).where(ClipWindow.descriptor == descriptor, ClipWindow.clip_id.in_(chunk))
            for cid, pos, a, b, c in self.session.execute(stmt):
                times.setdefault(int(cid), []).append((int(pos), float(a), float(b), float(c)))
            for cid, windows, sha, n_features, n_windows in sets:
                rows = sorted(times.get(int(cid), []))
                if len(rows) != int(n_windows):  # written in one transaction: never
                    continue
                arr = np.asarray([r[1:] for r in rows], dtype=np.float64).reshape(-1, 3)
                out[int(cid)] = StoredWindowSet(
                    clip_id=int(cid),
                    windows=str(windows),
                    sha256=None if sha is None else str(sha),
                    n_features=int(n_features),
                    start_s=arr[:, 0].copy(),
                    end_s=arr[:, 1].copy(),
                    scale_s=arr[:, 2].copy(),
                )
        return out

    def count_ready_without_windows(self, descriptor: str, windows: str) -> int:
        """Count the live ready clips without windows of ``descriptor`` under layout ``windows``."""
        stmt = select(func.count()).where(self._ready(), self._lacking_windows(descriptor, windows))
        return int(self.session.scalar(stmt) or 0)

    def _lacking_windows(self, descriptor: str, windows: str) -> Any:
        has = select(ClipWindowSet.clip_id).where(
            ClipWindowSet.clip_id == Clip.id,
            ClipWindowSet.descriptor == descriptor,
            ClipWindowSet.windows == windows,
        )
        return ~has.exists()

    def count_by_status(self) -> dict[str, int]:
        """Return the number of live clips per status."""
        stmt = (
            select(Clip.status, func.count()).where(Clip.deleted_at.is_(None)).group_by(Clip.status)
        )
        return {status: int(n) for status, n in self.session.execute(stmt)}

    def upsert_features(
        self,
        clip_id: int,
        *,
        vgpd: np.ndarray,
        sketch: np.ndarray,
        n_frames_used: int,
        body_size_m: float,
        config_version: str,
        now: datetime,
        vectors: Mapping[str, np.ndarray] | None = None,
    ) -> None:
        """Insert or replace the features of a clip (one row per clip, whatever the retries).

        Parameters
        ----------
        clip_id : int
            Internal id of the clip.
        vgpd : ndarray of shape (1683,)
            Raw VGPD; stored as the clip's ``vgpd@1`` vector (float64).
        sketch : ndarray of shape (n_levels, 1683)
            Frame sketch; stored as float32.
        n_frames_used : int
            Frames after resampling.
        body_size_m : float
            Body size used for scaling, in metres.
        config_version : str
            Identifies the feature configuration that produced them.
        now : datetime
            Time of the write.
        vectors : mapping of str to ndarray of shape (n_features,), optional
            Raw vectors of other descriptors, by descriptor key (``"motion@1"``); each replaces
            the clip's vector of that descriptor. Vectors of descriptors not named are kept.
        """
        vgpd = np.ascontiguousarray(vgpd, dtype="<f8").reshape(-1)
        sketch = np.ascontiguousarray(sketch, dtype="<f4")
        if sketch.ndim != 2 or sketch.shape[1] != vgpd.shape[0]:
            raise ValueError(
                f"sketch of shape {sketch.shape} does not match vgpd of shape {vgpd.shape}"
            )
        values = {
            "clip_id": clip_id,
            "sketch": sketch.tobytes(),
            "n_levels": int(sketch.shape[0]),
            "n_features": int(sketch.shape[1]),
            "n_frames_used": int(n_frames_used),
            "body_size_m": float(body_size_m),
            "config_version": config_version,
            "created_at": now,
        }
        self._upsert(ClipFeatures, values, [ClipFeatures.clip_id])
        self._forget(ClipFeatures, (clip_id,))
        self.upsert_vector(clip_id, VGPD_KEY, vgpd, now=now)
        for key, vector in (vectors or {}).items():
            if key != VGPD_KEY:
                self.upsert_vector(clip_id, key, vector, now=now)

    def upsert_vector(
        self, clip_id: int, descriptor: str, vector: np.ndarray, *, now: datetime
    ) -> None:
        """Insert or replace a clip's raw vector of one descriptor.

        Parameters
        ----------
        clip_id : int
            Internal id of the clip.
        descriptor : str
            The descriptor's key, ``name@version``.
        vector : ndarray of shape (n_features,)
            The raw vector; stored as little-endian float64.
        now : datetime
            Time of the write.

        Raises
        ------
        ValueError
            When the vector is empty or not finite (it would poison every distance).
        """
        arr = np.ascontiguousarray(vector, dtype="<f8").reshape(-1)
        if arr.size == 0 or not np.all(np.isfinite(arr)):
            raise ValueError(
                f"the {descriptor} vector of clip {clip_id} is empty or not finite: not stored"
            )
        values = {
            "clip_id": clip_id,
            "descriptor": descriptor,
            "vector": arr.tobytes(),
            "n_features": int(arr.shape[0]),
            "created_at": now,
        }
        self._upsert(ClipVector, values, [ClipVector.clip_id, ClipVector.descriptor])
        self._forget(ClipVector, (clip_id, descriptor))

    def _upsert(self, table: Any, values: dict[str, Any], keys: list[Any]) -> None:
        dialect = self.session.get_bind().dialect.name
        insert = postgresql.insert if dialect == "postgresql" else sqlite.insert
        stmt = insert(table).values(**values)
        names = {k.key for k in keys}
        stmt = stmt.on_conflict_do_update(
            index_elements=keys, set_={k: stmt.excluded[k] for k in values if k not in names}
        )
        self.session.execute(stmt)

    def _forget(self, model: Any, key: tuple[Any, ...]) -> None:
        existing = self.session.identity_map.get(self.session.identity_key(model, key))
        if existing is not None:
            self.session.expire(existing)

    def get_features(self, clip_id: int) -> ClipFeatures | None:
        """Return the stored features of a clip, or None."""
        return self.session.get(ClipFeatures, clip_id)

    def get_vector(self, clip_id: int, descriptor: str) -> np.ndarray | None:
        """Return a clip's raw vector of ``descriptor`` (float64, (n_features,)), or None."""
        row = self.session.get(ClipVector, (clip_id, descriptor))
        return None if row is None else row.array()

    def descriptors_of(self, clip_id: int) -> list[str]:
        """Return the keys of the descriptors a clip has vectors of, sorted."""
        stmt = select(ClipVector.descriptor).where(ClipVector.clip_id == clip_id)
        return sorted(str(d) for d in self.session.scalars(stmt))

    def get_vector_row(self, clip_id: int, descriptor: str) -> ClipVector | None:
        """Return a clip's stored ``clip_vector`` row of ``descriptor`` (its bytes as stored)."""
        return self.session.get(ClipVector, (clip_id, descriptor))

    def public_ids_of(self, clip_ids: Collection[int]) -> dict[int, str]:
        """Return ``{internal id: public id}`` of the given clips (deleted ones too)."""
        if not clip_ids:
            return {}
        stmt = select(Clip.id, Clip.public_id).where(Clip.id.in_(list(clip_ids)))
        return {int(i): str(p) for i, p in self.session.execute(stmt)}

    def vectors_by_id(self, descriptor: str, clip_ids: Sequence[int]) -> dict[int, np.ndarray]:
        """Return the raw vectors of ``descriptor`` of the given clips, by internal id.

        Read ``FETCH_CHUNK`` ids per statement; a clip without such a vector is absent. Each
        vector is a writable float64 copy of shape (n_features,).
        """
        out: dict[int, np.ndarray] = {}
        for start in range(0, len(clip_ids), FETCH_CHUNK):
            chunk = list(clip_ids[start : start + FETCH_CHUNK])
            stmt = select(ClipVector.clip_id, ClipVector.vector).where(
                ClipVector.descriptor == descriptor, ClipVector.clip_id.in_(chunk)
            )
            for cid, blob in self.session.execute(stmt):
                out[int(cid)] = np.frombuffer(blob, dtype="<f8").astype(np.float64)
        return out

    def vectors_by_public_id(
        self, descriptor: str, public_ids: Sequence[str]
    ) -> dict[str, np.ndarray]:
        """Return the raw vectors of ``descriptor`` of the given clips, by public id.

        As :meth:`vectors_by_id` (chunks of ``FETCH_CHUNK``; float64 copies, (n_features,)).
        """
        found: dict[str, np.ndarray] = {}
        for start in range(0, len(public_ids), FETCH_CHUNK):
            chunk = list(public_ids[start : start + FETCH_CHUNK])
            stmt = (
                select(Clip.public_id, ClipVector.vector)
                .join(ClipVector, ClipVector.clip_id == Clip.id)
                .where(ClipVector.descriptor == descriptor, Clip.public_id.in_(chunk))
            )
            for pid, blob in self.session.execute(stmt):
                found[str(pid)] = np.frombuffer(blob, dtype="<f8").astype(np.float64)
        return found

    def searchable_rows(
        self, descriptor: str, n_features: int
    ) -> list[tuple[int, str, str, str | None]]:
        """Return ``(id, public_id, name, label)`` of the live ready clips with such a vector.

        In id order. Only clips with features count, and vectors of another length than
        ``n_features`` (which one descriptor never stores) are left out with the clips that have
        none.
        """
        stmt = (
            select(Clip.id, Clip.public_id, Clip.name, Clip.label)
            .join(ClipFeatures, ClipFeatures.clip_id == Clip.id)
            .join(
                ClipVector,
                (ClipVector.clip_id == Clip.id)
                & (ClipVector.descriptor == descriptor)
                & (ClipVector.n_features == n_features),
            )
            .where(Clip.status == ClipStatus.READY, Clip.deleted_at.is_(None))
            .order_by(Clip.id)
        )
        return [(int(i), str(p), str(n), lab) for i, p, n, lab in self.session.execute(stmt)]

    def search_metadata(
        self,
    ) -> dict[int, tuple[str, float | None, float | None, int | None, datetime]]:
        """Return what search filters test of every live ready clip, by internal id.

        Each value is ``(format, fps, duration_s, source_joints, created_at)``; ``source_joints``
        is ``skeleton.source_joints`` (None when the clip has no skeleton recorded).
        """
        joints = Clip.skeleton["source_joints"].as_integer()
        stmt = select(
            Clip.id, Clip.format, Clip.fps, Clip.duration_s, joints, Clip.created_at
        ).where(self._ready())
        return {
            int(cid): (str(fmt), fps, dur, None if n is None else int(n), created)
            for cid, fmt, fps, dur, n, created in self.session.execute(stmt)
        }

    def vectors_and_sketches(
        self, descriptor: str, clip_ids: Sequence[int]
    ) -> list[tuple[np.ndarray, np.ndarray, int]]:
        """Return ``(vector, sketch, n_frames_used)`` of the given clips, in id order.

        ``vector`` is the raw vector of ``descriptor`` (float64, (n_features,)), ``sketch`` the
        stored quantiles (float32, (n_levels, 1683)), both read-only views of the stored bytes;
        a clip without either row is absent. Read ``FETCH_CHUNK`` ids per statement.
        """
        out: list[tuple[np.ndarray, np.ndarray, int]] = []
        for start in range(0, len(clip_ids), FETCH_CHUNK):
            chunk = [int(i) for i in clip_ids[start : start + FETCH_CHUNK]]
            stmt = (
                select(
                    ClipVector.vector,
                    ClipFeatures.sketch,
                    ClipFeatures.n_levels,
                    ClipFeatures.n_features,
                    ClipFeatures.n_frames_used,
                )
                .join(ClipVector, ClipVector.clip_id == ClipFeatures.clip_id)
                .where(ClipVector.descriptor == descriptor, ClipFeatures.clip_id.in_(chunk))
                .order_by(ClipFeatures.clip_id)
            )
            for vector, blob, n_levels, n_features, n_frames in self.session.execute(stmt):
                sketch = np.frombuffer(blob, dtype="<f4").reshape(n_levels, n_features)
                out.append((np.frombuffer(vector, dtype="<f8"), sketch, int(n_frames)))
        return out

    def ready_clips(self, *, descriptor: str, label: str | None = None) -> list[ReadyClip]:
        """Return every live ``ready`` clip that has a vector of ``descriptor``, in id order.

        This is the snapshot a training job reads; ready clips without a vector of the
        descriptor are left out (:meth:`count_ready_without` counts them).
        """
        stmt = (
            select(
                Clip.id,
                Clip.public_id,
                Clip.name,
                Clip.label,
                ClipFeatures,
                ClipVector.vector,
                Clip.duration_s,
            )
            .join(ClipFeatures, ClipFeatures.clip_id == Clip.id)
            .join(
                ClipVector,
                and_(ClipVector.clip_id == Clip.id, ClipVector.descriptor == descriptor),
            )
            .where(Clip.status == ClipStatus.READY, Clip.deleted_at.is_(None))
            .order_by(Clip.id)
        )
        if label is not None:
            stmt = stmt.where(Clip.label == label)
        return [
            ReadyClip(
                id=cid,
                public_id=pid,
                name=name,
                label=lab,
                vector=np.frombuffer(blob, dtype="<f8").astype(np.float64),
                sketch=feat.sketch_array(),
                n_frames_used=feat.n_frames_used,
                duration_s=duration,
            )
            for cid, pid, name, lab, feat, blob, duration in self.session.execute(stmt)
        ]

    def _ready(self) -> Any:
        return and_(Clip.status == ClipStatus.READY, Clip.deleted_at.is_(None))

    def _lacking(self, descriptor: str) -> Any:
        has = select(ClipVector.clip_id).where(
            ClipVector.clip_id == Clip.id, ClipVector.descriptor == descriptor
        )
        return ~has.exists()

    def count_ready(self) -> int:
        """Count the live ``ready`` clips."""
        return int(self.session.scalar(select(func.count()).where(self._ready())) or 0)

    def count_ready_without(self, descriptor: str) -> int:
        """Count the live ``ready`` clips that have no vector of ``descriptor``."""
        stmt = select(func.count()).where(self._ready(), self._lacking(descriptor))
        return int(self.session.scalar(stmt) or 0)

    def ready_without(self, descriptor: str, *, after_id: int = 0, limit: int = 32) -> list[Clip]:
        """Return live ``ready`` clips lacking a vector of ``descriptor``, in id order.

        Parameters
        ----------
        descriptor : str
            The descriptor's key.
        after_id : int
            Only clips of a larger internal id (the cursor of a reindex run).
        limit : int
            At most this many.
        """
        stmt = (
            select(Clip)
            .where(self._ready(), self._lacking(descriptor), Clip.id > after_id)
            .order_by(Clip.id)
            .limit(limit)
        )
        return list(self.session.scalars(stmt))

    def count_ready_lacking(self, descriptor: str, windows: str) -> int:
        """Count the live ready clips lacking the vector or the windows of ``descriptor``."""
        lacking = or_(self._lacking(descriptor), self._lacking_windows(descriptor, windows))
        return int(self.session.scalar(select(func.count()).where(self._ready(), lacking)) or 0)

    def ready_lacking(
        self, descriptor: str, windows: str, *, after_id: int = 0, limit: int = 32
    ) -> list[tuple[Clip, bool]]:
        """Return live ready clips lacking the vector or the windows of ``descriptor``.

        As :meth:`ready_without`, for the reindex that also computes windows (issue 16): each
        clip comes with whether it lacks the vector (else only its windows are missing, or were
        made under another layout than ``windows``).
        """
        lacking_vector = self._lacking(descriptor)
        stmt = (
            select(Clip, lacking_vector)
            .where(
                self._ready(),
                or_(lacking_vector, self._lacking_windows(descriptor, windows)),
                Clip.id > after_id,
            )
            .order_by(Clip.id)
            .limit(limit)
        )
        return [(clip, bool(needs)) for clip, needs in self.session.execute(stmt)]

    def label_counts(self, *, descriptor: str | None = None) -> dict[str, int]:
        """Return the number of live ready labeled clips per label.

        Parameters
        ----------
        descriptor : str, optional
            Count only clips that have a vector of this descriptor (what a training on it sees).
        """
        stmt = (
            select(Clip.label, func.count())
            .where(self._ready(), Clip.label.is_not(None))
            .group_by(Clip.label)
        )
        if descriptor is not None:
            stmt = stmt.where(~self._lacking(descriptor))
        return {str(label): int(n) for label, n in self.session.execute(stmt)}

    def label_summary(self) -> list[tuple[str, int, int]]:
        """Return every label of the live clips with its clip counts, sorted by label.

        One ``GROUP BY`` over the live labeled clips; sorted here in code point order, so both
        backends agree whatever the database's collation.

        Returns
        -------
        list of (str, int, int)
            ``(label, n_clips, n_ready)``: live clips with the label (any status), and of them
            the ``ready`` ones.
        """
        stmt = (
            select(
                Clip.label,
                func.count(),
                func.count(case((Clip.status == ClipStatus.READY, 1))),
            )
            .where(Clip.deleted_at.is_(None), Clip.label.is_not(None))
            .group_by(Clip.label)
        )
        rows = [(str(lab), int(n), int(ready)) for lab, n, ready in self.session.execute(stmt)]
        return sorted(rows)

    def live_named(self, name: str, *, limit: int) -> tuple[list[Clip], int]:
        """Return the live clips named ``name`` (the first ``limit``, by id) and how many there are.

        Parameters
        ----------
        name : str
            The exact name (case and spaces count).
        limit : int
            Most clips returned (the count is exact whatever it is).

        Returns
        -------
        clips : list of Clip
            At most ``limit``, oldest first.
        n_named : int
            How many live clips have the name.
        """
        live = and_(Clip.name == name, Clip.deleted_at.is_(None))
        clips = list(self.session.scalars(select(Clip).where(live).order_by(Clip.id).limit(limit)))
        if len(clips) < limit:
            return clips, len(clips)
        return clips, int(self.session.scalar(select(func.count()).where(live)) or 0)

    def label_changes(self, *, since: datetime | None) -> tuple[int, datetime | None]:
        """Count the clips whose label changed after ``since``; return the newest change too.

        A change is what sets ``label_changed_at``: a relabel, a labeled clip becoming ready or
        a labeled ready clip deleted (deleted clips count: they left the training set).

        Parameters
        ----------
        since : datetime or None
            Count changes strictly after it; None counts every clip that ever had one.

        Returns
        -------
        n_changed : int
            Clips changed after ``since``.
        last : datetime or None
            The newest ``label_changed_at`` of any clip, None when there is none.
        """
        changed = (
            func.count(Clip.id)
            if since is None
            else func.count(case((Clip.label_changed_at > since, 1)))
        )
        stmt = select(changed, func.max(Clip.label_changed_at)).where(
            Clip.label_changed_at.is_not(None)
        )
        n_changed, last = self.session.execute(stmt).one()
        return int(n_changed or 0), last

    def last_ready_at(self) -> datetime | None:
        """Return when the newest change to a live ready clip was written (its ``updated_at``)."""
        return self.session.scalar(select(func.max(Clip.updated_at)).where(self._ready()))

    def training_counts(self) -> TrainingCounts:
        """Count the labeled and unlabeled ready clips and the distinct labels among them."""
        stmt = select(
            func.count(Clip.label),
            func.count() - func.count(Clip.label),
            func.count(func.distinct(Clip.label)),
        ).where(Clip.status == ClipStatus.READY, Clip.deleted_at.is_(None))
        n_labeled, n_unlabeled, n_classes = self.session.execute(stmt).one()
        return TrainingCounts(int(n_labeled), int(n_unlabeled), int(n_classes))


class ModelRepository:
    """Queries on trained models.

    Parameters
    ----------
    session : Session
        The caller's session (the caller commits).
    """

    def __init__(self, session: Session) -> None:
        self.session = session

    def next_version(self) -> int:
        """Return the version a new model gets (1 for the first)."""
        return int(self.session.scalar(select(func.coalesce(func.max(Model.version), 0))) or 0) + 1

    def create(
        self,
        *,
        now: datetime,
        descriptor: str,
        params: Mapping[str, Any] | None = None,
        job_id: int | None = None,
        version: int | None = None,
    ) -> Model:
        """Insert a ``training`` model with the next version and flush it.

        ``descriptor`` is the key of the descriptor it is trained on (``"motion@1"``).

        Raises
        ------
        sqlalchemy.exc.IntegrityError
            When a concurrent transaction took the same version; retry the use case.
        """
        model = Model(
            version=version if version is not None else self.next_version(),
            status=ModelStatus.TRAINING,
            active=False,
            descriptor=descriptor,
            params=dict(params or {}),
            job_id=job_id,
            created_at=now,
        )
        self.session.add(model)
        self.session.flush()
        return model

    def get(self, version: int) -> Model | None:
        """Return the model of ``version``, or None."""
        return self.session.scalars(select(Model).where(Model.version == version)).one_or_none()

    def list(self) -> list[Model]:
        """Return every model, newest version first."""
        return list(self.session.scalars(select(Model).order_by(Model.version.desc())))

    def of_job(self, job_id: int) -> Model | None:
        """Return the model a train job (internal id) trains, or None."""
        return self.session.scalars(select(Model).where(Model.job_id == job_id)).first()

    def of_jobs(self, job_ids: Collection[int]) -> dict[int, Model]:
        """Return ``{job id: model}`` of the given train jobs (internal ids) that have one."""
        if not job_ids:
            return {}
        stmt = select(Model).where(Model.job_id.in_(list(job_ids)))
        return {m.job_id: m for m in self.session.scalars(stmt) if m.job_id is not None}

    def active(self) -> Model | None:
        """Return the active model, or None when search is Euclidean."""
        return self.session.scalars(select(Model).where(Model.active.is_(True))).one_or_none()

    def mark_ready(
        self,
        model: Model,
        *,
        params: Mapping[str, Any],
        metrics: Mapping[str, Any],
        n_labeled: int,
        n_unlabeled: int,
        n_classes: int,
        file_path: str,
        now: datetime,
    ) -> None:
        """Record a finished training."""
        model.status, model.error = ModelStatus.READY, None
        model.params, model.metrics = dict(params), dict(metrics)
        model.n_labeled, model.n_unlabeled, model.n_classes = n_labeled, n_unlabeled, n_classes
        model.file_path, model.finished_at = file_path, now

    def latest_trained(self) -> Model | None:
        """Return the newest model whose training ended (``ready`` or ``failed``), or None."""
        stmt = (
            select(Model)
            .where(Model.status != ModelStatus.TRAINING)
            .order_by(Model.version.desc())
            .limit(1)
        )
        return self.session.scalars(stmt).first()

    def record_snapshot(self, version: int, *, at: datetime, n_clips: int) -> bool:
        """Record when the training of ``version`` read its clips and how many were ready.

        Returns
        -------
        bool
            False when the model is not ``training`` any more (nothing written).
        """
        stmt = (
            update(Model)
            .where(Model.version == version, Model.status == ModelStatus.TRAINING)
            .values(snapshot_at=at, snapshot_clips=int(n_clips))
        )
        return bool(cast(CursorResult[Any], self.session.execute(stmt)).rowcount)

    def mark_failed(self, model: Model, error: str, *, now: datetime) -> None:
        """Record a failed training; the model never becomes active."""
        model.status, model.error, model.finished_at = ModelStatus.FAILED, error, now
        model.active = False

    def activate(self, model: Model, *, now: datetime, note: str | None = None) -> bool:
        """Make ``model`` the only active model.

        Returns
        -------
        bool
            True when the active model changed (bump the catalog version then).

        Raises
        ------
        ValueError
            When the model is not ``ready``.
        """
        if model.status != ModelStatus.READY:
            raise ValueError(f"model {model.version} is {model.status}, not ready: cannot activate")
        # Serialise activations on the catalog row (Postgres; SQLite writers are serial anyway):
        # a concurrent activation waits here, then sees this one's result instead of tripping
        # the one-active index.
        self.session.execute(
            select(CatalogState.id).where(CatalogState.id == 1).with_for_update()
        ).all()
        if note is not None:
            model.activation_note = note
        if model.active:
            return False
        self.session.execute(
            update(Model)
            .where(Model.active.is_(True), Model.id != model.id)
            .values(active=False)
            .execution_options(synchronize_session="fetch")
        )
        model.active, model.activated_at = True, now
        self.session.flush()
        return True


class CatalogRepository:
    """The single-row catalog version that API replicas watch.

    Parameters
    ----------
    session : Session
        The caller's session (the caller commits).
    """

    def __init__(self, session: Session) -> None:
        self.session = session

    def version(self) -> int:
        """Return the current catalog version (0 before the first change)."""
        value = self.session.scalar(select(CatalogState.version).where(CatalogState.id == 1))
        return int(value or 0)

    def descriptor(self) -> str | None:
        """Return the descriptor of the no-model Euclidean search, None when not pinned yet."""
        value = self.session.scalar(select(CatalogState.descriptor).where(CatalogState.id == 1))
        return None if value is None else str(value)

    def set_descriptor(self, descriptor: str, *, only_if_unset: bool = False) -> bool:
        """Set the descriptor of the no-model Euclidean search, in the caller's transaction.

        Parameters
        ----------
        descriptor : str
            The descriptor's key.
        only_if_unset : bool
            Change it only while it is unset (the first ingest pins the configured one).

        Returns
        -------
        bool
            Whether it changed (bump the catalog version then, when no model is active).
        """
        stmt = update(CatalogState).where(
            CatalogState.id == 1,
            or_(CatalogState.descriptor.is_(None), CatalogState.descriptor != descriptor),
        )
        if only_if_unset:
            stmt = stmt.where(CatalogState.descriptor.is_(None))
        result = cast(
            "CursorResult[Any]",
            self.session.execute(
                stmt.values(descriptor=descriptor).execution_options(synchronize_session=False)
            ),
        )  # an UPDATE's result: it has the rows matched
        return bool(result.rowcount)

    def bump(self, *, now: datetime) -> int:
        """Increment the catalog version in the caller's transaction and return the new value."""
        stmt = (
            update(CatalogState)
            .where(CatalogState.id == 1)
            .values(version=CatalogState.version + 1, updated_at=now)
            .returning(CatalogState.version)
            .execution_options(synchronize_session=False)
        )
        value = self.session.execute(stmt).scalar_one_or_none()
        if value is None:  # a schema made by create_all rather than the migration
            self.session.add(CatalogState(id=1, version=1, updated_at=now))
            self.session.flush()
            return 1
        return int(value)
