"""Use cases of models, training and jobs.

``POST /v1/admin/retrain`` inserts, in one transaction, the ``training`` model row (so the answer
can name the version it will write) and the ``train`` job whose payload names that version, the
params and the activation mode; the worker's train handler does the rest. A partial unique index
keeps at most one train job queued or running, so two replicas cannot both accept a retrain.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.api.errors import Conflict, NotFound, UnprocessableEntity
from service.api.inputs import shown
from service.api.schemas import JobOut, ModelOut, ReindexIn, ReindexOut, RetrainIn, RetrainOut
from service.core.db.base import utcnow
from service.core.db.enums import JobKind, JobStatus, ModelStatus
from service.core.db.models import Job, Model
from service.core.db.queue import (
    MIN_CLIPS_PER_CLASS,
    TRAIN_TRIGGERS,
    JobRepository,
    begin_write,
    enqueue_reindex,
    enqueue_training,
    training_shortfall,
)
from service.core.db.repositories import CatalogRepository, ClipRepository, ModelRepository
from service.core.settings import Settings
from service.core.windows import WINDOWS_KEY

__all__ = [
    "MIN_CLIPS_PER_CLASS",
    "activate_model",
    "active_model",
    "get_job",
    "job_out",
    "list_models",
    "descriptor_key",
    "request_reindex",
    "request_retrain",
]

log = logging.getLogger(__name__)


def _label_counts(session: Session, descriptor: str) -> dict[str, int]:
    return ClipRepository(session).label_counts(descriptor=descriptor)


def descriptor_key(requested: str | None, settings: Settings) -> str:
    """Return the key (``name@version``) of a requested descriptor, the configured one by default.

    Raises
    ------
    UnprocessableEntity
        For a name the library does not compute (the message names the known ones) or another
        version of a known one.
    """
    from kinemetric.features.descriptor import get_descriptor

    if requested is None:
        return settings.descriptor
    try:
        return get_descriptor(requested.strip()).key
    except ValueError as exc:
        raise UnprocessableEntity(f"descriptor: {exc}") from None


def _check_enough_labels(
    counts: Mapping[str, int], settings: Settings, key: str, n_without: int = 0
) -> None:
    shortfall = training_shortfall(
        counts, min_labeled=settings.train_min_labeled, min_classes=settings.train_min_classes
    )
    if shortfall is None:
        return
    if n_without:
        which = ", the configured descriptor" if key == settings.descriptor else ""
        raise UnprocessableEntity(
            f"{shortfall} with a {key} vector{which}; "
            f"{n_without} ready clips have none yet: run POST /v1/admin/reindex, which queues "
            "the training when it ends"
        )
    raise UnprocessableEntity(
        f"{shortfall}. Label more clips with PATCH /v1/clips/{{id}} or upload labeled clips"
    )


def request_retrain(session: Session, settings: Settings, request: RetrainIn) -> RetrainOut:
    """Accept a training run: a ``training`` model row and a queued ``train`` job.

    Raises
    ------
    UnprocessableEntity
        An unknown descriptor, or too few labeled clips (the message says how many are needed).
    Conflict
        When a training job is already queued or running.
    """
    # checked by name, type and range when the body was read (schemas.TrainingParams)
    params = request.params.model_dump(exclude_unset=True) if request.params is not None else {}
    key = descriptor_key(request.descriptor, settings)
    try:
        with begin_write(session):
            jobs = JobRepository(session)
            pending = jobs.pending_train()
            if pending is not None:
                raise Conflict(
                    f"training job {pending.public_id} is already {pending.status}; wait for it "
                    f"(GET /v1/jobs/{pending.public_id})"
                )
            reindex = jobs.pending(JobKind.REINDEX)
            if reindex is not None:
                raise Conflict(
                    f"reindex job {reindex.public_id} is {reindex.status}: it queues a training "
                    f"on the new vectors when it ends (GET /v1/jobs/{reindex.public_id})"
                )
            _check_enough_labels(
                _label_counts(session, key),
                settings,
                key,
                ClipRepository(session).count_ready_without(key),
            )
            job, model = enqueue_training(
                session,
                now=utcnow(),
                descriptor=key,
                params=params,
                activate=request.activate,
            )
            out = RetrainOut(job_id=job.public_id, model_version=model.version)
    except IntegrityError as exc:  # another replica enqueued a train job (or took the version)
        raise Conflict("a training job is already queued or running; wait for it") from exc
    log.info("training job %s queued for model version %d", out.job_id, out.model_version)
    return out


def request_reindex(
    session: Session, settings: Settings, request: ReindexIn | None = None
) -> ReindexOut:
    """Accept a reindex: a queued ``reindex`` job to the requested or configured descriptor.

    Raises
    ------
    UnprocessableEntity
        For a descriptor the library does not compute (naming the known ones).
    Conflict
        When a reindex is already queued or running, or a training job is (the reindex ends by
        queueing a training on the new vectors, and only one can be pending).
    """
    key = descriptor_key(request.descriptor if request is not None else None, settings)
    try:
        with begin_write(session):
            jobs = JobRepository(session)
            pending = jobs.pending(JobKind.REINDEX)
            if pending is not None:
                raise Conflict(
                    f"reindex job {pending.public_id} is already {pending.status}; follow it "
                    f"(GET /v1/jobs/{pending.public_id})"
                )
            train = jobs.pending_train()
            if train is not None:
                raise Conflict(
                    f"training job {train.public_id} is {train.status}; reindex once it ends "
                    f"(GET /v1/jobs/{train.public_id})"
                )
            n_clips = ClipRepository(session).count_ready_without(key)
            n_windows = ClipRepository(session).count_ready_without_windows(key, WINDOWS_KEY)
            job = enqueue_reindex(
                session, now=utcnow(), descriptor=key, max_attempts=settings.job_max_attempts
            )
            out = ReindexOut(job_id=job.public_id, descriptor=key, clips=n_clips, windows=n_windows)
    except IntegrityError as exc:  # another replica enqueued a reindex meanwhile
        raise Conflict("a reindex job is already queued or running; wait for it") from exc
    log.info("reindex job %s queued: %d clips to %s", out.job_id, out.clips, key)
    return out


def list_models(session: Session) -> list[ModelOut]:
    """Return every model, newest first."""
    with session.begin():
        return [ModelOut.model_validate(m) for m in ModelRepository(session).list()]


def active_model(session: Session) -> ModelOut:
    """Return the active model.

    Raises
    ------
    NotFound
        When no model is active yet (search is then Euclidean).
    """
    with session.begin():
        model = ModelRepository(session).active()
        if model is None:
            raise NotFound("no model is active yet: search uses the Euclidean metric")
        return ModelOut.model_validate(model)


def activate_model(session: Session, version: int) -> ModelOut:
    """Make model ``version`` the active one (rollback); search switches atomically.

    Raises
    ------
    NotFound
        When there is no such model.
    Conflict
        When the model is not ``ready`` (still training, or failed).
    """
    with begin_write(session):
        repo = ModelRepository(session)
        model = repo.get(version)
        if model is None:
            raise NotFound(f"no model version {version}")
        if model.status != ModelStatus.READY:
            raise Conflict(f"model {version} is {model.status}, only a ready model can be active")
        now = utcnow()
        if repo.activate(model, now=now, note="activated by an admin"):
            CatalogRepository(session).bump(now=now)
        session.flush()
        out = ModelOut.model_validate(model)
    log.info("model %d activated by an admin", version)
    return out


def job_out(job: Job, clip_public_id: str | None, model: Model | None) -> JobOut:
    """Build the API view of a job row."""
    return JobOut(
        id=job.public_id,
        kind=job.kind,  # type: ignore[arg-type]
        status=job.status,  # type: ignore[arg-type]
        attempts=job.attempts,
        error=job.last_error if job.status != JobStatus.DONE else None,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        progress=min(max(float(job.progress or 0.0), 0.0), 1.0),
        message=job.progress_message,
        clip_id=clip_public_id,
        model_version=model.version if model is not None else None,
        descriptor=(
            (job.payload or {}).get("descriptor")
            if job.kind == JobKind.REINDEX
            else (model.descriptor if model is not None else None)
        ),
        **_train_origin(job),
    )


def _train_origin(job: Job) -> dict[str, Any]:
    """Return the ``trigger`` and ``reason`` of a train job's payload (none for older jobs)."""
    payload = job.payload or {}
    trigger = payload.get("trigger") if job.kind == JobKind.TRAIN else None
    if trigger not in TRAIN_TRIGGERS:
        return {}
    reason = payload.get("reason")
    return {"trigger": trigger, "reason": reason if isinstance(reason, str) else None}


def get_job(session: Session, job_id: str) -> JobOut:
    """Return one job.

    Raises
    ------
    NotFound
        When there is no such job.
    """
    with session.begin():
        job = JobRepository(session).get_by_public_id(job_id)
        if job is None:
            raise NotFound(f"no job {shown(job_id)}")
        clip_pid = None
        if job.clip_id is not None:
            clip_pid = ClipRepository(session).public_ids_of([job.clip_id]).get(job.clip_id)
        model = None
        if job.kind == JobKind.TRAIN:
            model = ModelRepository(session).of_job(job.id)
        return job_out(job, clip_pid, model)
