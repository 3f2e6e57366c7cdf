"""Reindex job: every ready clip gets its vector of a descriptor, recomputed from its stored file.

Payload: ``{"descriptor": key}`` (``"motion@1"``), queued by ``POST /v1/admin/reindex`` with the
configured descriptor (:func:`service.core.db.queue.enqueue_reindex`). The handler works in batches
of :data:`BATCH_CLIPS` clips, taken in id order among the live ready clips that still lack a
vector of the descriptor: it reads each clip's blob (and ASF skeleton), extracts its features
under the descriptor, and commits the batch's vectors together with the job's progress, in one
transaction fenced by the lease. So

- a crash loses at most the batch in progress: the next attempt (the lease expires and another
  worker reclaims the job, or an admin queues a new reindex) starts from the clips still lacking
  the vector;
- searches are untouched meanwhile: they use the active model's descriptor (or, without a model,
  the catalog's Euclidean descriptor), whose vectors the reindex never changes;
- a clip that fails (its file no longer parses under the new descriptor, its blob is missing) is
  recorded in the clip's ``error`` and the batch goes on; the clip stays ``ready`` and searchable
  under the old descriptor, and is left out of searches under the new one.

When no clip is left, the completion (the worker's fenced transaction) moves the catalog's
Euclidean descriptor to the new one, and, unless the active model already uses it, queues a
train job on it (``activate="auto"``) when there are enough labels: search switches to the new
descriptor when that model is trained and activated, and keeps the old model until then.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from kinemetric.errors import ClipTooLongError, MotionParseError
from service.core.blobstore import BlobNotFound
from service.core.db.enums import ClipStatus
from service.core.db.models import Clip
from service.core.db.queue import (
    Apply,
    ClaimedJob,
    JobRepository,
    begin_write,
    enqueue_training,
    training_shortfall,
)
from service.core.db.repositories import CatalogRepository, ClipRepository, ModelRepository
from service.core.features import feature_config
from service.core.index import row_problem
from service.core.windows import WINDOWS_KEY, EncodedWindows, store_windows
from worker.jobs import FatalJobError, JobContext, LeaseLost
from worker.jobs.ingest import extract_windows, store_clip_windows

__all__ = ["BATCH_CLIPS", "HANDLER", "REINDEX_ERROR_PREFIX", "ReindexHandler"]

log = logging.getLogger(__name__)

BATCH_CLIPS = 32
"""Clips per committed batch: a crash repeats at most this many extractions."""

BATCH_BYTES = 256 << 20
"""A batch is committed early once its window vectors pass this many bytes (long takes)."""

REINDEX_ERROR_PREFIX = "reindex to "
"""Start of the error a reindex records on a ready clip it could not compute."""


@dataclasses.dataclass(frozen=True)
class _ClipRef:
    id: int
    name: str
    format: str
    sha256: str
    skeleton_sha256: str | None
    needs_vector: bool = True


@dataclasses.dataclass(frozen=True, eq=False)
class _Result:
    """What the reindex computed for one clip: its vector (None: it had one) and windows."""

    vector: np.ndarray | None
    windows: EncodedWindows | str


@dataclasses.dataclass
class _Tally:
    done: int = 0
    failed: int = 0
    total: int = 0


class ReindexHandler:
    """Computes the vectors of one descriptor for every ready clip, batch by batch.

    Parameters
    ----------
    batch_size : int
        Clips per committed batch (:data:`BATCH_CLIPS` by default).
    """

    def __init__(self, batch_size: int = BATCH_CLIPS) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size={batch_size} must be at least 1")
        self.batch_size = batch_size

    def run(self, ctx: JobContext) -> Apply | None:
        """Reindex every ready clip lacking the vector; return the write of the final switch."""
        from kinemetric.features.descriptor import get_descriptor

        raw_key = ctx.job.payload.get("descriptor")
        if not isinstance(raw_key, str) or not raw_key:
            raise FatalJobError(f"reindex job payload names no descriptor: {ctx.job.payload}")
        try:
            spec = get_descriptor(raw_key)
        except ValueError as exc:
            raise FatalJobError(f"cannot reindex to {raw_key!r}: {exc}") from exc
        key = spec.key
        config = feature_config(key, max_frames=ctx.settings.max_frames)
        _forget_lost_windows(ctx, key)
        tally = _Tally()
        with ctx.session_factory() as session:
            clips = ClipRepository(session)
            tally.total = clips.count_ready()
            tally.done = tally.total - clips.count_ready_lacking(key, WINDOWS_KEY)
        ctx.progress(_fraction(tally), _message(key, tally))
        cursor = 0
        while True:
            ctx.check_interrupted()
            with ctx.session_factory() as session:
                batch = [
                    _ClipRef(c.id, c.name, c.format, c.sha256, c.skeleton_sha256, needs)
                    for c, needs in ClipRepository(session).ready_lacking(
                        key, WINDOWS_KEY, after_id=cursor, limit=self.batch_size
                    )
                ]
            if not batch:
                break
            results: dict[int, _Result | str] = {}
            pending_bytes = 0
            for ref in batch:
                ctx.check_interrupted()
                result = self._extract(ctx, ref, config, key)
                results[ref.id] = result
                if isinstance(result, _Result) and not isinstance(result.windows, str):
                    pending_bytes += result.windows.size_bytes
                if pending_bytes > BATCH_BYTES:  # long takes: bound the memory held
                    self._commit(ctx, key, results, tally)
                    results, pending_bytes = {}, 0
            cursor = batch[-1].id
            self._commit(ctx, key, results, tally)
        log.info(
            "reindex to %s: %d of %d ready clips have the vector, %d failed",
            key,
            tally.done,
            tally.total,
            tally.failed,
        )
        return _finisher(ctx.job.id, key, tally, ctx.settings)

    def _extract(self, ctx: JobContext, ref: _ClipRef, config: Any, key: str) -> _Result | str:
        """Return the clip's vector of ``key`` (when it lacks one) and windows, or why not."""
        try:
            data = ctx.blobs.read_bytes(ref.sha256)
            skeleton = ctx.blobs.read_bytes(ref.skeleton_sha256) if ref.skeleton_sha256 else None
            if ref.format == "amc" and skeleton is None:
                return f"{ref.name}: an AMC clip needs its ASF skeleton, and none was stored"
            found, windows = extract_windows(  # the clip's sketch was stored at ingest
                data,
                format=ref.format,
                skeleton=skeleton,
                name=ref.name,
                descriptors=[key],
                max_frames=config.max_frames,
                with_features=ref.needs_vector,
                with_sketch=False,
            )
        except BlobNotFound as exc:
            return f"the stored file of clip {ref.name!r} is missing: {exc}"
        except ClipTooLongError as exc:
            return f"{exc} (KINEMETRIC_MAX_FRAMES)"
        except (MotionParseError, ValueError) as exc:
            return str(exc) or type(exc).__name__
        except MemoryError:
            return (
                f"{ref.name}: ran out of memory computing its {key} features (not retried; "
                f"KINEMETRIC_MAX_FRAMES is {ctx.settings.max_frames:,})"
            )
        vector = None
        if ref.needs_vector:
            features = found.get(key)
            if features is None or isinstance(features, str):
                got = ", ".join(found) or "nothing"
                return f"extraction gave {got}, not a {key} vector"
            problem = row_problem(features.vector)
            if problem is not None:  # it would be left out of search, and the clip failed
                return (
                    f"{ref.name}: its {key} vector cannot be searched: {problem}; the file most "
                    "likely holds an absurd coordinate or offset"
                )
            vector = features.vector
        win = windows.get(key, f"no {key} windows computed")
        if not isinstance(win, str):
            win = store_windows(ctx.blobs, win)  # before the transaction that names it
        return _Result(vector=vector, windows=win)

    def _commit(
        self,
        ctx: JobContext,
        key: str,
        results: Mapping[int, _Result | str],
        tally: _Tally,
    ) -> None:
        """Write one batch and the job's progress in one transaction, fenced by the lease."""
        job = ctx.job
        with ctx.session_factory() as session, begin_write(session):
            clips = ClipRepository(session)
            now = ctx.clock()
            failed = 0
            for clip_id, result in results.items():
                clip = clips.get(clip_id)
                # deleted or re-queued meanwhile
                if clip is None or clip.status != ClipStatus.READY:
                    continue
                if isinstance(result, str):
                    failed += 1
                    clip.error = f"{REINDEX_ERROR_PREFIX}{key} failed: {result}"
                    log.warning("reindex to %s: clip %s: %s", key, clip.public_id, result)
                    continue
                if result.vector is not None:
                    try:
                        clips.upsert_vector(clip_id, key, result.vector, now=now)
                    except ValueError as exc:  # not finite: it would poison every distance
                        failed += 1
                        clip.error = f"{REINDEX_ERROR_PREFIX}{key} failed: {exc}"
                        continue
                if isinstance(result.windows, str):  # its vector is stored, its windows not
                    failed += 1
                    clip.error = f"{REINDEX_ERROR_PREFIX}{key} failed: windows: {result.windows}"
                    log.warning("reindex to %s: clip %s windows: %s", key, clip.public_id, result)
                    continue
                store_clip_windows(session, ctx.blobs, clip_id, {key: result.windows}, now=now)
                if _is_reindex_error(clip):
                    clip.error = None
            tally.total = clips.count_ready()
            tally.done = tally.total - clips.count_ready_lacking(key, WINDOWS_KEY)
            tally.failed += failed
            if _serving_descriptor(session, ctx.settings.descriptor) == key:
                CatalogRepository(session).bump(now=now)  # search reads these very vectors
            held = JobRepository(session).set_progress(
                job.id, job.worker_id, _fraction(tally), _message(key, tally)
            )
            if not held:
                ctx.lease_lost.set()
                raise LeaseLost(f"job {job.public_id}: lease lost; batch not written")

    def on_failed(self, session: Session, job: ClaimedJob, error: str, now: datetime) -> None:
        """Nothing to undo: the vectors written so far are kept, and search never used them."""


def _forget_lost_windows(ctx: JobContext, key: str) -> None:
    """Drop the window rows of ``key`` whose blob is gone, so that this reindex computes them.

    A blob lost from the store (a disk restored without it) leaves its clip out of segment
    search, counted in ``clips_without_windows``; its rows would still say it has windows.
    """
    with ctx.session_factory() as session, begin_write(session):
        clips = ClipRepository(session)
        for clip_id, sha256 in clips.window_blobs(key):
            if not ctx.blobs.exists(sha256):
                log.warning("reindex to %s: clip %d: window blob %s is lost", key, clip_id, sha256)
                clips.drop_windows(clip_id, key)


def _serving_descriptor(session: Session, configured: str) -> str:
    """Return the descriptor search uses now: the active model's, else the Euclidean one."""
    active = ModelRepository(session).active()
    if active is not None:
        return active.descriptor
    return CatalogRepository(session).descriptor() or configured


def _fraction(tally: _Tally) -> float:
    return 1.0 if tally.total == 0 else (tally.done + tally.failed) / tally.total


def _message(key: str, tally: _Tally) -> str:
    failed = f", {tally.failed} failed (see each clip's error)" if tally.failed else ""
    return f"{tally.done}/{tally.total} ready clips have {key} vectors and windows{failed}"


def _finisher(job_id: int, key: str, tally: _Tally, settings: Any) -> Apply:
    def apply(session: Session, now: datetime) -> None:
        catalog = CatalogRepository(session)
        active = ModelRepository(session).active()
        notes = [_message(key, tally)]
        if catalog.set_descriptor(key) and active is None:
            catalog.bump(now=now)
            notes.append(f"Euclidean search now uses {key}")
        if active is not None and active.descriptor == key:
            notes.append(f"the active model {active.version} already uses {key}")
        else:
            notes.append(_queue_training(session, key, settings, now))
        job = JobRepository(session).get(job_id)
        if job is not None:
            job.progress_message = "; ".join(notes)
        log.info("reindex to %s done: %s", key, "; ".join(notes))

    return apply


def _queue_training(session: Session, key: str, settings: Any, now: datetime) -> str:
    """Queue a train job on ``key`` when there are enough labels; say what happened."""
    jobs = JobRepository(session)
    pending = jobs.pending_train()
    if pending is not None:
        return (
            f"no training queued: train job {pending.public_id} is {pending.status}; retrain "
            f"on {key} once it ends (POST /v1/admin/retrain)"
        )
    counts = ClipRepository(session).label_counts(descriptor=key)
    shortfall = training_shortfall(
        counts, min_labeled=settings.train_min_labeled, min_classes=settings.train_min_classes
    )
    if shortfall is not None:
        return f"no training queued: {shortfall}"
    try:
        with session.begin_nested():
            job, model = enqueue_training(
                session,
                now=now,
                descriptor=key,
                activate="auto",
                trigger="reindex",
                reason=f"queued by the reindex to {key}",
            )
    except IntegrityError:  # another replica queued a train job just now
        return "no training queued: another train job was queued meanwhile"
    return (
        f"train job {job.public_id} queued for model {model.version} on {key} "
        "(activate auto: search switches to it once it is trained and validated)"
    )


def _is_reindex_error(clip: Clip) -> bool:
    return bool(clip.error and clip.error.startswith(REINDEX_ERROR_PREFIX))


HANDLER = ReindexHandler()
