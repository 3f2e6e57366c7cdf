"""The tables of the service: clips, their features and vectors, jobs, models, the catalog.

All timestamps are timezone-aware UTC (:class:`~service.core.db.base.UTCDateTime`). Statuses are
short strings guarded by CHECK constraints, so the schema reads the same on SQLite and Postgres.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    func,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from service.core.db.base import Base, new_public_id, utcnow
from service.core.db.enums import (
    CLIP_STATUSES,
    JOB_KINDS,
    JOB_STATUSES,
    MODEL_STATUSES,
    ClipStatus,
    JobStatus,
    ModelStatus,
)

__all__ = [
    "CatalogState",
    "Clip",
    "FeedbackPair",
    "ClipFeatures",
    "ClipVector",
    "ClipWindow",
    "ClipWindowSet",
    "Job",
    "Model",
]


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


def _new_clip_id() -> str:
    return new_public_id("c")


def _new_job_id() -> str:
    return new_public_id("j")


def _new_feedback_id() -> str:
    return new_public_id("f")


class Clip(Base):
    """One uploaded motion file and what ingestion learned about it.

    ``sha256`` is the content hash of the uploaded bytes, which are the blob of that name; an
    AMC clip also names the blob of its ASF skeleton in ``skeleton_sha256``. ``skeleton`` holds
    ``{"source_joints": int, "mapped": {canonical name: source joint}}`` once the clip is ready.
    A deleted clip keeps its row with ``deleted_at`` set and leaves every listing and search; the
    same bytes may then be uploaded again as a new clip (the hash is unique among live clips).
    ``label_changed_at`` is when the clip last entered, left or changed the labeled training set
    (relabeled, became ready with a label, deleted with one): what the auto-retrain policy
    compares with a model's ``snapshot_at``. ``label_source`` (``human`` or
    ``accepted_suggestion``), ``labeled_by`` and ``labeled_at`` record the last label change made
    through the API (null: not recorded, e.g. a label given at upload).
    """

    __tablename__ = "clip"
    __table_args__ = (
        CheckConstraint(_in("status", CLIP_STATUSES), name="status"),
        Index(
            "uq_clip_sha256_live",
            "sha256",
            unique=True,
            sqlite_where=text("deleted_at IS NULL"),
            postgresql_where=text("deleted_at IS NULL"),
        ),
        Index("ix_clip_status_label", "status", "label"),
        Index("ix_clip_label_changed_at", "label_changed_at"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    public_id: Mapped[str] = mapped_column(String(32), unique=True, default=_new_clip_id)
    name: Mapped[str] = mapped_column(String(255))
    label: Mapped[str | None] = mapped_column(String(255))
    format: Mapped[str] = mapped_column(String(16))
    sha256: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(Integer)
    skeleton_sha256: Mapped[str | None] = mapped_column(String(64))
    status: Mapped[str] = mapped_column(
        String(16), default=ClipStatus.QUEUED.value, server_default=ClipStatus.QUEUED.value
    )
    error: Mapped[str | None] = mapped_column(Text)
    frames: Mapped[int | None] = mapped_column(Integer)
    fps: Mapped[float | None] = mapped_column(Float)
    duration_s: Mapped[float | None] = mapped_column(Float)
    skeleton: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())
    updated_at: Mapped[datetime] = mapped_column(
        default=utcnow, onupdate=utcnow, server_default=func.now()
    )
    deleted_at: Mapped[datetime | None]
    label_changed_at: Mapped[datetime | None]
    label_source: Mapped[str | None] = mapped_column(String(32))
    labeled_by: Mapped[str | None] = mapped_column(String(255))
    labeled_at: Mapped[datetime | None]

    features: Mapped[ClipFeatures | None] = relationship(
        back_populates="clip", cascade="all, delete-orphan", passive_deletes=True
    )
    vectors: Mapped[list[ClipVector]] = relationship(
        back_populates="clip", cascade="all, delete-orphan", passive_deletes=True
    )

    @property
    def is_deleted(self) -> bool:
        """Whether the clip was deleted."""
        return self.deleted_at is not None

    def __repr__(self) -> str:
        return f"Clip({self.public_id!r}, name={self.name!r}, status={self.status!r})"


class ClipFeatures(Base):
    """What search and training need of a ready clip besides its descriptor vectors.

    ``sketch`` holds the per-feature quantiles of the clip's raw GPD, ``(n_levels, 1683)``
    little-endian float32 in C order (see ARCHITECTURE.md, "Per-clip features"); it does not
    depend on the descriptor. The descriptor vectors live in :class:`ClipVector`, one row per
    descriptor. One row per clip: ingesting a clip again replaces it.
    """

    __tablename__ = "clip_features"

    clip_id: Mapped[int] = mapped_column(
        ForeignKey("clip.id", ondelete="CASCADE"), primary_key=True
    )
    sketch: Mapped[bytes] = mapped_column(LargeBinary)
    n_levels: Mapped[int] = mapped_column(Integer)
    n_features: Mapped[int] = mapped_column(Integer)
    n_frames_used: Mapped[int] = mapped_column(Integer)
    body_size_m: Mapped[float] = mapped_column(Float)
    config_version: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())

    clip: Mapped[Clip] = relationship(back_populates="features")

    def sketch_array(self) -> np.ndarray:
        """Return the frame sketch.

        Returns
        -------
        ndarray of shape (n_levels, n_features)
            float32 per-feature quantiles of the raw GPD, level 0 the minimum.
        """
        flat = np.frombuffer(self.sketch, dtype="<f4").astype(np.float32)
        return flat.reshape(self.n_levels, self.n_features)


class ClipVector(Base):
    """One clip's raw vector under one descriptor (``"vgpd@1"``, ``"motion@1"``…).

    A clip holds one row per descriptor it was computed for, so the vectors of the old and the
    new descriptor live side by side while a reindex runs (the searches keep using the old
    ones). ``vector`` is ``n_features`` little-endian float64; ``descriptor`` is the descriptor's
    key, ``name@version``. Every ingested clip also holds its ``vgpd@1`` vector (extraction
    computes VGPD whatever the descriptor), so a model trained on VGPD can always be activated
    again.
    """

    __tablename__ = "clip_vector"
    __table_args__ = (Index("ix_clip_vector_descriptor", "descriptor", "clip_id"),)

    clip_id: Mapped[int] = mapped_column(
        ForeignKey("clip.id", ondelete="CASCADE"), primary_key=True
    )
    descriptor: Mapped[str] = mapped_column(String(64), primary_key=True)
    vector: Mapped[bytes] = mapped_column(LargeBinary)
    n_features: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())

    clip: Mapped[Clip] = relationship(back_populates="vectors")

    def array(self) -> np.ndarray:
        """Return the raw vector.

        Returns
        -------
        ndarray of shape (n_features,)
            float64 copy of the stored vector.
        """
        return np.frombuffer(self.vector, dtype="<f8").astype(np.float64)


class ClipWindowSet(Base):
    """One clip's time windows under one descriptor: where the raw window vectors are stored.

    The vectors (``n_windows`` x ``n_features`` little-endian float32, C order, as one ``.npy``
    file) are a blob of the blob store named ``sha256`` (content-addressed like the uploads, so
    the collector keeps it while a live clip names it); ``sha256`` is NULL when the clip has no
    window (shorter than the shortest window). The windows' times are the :class:`ClipWindow`
    rows of the same clip and descriptor, ``position`` 0 to ``n_windows - 1`` in the order of
    the vectors. ``windows`` names the library's window layout (``WindowSpec``) that made them:
    a set made under another layout is computed again by a reindex. One row per clip and
    descriptor: computing a clip's windows again replaces it and its rows.
    """

    __tablename__ = "clip_window_set"
    __table_args__ = (Index("ix_clip_window_set_descriptor", "descriptor", "clip_id"),)

    clip_id: Mapped[int] = mapped_column(
        ForeignKey("clip.id", ondelete="CASCADE"), primary_key=True
    )
    descriptor: Mapped[str] = mapped_column(String(64), primary_key=True)
    windows: Mapped[str] = mapped_column(String(64))
    sha256: Mapped[str | None] = mapped_column(String(64), index=True)
    n_windows: Mapped[int] = mapped_column(Integer)
    n_features: Mapped[int] = mapped_column(Integer)
    size_bytes: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())


class ClipWindow(Base):
    """One time window of a clip under one descriptor: its range and its scale, in seconds.

    ``start_s`` and ``end_s`` are seconds from the clip's first frame (``end_s`` exclusive),
    ``scale_s`` the nominal length of the window family it belongs to. Its vector is row
    ``position`` of the set's blob (:class:`ClipWindowSet`).
    """

    __tablename__ = "clip_window"

    clip_id: Mapped[int] = mapped_column(
        ForeignKey("clip.id", ondelete="CASCADE"), primary_key=True
    )
    descriptor: Mapped[str] = mapped_column(String(64), primary_key=True)
    position: Mapped[int] = mapped_column(Integer, primary_key=True)
    start_s: Mapped[float] = mapped_column(Float)
    end_s: Mapped[float] = mapped_column(Float)
    scale_s: Mapped[float] = mapped_column(Float)


class Job(Base):
    """One unit of background work, claimed by a worker under a lease (STYLE.md sec. 7).

    At most one training job, and at most one reindex job, is queued or running at any time
    (partial unique indexes), so two API replicas cannot both accept a retrain or a reindex.

    ``batch_id`` names the request that queued the job (every clip of one zip shares it) and
    ``batch_rank`` orders the claim fairly across requests: a request's jobs get consecutive
    ranks starting at the lowest rank still waiting, and the claim takes the lowest rank first,
    so requests are served round-robin whatever their size (see
    :meth:`~service.core.db.repositories.JobRepository.next_rank`).
    """

    __tablename__ = "job"
    __table_args__ = (
        CheckConstraint(_in("kind", JOB_KINDS), name="kind"),
        CheckConstraint(_in("status", JOB_STATUSES), name="status"),
        CheckConstraint("progress >= 0 AND progress <= 1", name="progress"),
        Index("ix_job_claim", "status", "run_after", "id"),
        Index("ix_job_fair_claim", "status", "batch_rank", "run_after", "id"),
        Index(
            "uq_job_one_pending_train",
            "kind",
            unique=True,
            sqlite_where=text("kind = 'train' AND status IN ('queued', 'running')"),
            postgresql_where=text("kind = 'train' AND status IN ('queued', 'running')"),
        ),
        Index(
            "uq_job_one_pending_reindex",
            "kind",
            unique=True,
            sqlite_where=text("kind = 'reindex' AND status IN ('queued', 'running')"),
            postgresql_where=text("kind = 'reindex' AND status IN ('queued', 'running')"),
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    public_id: Mapped[str] = mapped_column(String(32), unique=True, default=_new_job_id)
    kind: Mapped[str] = mapped_column(String(16))
    payload: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    status: Mapped[str] = mapped_column(
        String(16), default=JobStatus.QUEUED.value, server_default=JobStatus.QUEUED.value
    )
    attempts: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    max_attempts: Mapped[int] = mapped_column(Integer, default=3, server_default="3")
    run_after: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())
    lease_until: Mapped[datetime | None]
    worker_id: Mapped[str | None] = mapped_column(String(128))
    last_error: Mapped[str | None] = mapped_column(Text)
    progress: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    progress_message: Mapped[str | None] = mapped_column(Text)
    clip_id: Mapped[int | None] = mapped_column(
        ForeignKey("clip.id", ondelete="SET NULL"), index=True
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())
    started_at: Mapped[datetime | None]
    finished_at: Mapped[datetime | None]
    batch_id: Mapped[str | None] = mapped_column(String(32))
    batch_rank: Mapped[int] = mapped_column(Integer, default=0, server_default="0")

    def __repr__(self) -> str:
        return f"Job({self.public_id!r}, kind={self.kind!r}, status={self.status!r})"


class Model(Base):
    """One trained metric: its parameters, validation scores and the file holding W.

    ``version`` counts from 1. At most one model is active (a partial unique index on
    ``active``). ``activation_note`` says why the train job did or did not activate it.
    ``descriptor`` is the key of the descriptor it was trained on (``"vgpd@1"``…): search under
    the model reads only the clips' vectors of that descriptor. ``report`` is what the train job
    measured (the configuration fitted, label counts, the paired validation comparison with the
    active model and Euclidean, the activation verdict; API.md ``ModelReport``), NULL for a model
    trained before it was recorded. ``snapshot_at`` is when its training read the clips (until
    then, when it was queued) and ``snapshot_clips`` how many live ready clips there were then:
    the auto-retrain policy measures label changes and growth from there.
    """

    __tablename__ = "model"
    __table_args__ = (
        CheckConstraint(_in("status", MODEL_STATUSES), name="status"),
        CheckConstraint("version >= 1", name="version_positive"),
        Index(
            "uq_model_one_active",
            "active",
            unique=True,
            sqlite_where=text("active"),
            postgresql_where=text("active"),
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    version: Mapped[int] = mapped_column(Integer, unique=True)
    status: Mapped[str] = mapped_column(
        String(16), default=ModelStatus.TRAINING.value, server_default=ModelStatus.TRAINING.value
    )
    active: Mapped[bool] = mapped_column(Boolean, default=False, server_default=text("false"))
    descriptor: Mapped[str] = mapped_column(String(64))
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    report: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    n_labeled: Mapped[int | None] = mapped_column(Integer)
    n_unlabeled: Mapped[int | None] = mapped_column(Integer)
    n_classes: Mapped[int | None] = mapped_column(Integer)
    error: Mapped[str | None] = mapped_column(Text)
    activation_note: Mapped[str | None] = mapped_column(Text)
    file_path: Mapped[str | None] = mapped_column(String(1024))
    job_id: Mapped[int | None] = mapped_column(ForeignKey("job.id", ondelete="SET NULL"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())
    finished_at: Mapped[datetime | None]
    activated_at: Mapped[datetime | None]
    snapshot_at: Mapped[datetime | None]
    snapshot_clips: Mapped[int | None] = mapped_column(Integer)

    def __repr__(self) -> str:
        return f"Model(version={self.version}, status={self.status!r}, active={self.active})"


class CatalogState(Base):
    """The single-row counter of changes that affect search.

    It increments when a clip becomes ready, is deleted or relabeled, when the active model
    changes and when the Euclidean descriptor changes, in the same transaction as the change, so
    API replicas rebuild their index when the number they hold differs.

    ``descriptor`` is the descriptor of the Euclidean search while no model is active: pinned by
    the first ingest to the configured one, moved only by the end of a reindex (so searches keep
    answering from the old vectors until every clip has the new ones). None: the configured
    descriptor.

    ``installation_id`` names the installation the database belongs to; the data folder holds the
    same id in its ``installation_id`` file (see :mod:`service.core.installation`).
    """

    __tablename__ = "catalog_state"
    __table_args__ = (CheckConstraint("id = 1", name="single_row"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, default=1)
    version: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    descriptor: Mapped[str | None] = mapped_column(String(64))
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())
    installation_id: Mapped[str | None] = mapped_column(String(64))


class FeedbackPair(Base):
    """One relevance judgement on a search answer: a must-link or cannot-link pair of clips.

    The pair is unordered and stored normalised, ``clip_lo_id < clip_hi_id``, and unique: a newer
    judgement of the same two clips replaces the older one (API.md, "Feedback"). ``relevant``
    True is a must-link pair (the hit is relevant to the query), False a cannot-link pair.
    ``query_clip_id`` is the one of the two that was the query; ``model_version`` the model of the
    answer judged (None for a Euclidean answer without a model); ``principal`` who judged
    (:func:`service.api.auth.principal_of`). Deleting a clip removes its pairs; a train job uses
    the pairs whose two clips are in its snapshot (METHOD.md sec 5.7).
    """

    __tablename__ = "feedback_pair"
    __table_args__ = (
        CheckConstraint("clip_lo_id < clip_hi_id", name="ordered"),
        CheckConstraint(
            "query_clip_id = clip_lo_id OR query_clip_id = clip_hi_id", name="query_in_pair"
        ),
        Index("uq_feedback_pair", "clip_lo_id", "clip_hi_id", unique=True),
        Index("ix_feedback_pair_hi", "clip_hi_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    public_id: Mapped[str] = mapped_column(String(32), unique=True, default=_new_feedback_id)
    clip_lo_id: Mapped[int] = mapped_column(ForeignKey("clip.id", ondelete="CASCADE"))
    clip_hi_id: Mapped[int] = mapped_column(ForeignKey("clip.id", ondelete="CASCADE"))
    query_clip_id: Mapped[int] = mapped_column(Integer)
    relevant: Mapped[bool] = mapped_column(Boolean)
    model_version: Mapped[int | None] = mapped_column(Integer)
    principal: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, server_default=func.now())

    def __repr__(self) -> str:
        kind = "must_link" if self.relevant else "cannot_link"
        return f"FeedbackPair({self.public_id!r}, {self.clip_lo_id}-{self.clip_hi_id}, {kind})"
