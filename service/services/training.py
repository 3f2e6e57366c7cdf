"""Use cases of models, training and jobs.

``POST /v1/admin/retrain`` inserts, in one transaction, the ``training`` model row (so the answer
can name the version it will write) and the ``train`` job whose payload names that version, the
params and the activation mode; the worker's train handler does the rest. A partial unique index
keeps at most one train job queued or running, so two replicas cannot both accept a retrain.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from service.db.base import utcnow
from service.db.models import Clip, Job, Model
from service.db.queue import (
    MIN_CLIPS_PER_CLASS,
    begin_write,
    enqueue_reindex,
    enqueue_training,
    training_shortfall,
)
from service.db.repositories import (
    CatalogRepository,
    ClipRepository,
    JobRepository,
    ModelRepository,
)
from service.errors import Conflict, NotFound, UnprocessableEntity
from service.inputs import shown
from service.schemas import JobOut, ModelOut, ReindexIn, ReindexOut, RetrainIn, RetrainOut
from service.settings import Settings

__all__ = [
    "MAX_ITER",
    "MIN_CLIPS_PER_CLASS",
    "MIN_TOL",
    "PARAM_RULES",
    "activate_model",
    "active_model",
    "get_job",
    "job_out",
    "list_models",
    "descriptor_key",
    "request_reindex",
    "request_retrain",
    "validate_params",
]

log = logging.getLogger(__name__)


_FEATURES = 1683
_NORMS = ("global_robust", "theoretical", "none")

MAX_ITER = 1000
"""Largest ``max_iter`` a retrain accepts: beyond it a fit only burns the training lane."""
MIN_TOL = 1e-12
"""Smallest ``tol`` a retrain accepts: below it the stopping test cannot pass in float64, so
every fit would run to ``max_iter``."""

# name -> (kind, low, high) for numbers, or ("enum", choices) for strings.
PARAM_RULES: dict[str, tuple[Any, ...]] = {
    "n_components": ("int", 1, _FEATURES - 1, True),
    "beta_s": ("float", 0.0, 1e3, False),
    "beta_g": ("float", 0.0, 1e3, False),
    "beta_sr": ("float", 0.0, 1e3, False),
    "ridge": ("float", 0.0, 10.0, False),
    "rho_g": ("float", 0.0, 1.0, False),
    "rho_s": ("float", 0.0, 1.0, False),
    "max_iter": ("int", 1, MAX_ITER, False),
    "tol": ("float", MIN_TOL, 1.0, False),
    "norm": ("enum", _NORMS),
    "residuals": ("enum", ("debiased", "paper")),
    "term_scaling": ("enum", ("mean", "sum")),
    "positive": ("bool",),
    "sr_dictionary": ("enum", ("unlabeled", "all")),
    "sr_exclude_group_atoms": ("bool",),
    "nullspace_first": ("bool",),
    "init": ("enum", ("zero", "ratio_trace")),
}
"""Learner parameters a retrain accepts, with their types and ranges (exclusive lower bound
for positive floats such as ``ridge``, the γ of METHOD.md sec 7.3; ``max_iter`` and ``tol`` are
bounded so that one request cannot hold the training lane for hours)."""

_POSITIVE = {"ridge", "rho_g", "rho_s"}
_NOT_PARAMS = {"progress"}  # learner arguments a client cannot set


def _known_names() -> set[str]:
    names = set(PARAM_RULES)
    try:  # the learner's own parameter names, when the library provides it
        from kinemetric.learn import SemiSupervisedTraceRatio
    except ImportError:
        return names
    return (names | set(SemiSupervisedTraceRatio().get_params())) - _NOT_PARAMS


def validate_params(params: Mapping[str, Any] | None) -> dict[str, Any]:
    """Check training parameters by name, type and range.

    Parameters
    ----------
    params : mapping or None
        As sent in ``POST /v1/admin/retrain``.

    Returns
    -------
    dict
        The parameters, numbers normalised (``1.0`` for an int-valued float is kept as float).

    Raises
    ------
    UnprocessableEntity
        Naming the parameter and the value it got.
    """
    if not params:
        return {}
    known = _known_names()
    out: dict[str, Any] = {}
    for name, value in params.items():
        if name not in known:
            raise UnprocessableEntity(
                f"unknown training parameter {name!r}; known: {', '.join(sorted(known))}"
            )
        rule = PARAM_RULES.get(name)
        if rule is None:  # a learner parameter without a rule here: plain scalars only
            if value is not None and not isinstance(value, str | int | float | bool):
                raise UnprocessableEntity(f"params.{name} must be a number, string or boolean")
            out[name] = value
            continue
        kind = rule[0]
        if kind == "enum":
            if value not in rule[1]:
                raise UnprocessableEntity(
                    f"params.{name}={value!r} is not one of {', '.join(rule[1])}"
                )
        elif kind == "bool":
            if not isinstance(value, bool):
                raise UnprocessableEntity(f"params.{name}={value!r} must be true or false")
        else:
            _, low, high, nullable = rule
            if value is None and nullable:
                out[name] = None
                continue
            is_number = isinstance(value, int | float) and not isinstance(value, bool)
            if kind == "int" and not (isinstance(value, int) and not isinstance(value, bool)):
                raise UnprocessableEntity(f"params.{name}={value!r} must be an integer")
            if not is_number or not math.isfinite(value):
                raise UnprocessableEntity(f"params.{name}={value!r} must be a finite number")
            low_ok = value > low if name in _POSITIVE else value >= low
            if not low_ok or value > high:
                bound = f"> {low}" if name in _POSITIVE else f">= {low}"
                raise UnprocessableEntity(
                    f"params.{name}={value!r} is out of range (must be {bound} and <= {high})"
                )
        out[name] = value
    return out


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
        Bad params, or too few labeled clips (the message says how many are needed).
    Conflict
        When a training job is already queued or running.
    """
    params = validate_params(request.params)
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
            reindex = jobs.pending("reindex")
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
            pending = jobs.pending("reindex")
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
            job = enqueue_reindex(
                session, now=utcnow(), descriptor=key, max_attempts=settings.job_max_attempts
            )
            out = ReindexOut(job_id=job.public_id, descriptor=key, clips=n_clips)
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
        if model.status != "ready":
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
        error=job.last_error if job.status != "done" else None,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        progress=min(max(float(job.progress or 0.0), 0.0), 1.0),
        message=job.progress_message,
        clip_id=clip_public_id,
        model_version=model.version if model is not None else None,
        descriptor=(
            (job.payload or {}).get("descriptor")
            if job.kind == "reindex"
            else (model.descriptor if model is not None else None)
        ),
    )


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
            clip_pid = session.scalar(select(Clip.public_id).where(Clip.id == job.clip_id))
        model = None
        if job.kind == "train":
            model = session.scalars(select(Model).where(Model.job_id == job.id)).first()
        return job_out(job, clip_pid, model)
