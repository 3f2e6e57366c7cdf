"""The status and kind vocabularies of clips, jobs and models, one ``StrEnum`` each.

The members are the very strings stored in the database (the ``CHECK`` constraints are built from
them) and returned by the HTTP API: a ``StrEnum`` member *is* a ``str`` equal to its value, so a
row read back (a plain ``str``) compares equal to the member, and SQLAlchemy and both drivers
bind a member as its text. Code names a status by its member (``ClipStatus.READY``), never by a
bare literal, so a typo is an ``AttributeError`` at import and not a silent mismatch.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = [
    "CLIP_STATUSES",
    "JOB_KINDS",
    "JOB_STATUSES",
    "MODEL_STATUSES",
    "PENDING_JOB_STATUSES",
    "ClipStatus",
    "LabelSource",
    "JobKind",
    "JobStatus",
    "ModelStatus",
]


class LabelSource(StrEnum):
    """How a clip's last label change was made through the API (``clip.label_source``)."""

    HUMAN = "human"
    ACCEPTED_SUGGESTION = "accepted_suggestion"


class ClipStatus(StrEnum):
    """Where a clip is in ingestion: queued -> processing -> ready or failed."""

    QUEUED = "queued"
    PROCESSING = "processing"
    READY = "ready"
    FAILED = "failed"


class JobKind(StrEnum):
    """What a job does: ingest one clip, train a model, or recompute every clip's vector."""

    INGEST = "ingest"
    TRAIN = "train"
    REINDEX = "reindex"


class JobStatus(StrEnum):
    """Where a job is in the queue: queued -> running -> done, failed or cancelled."""

    QUEUED = "queued"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    CANCELLED = "cancelled"


class ModelStatus(StrEnum):
    """Where a model is: training -> ready or failed."""

    TRAINING = "training"
    READY = "ready"
    FAILED = "failed"


# The values as plain strings, in declaration order (the CHECK constraints and the listing
# filters are built from these; a member's repr is not its value).
CLIP_STATUSES: tuple[str, ...] = tuple(s.value for s in ClipStatus)
JOB_KINDS: tuple[str, ...] = tuple(k.value for k in JobKind)
JOB_STATUSES: tuple[str, ...] = tuple(s.value for s in JobStatus)
MODEL_STATUSES: tuple[str, ...] = tuple(s.value for s in ModelStatus)
#: A job still to finish: at most one train and one reindex job are in one of these.
PENDING_JOB_STATUSES: tuple[str, ...] = (JobStatus.QUEUED.value, JobStatus.RUNNING.value)
