"""The train job uses the stored feedback pairs whose clips are in its snapshot (METHOD.md 5.7)."""

from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa

from service.core.db.base import utcnow
from service.core.db.feedback import FeedbackRepository
from service.core.db.models import Clip
from service.core.db.repositories import ClipRepository
from tests.worker.test_train import (  # noqa: F401  (library, ready_library: fixtures)
    _job,
    _model,
    _retrain,
    _work,
    library,
    ready_library,
)
from worker.jobs.train import training_fingerprint


def _clip_ids(session_factory) -> list[int]:
    with session_factory() as s:
        return list(s.scalars(sa.select(Clip.id).order_by(Clip.id)))


def _judge(session_factory, pairs) -> None:
    with session_factory() as s, s.begin():
        repo = FeedbackRepository(s)
        for query, hit, relevant in pairs:
            repo.record(
                query_clip_id=query,
                clip_id=hit,
                relevant=relevant,
                model_version=None,
                principal="test",
                now=utcnow(),
            )


def _outside_clips(session_factory) -> tuple[int, int]:
    """A clip that is not ready and a ready clip deleted after it was judged."""
    now = utcnow()
    with session_factory() as s, s.begin():
        clips = ClipRepository(s)
        queued = clips.add(name="q", format="bvh", sha256="a" * 64, size_bytes=1, now=now)
        gone = clips.add(name="g", format="bvh", sha256="b" * 64, size_bytes=1, now=now)
        clips.mark_ready(gone, frames=40, fps=30.0, duration_s=1.0, skeleton={}, now=now)
        return queued.id, gone.id


@pytest.mark.usefixtures("ready_library")
def test_stored_pairs_train_the_model_and_pairs_outside_the_snapshot_are_skipped(
    settings, session_factory
):
    ids = _clip_ids(session_factory)
    queued, gone = _outside_clips(session_factory)
    _judge(
        session_factory,
        [
            (ids[0], ids[4], True),
            (ids[1], ids[5], True),
            (ids[0], ids[1], False),
            (ids[2], queued, True),  # not ready: not in the snapshot
            (ids[3], gone, False),  # deleted below, behind the API's back (a race)
        ],
    )
    with session_factory() as s, s.begin():
        ClipRepository(s).soft_delete(s.get(Clip, gone), now=utcnow())
    job_id, version = _retrain(session_factory)
    _work(settings, session_factory)
    job, model = _job(session_factory, job_id), _model(session_factory, version)
    assert job.status == "done", job.last_error
    assert model.status == "ready", model.error
    assert model.report["feedback"] == {
        "n_must_link": 2,
        "n_cannot_link": 1,
        "n_skipped": 2,
        "weight": settings.feedback_weight,
    }
    assert model.params["feedback_weight"] == settings.feedback_weight
    applied = model.report["fitted"]["applied"]
    assert (applied["n_must_link"], applied["n_cannot_link"]) == (2, 1)
    assert model.metrics["feedback"]["n_must_link"] == 2
    assert "2 must-link and 1 cannot-link pairs" in job.progress_message
    assert "2 skipped" in job.progress_message


@pytest.mark.usefixtures("ready_library")
def test_the_weight_of_a_retrain_overrides_the_setting_and_zero_ignores_the_pairs(
    settings, session_factory
):
    ids = _clip_ids(session_factory)
    _judge(session_factory, [(ids[0], ids[4], True), (ids[0], ids[1], False)])
    _, version = _retrain(session_factory, params={"feedback_weight": 0.0})
    _work(settings, session_factory)
    model = _model(session_factory, version)
    assert model.status == "ready", model.error
    assert model.report["feedback"]["weight"] == 0.0
    assert model.report["fitted"]["applied"]["n_must_link"] == 0
    no_feedback = model.report["training_set"]["sha256"]
    _, again = _retrain(session_factory, params={"feedback_weight": 5.0})
    _work(settings, session_factory)
    weighted = _model(session_factory, again)
    assert weighted.report["feedback"]["weight"] == 5.0
    assert weighted.report["fitted"]["applied"]["n_must_link"] == 1
    # the clips are the same, the feedback is not: another training set
    assert weighted.report["training_set"]["sha256"] != no_feedback


@pytest.mark.usefixtures("ready_library")
def test_a_training_without_pairs_keeps_the_fingerprint_and_params_of_before(
    settings, session_factory
):
    job_id, version = _retrain(session_factory)
    _work(settings, session_factory)
    model = _model(session_factory, version)
    assert model.status == "ready", model.error
    assert "feedback_weight" not in model.params
    assert model.report["feedback"] == {
        "n_must_link": 0,
        "n_cannot_link": 0,
        "n_skipped": 0,
        "weight": 0.0,
    }
    with session_factory() as s:
        clips = ClipRepository(s).ready_clips(descriptor="vgpd@1")
    assert model.report["training_set"]["sha256"] == training_fingerprint(clips)
    assert np.isfinite(model.metrics["validation"]["r_precision"])
