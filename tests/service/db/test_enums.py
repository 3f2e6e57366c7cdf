"""The status and kind enums: the same strings in the schema, the API models and the database."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import get_args

import pytest
import sqlalchemy as sa

from service.api.schemas import ClipOut, JobOut, ModelOut
from service.core.db.enums import (
    CLIP_STATUSES,
    JOB_KINDS,
    JOB_STATUSES,
    MODEL_STATUSES,
    ClipStatus,
    JobKind,
    JobStatus,
    ModelStatus,
)
from service.core.db.models import Base, Clip
from service.core.db.repositories import ClipRepository

NOW = datetime(2026, 12, 17, 11, 0, tzinfo=UTC)


def test_the_values_are_the_stored_strings():
    assert CLIP_STATUSES == ("queued", "processing", "ready", "failed")
    assert JOB_KINDS == ("ingest", "train", "reindex")
    assert JOB_STATUSES == ("queued", "running", "done", "failed", "cancelled")
    assert MODEL_STATUSES == ("training", "ready", "failed")
    assert all(type(v) is str for v in CLIP_STATUSES + JOB_KINDS + JOB_STATUSES + MODEL_STATUSES)


@pytest.mark.parametrize(
    ("annotation", "values"),
    [
        (ClipOut.model_fields["status"].annotation, CLIP_STATUSES),
        (ModelOut.model_fields["status"].annotation, MODEL_STATUSES),
        (JobOut.model_fields["kind"].annotation, JOB_KINDS),
        (JobOut.model_fields["status"].annotation, JOB_STATUSES),
    ],
)
def test_the_api_models_list_the_same_values(annotation, values):
    assert get_args(annotation) == values


def test_the_check_constraints_hold_the_plain_values():
    checks = {
        (table.name, str(c.sqltext))
        for table in Base.metadata.tables.values()
        for c in table.constraints
        if isinstance(c, sa.CheckConstraint)
    }
    assert ("clip", "status IN ('queued', 'processing', 'ready', 'failed')") in checks
    assert ("job", "kind IN ('ingest', 'train', 'reindex')") in checks
    assert ("model", "status IN ('training', 'ready', 'failed')") in checks
    assert not any("Status" in sql or "Kind" in sql for _, sql in checks)


def test_a_member_is_stored_as_its_string_and_compares_equal_read_back(session_factory):
    with session_factory() as session, session.begin():
        clip = ClipRepository(session).add(
            name="a", format="bvh", sha256="a" * 64, size_bytes=1, label=None, now=NOW
        )
        clip.status = ClipStatus.READY
        clip_id = clip.id
    with session_factory() as session:
        stored = session.scalar(
            sa.select(sa.text("status")).select_from(Clip).where(Clip.id == clip_id)
        )
        assert type(stored) is str and stored == "ready"
        clip = session.get(Clip, clip_id)
        assert clip is not None and clip.status == ClipStatus.READY
        found = session.scalars(sa.select(Clip.id).where(Clip.status == ClipStatus.READY)).all()
        assert found == [clip_id]


def test_members_format_as_their_values():
    assert f"{JobStatus.CANCELLED}" == "cancelled" and str(JobKind.TRAIN) == "train"
    assert ModelStatus("ready") is ModelStatus.READY
