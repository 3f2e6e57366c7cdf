"""The auto-retrain policy: when the worker queues a training by itself, and when it does not."""

from __future__ import annotations

import logging
import threading
from datetime import timedelta

import numpy as np
import pytest
import sqlalchemy as sa
from pydantic import ValidationError

from kinemetric import synth
from kinemetric.pipeline import extract_features
from service.api.services.job_listing import list_jobs
from service.core.db.base import utcnow
from service.core.db.models import Clip, Job, Model
from service.core.db.queue import JobRepository, enqueue_training
from service.core.db.repositories import ClipRepository, ModelRepository
from service.core.settings import Settings
from tests.harness import FrozenClock, wait_for
from tests.worker.test_train import _add_ready_clips
from worker import loop
from worker.jobs.train import TrainHandler
from worker.loop import Worker
from worker.retrain_policy import SNAPSHOT_MARGIN_S, check_retrain_policy

DEBOUNCE_S = 600.0
KINDS = ("walk", "jump", "wave", "squat")


@pytest.fixture
def clock() -> FrozenClock:
    # Just ahead of the real time: a column stamped by ``onupdate`` (the real time) is older than
    # anything the tests write with this clock.
    return FrozenClock(utcnow() + timedelta(seconds=60))


@pytest.fixture
def policy(settings: Settings) -> Settings:
    return settings.model_copy(
        update={
            "auto_retrain": True,
            "auto_retrain_debounce_s": DEBOUNCE_S,
            "auto_retrain_check_s": 60.0,
            "descriptor": "vgpd@1",
            "train_min_labeled": 4,
        }
    )


def _add_clips(session_factory, n, *, now, labels=(), start=None):
    """Add ``n`` ready clips with tiny vgpd@1 vectors; the first ``len(labels)`` get labels."""
    with session_factory() as s, s.begin():
        repo = ClipRepository(s)
        first = start if start is not None else repo.count_ready()
        ids = []
        for i in range(first, first + n):
            label = labels[i - first] if i - first < len(labels) else None
            uploaded = now - timedelta(seconds=1)  # it becomes ready later than it was uploaded
            clip = repo.add(
                name=f"c{i}",
                format="bvh",
                sha256=f"{i:064x}",
                size_bytes=1,
                label=label,
                now=uploaded,
            )
            repo.upsert_features(
                clip.id,
                vgpd=np.full(3, float(i)),
                sketch=np.zeros((2, 3)),
                n_frames_used=10,
                body_size_m=1.7,
                config_version="fc-test",
                now=now,
            )
            repo.mark_ready(clip, frames=10, fps=30.0, duration_s=0.3, skeleton={}, now=now)
            ids.append(clip.id)
        return ids


def _relabel(session_factory, clip_ids, label, *, now):
    with session_factory() as s, s.begin():
        repo = ClipRepository(s)
        for clip_id in clip_ids:
            repo.update(repo.get(clip_id), now=now, label=label)


def _labeled_library(session_factory, now):
    """20 ready clips, 8 of them labeled in two classes (enough with ``train_min_labeled=4``)."""
    return _add_clips(session_factory, 20, now=now, labels=["walk", "jump"] * 4)


def _finish(session_factory, version, *, now, status="ready", active=False):
    """End model ``version`` and its job as a training would, without fitting (fast)."""
    with session_factory() as s, s.begin():
        models = ModelRepository(s)
        model = models.get(version)
        models.record_snapshot(version, at=now, n_clips=ClipRepository(s).count_ready())
        if status == "ready":
            models.mark_ready(
                model,
                params={},
                metrics={},
                n_labeled=0,
                n_unlabeled=0,
                n_classes=0,
                file_path="",
                now=now,
            )
            if active:
                models.activate(model, now=now)
        else:
            models.mark_failed(model, "boom", now=now)
        s.execute(sa.update(Job).where(Job.id == model.job_id).values(status="done"))


def _trained_model(session_factory, now, *, active=True) -> int:
    """An admin-queued model 1 trained on the library as it is at ``now``."""
    with session_factory() as s, s.begin():
        _, model = enqueue_training(s, now=now, descriptor="vgpd@1")
        version = model.version
    _finish(session_factory, version, now=now, active=active)
    return version


def _pending_train_jobs(session_factory) -> list[Job]:
    with session_factory() as s:
        stmt = sa.select(Job).where(Job.kind == "train", Job.status.in_(("queued", "running")))
        return list(s.scalars(stmt))


def test_policy_is_off_by_default_and_queues_nothing(settings, session_factory, clock):
    assert Settings().auto_retrain is False
    _labeled_library(session_factory, clock() - timedelta(seconds=2 * DEBOUNCE_S))
    decision = check_retrain_policy(session_factory, settings, now=clock())
    assert decision.outcome == "off"
    worker = Worker(settings, session_factory, "w1", handlers={}, clock=clock)
    assert worker.check_retrain_policy() is None
    worker.run_once()
    assert _pending_train_jobs(session_factory) == []


def test_only_workers_that_claim_training_look_at_the_policy(policy, session_factory):
    assert Worker(policy, session_factory, "w", handlers={}).applies_retrain_policy
    assert Worker(
        policy, session_factory, "w", handlers={}, kinds=("train",)
    ).applies_retrain_policy
    ingest_only = Worker(policy, session_factory, "w", handlers={}, kinds=("ingest", "reindex"))
    assert not ingest_only.applies_retrain_policy
    assert ingest_only.check_retrain_policy() is None


def test_the_first_model_waits_for_enough_labels_and_a_quiet_library(
    policy, session_factory, clock
):
    t0 = clock()
    _add_clips(session_factory, 5, now=t0, labels=["walk", "walk", "jump"])
    decision = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S + 1))
    assert decision.outcome == "too_few_labels"
    assert "need at least 4 labeled ready clips" in decision.reason

    _add_clips(session_factory, 1, now=clock(), labels=["jump"])  # 4 labels in 2 classes
    decision = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S - 1))
    assert decision.outcome == "debounce"
    assert f"KINEMETRIC_AUTO_RETRAIN_DEBOUNCE_S={DEBOUNCE_S:g}" in decision.reason
    assert _pending_train_jobs(session_factory) == []

    decision = check_retrain_policy(session_factory, policy, now=clock.advance(1))
    assert decision.outcome == "queued"
    assert decision.reason == "auto: no model yet; 4 labeled clips in 2 labels"
    assert decision.model_version == 1
    [job] = _pending_train_jobs(session_factory)
    assert job.public_id == decision.job_id
    assert job.payload["trigger"] == "auto" and job.payload["activate"] == "auto"
    assert job.payload["params"] == {}


def test_auto_min_labeled_raises_the_floor(policy, session_factory, clock):
    _labeled_library(session_factory, clock())
    stricter = policy.model_copy(update={"auto_retrain_min_labeled": 10})
    decision = check_retrain_policy(session_factory, stricter, now=clock.advance(DEBOUNCE_S))
    assert decision.outcome == "too_few_labels"
    assert "need at least 10 labeled ready clips" in decision.reason
    assert check_retrain_policy(session_factory, policy, now=clock()).outcome == "queued"


def test_label_changes_since_the_model_queue_a_retrain_after_the_debounce(
    policy, session_factory, clock
):
    ids = _labeled_library(session_factory, clock())
    version = _trained_model(session_factory, clock.advance(10))
    decision = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S))
    assert decision.outcome == "up_to_date"
    assert "0 labels changed" in decision.reason and "20 -> 20" in decision.reason

    _relabel(session_factory, ids[10:12], "wave", now=clock.advance(60))
    _relabel(session_factory, ids[12:13], "wave", now=clock.advance(60))  # still labeling
    stricter = policy.model_copy(update={"auto_retrain_min_label_changes": 4})
    assert check_retrain_policy(session_factory, stricter, now=clock()).outcome == "up_to_date"
    decision = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S / 2))
    assert decision.outcome == "debounce"  # the last change is 300 s old

    decision = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S / 2))
    assert decision.outcome == "queued"
    assert decision.reason == f"auto: 3 labels changed since model {version}"
    with session_factory() as s:
        [out] = [j for j in list_jobs(s, kind="train") if j.id == decision.job_id]
    assert (out.trigger, out.reason, out.message) == ("auto", decision.reason, decision.reason)
    assert out.model_version == version + 1


def test_feedback_judged_since_the_model_queues_a_retrain_after_the_debounce(
    policy, session_factory, clock
):
    from service.core.db.feedback import FeedbackRepository

    ids = _labeled_library(session_factory, clock())
    version = _trained_model(session_factory, clock.advance(10))

    def judge(pairs, now):
        with session_factory() as s, s.begin():
            for query, hit, relevant in pairs:
                FeedbackRepository(s).record(
                    query_clip_id=query,
                    clip_id=hit,
                    relevant=relevant,
                    model_version=version,
                    principal="test",
                    now=now,
                )

    judge([(ids[0], ids[2], True)], clock.advance(60))
    stricter = policy.model_copy(update={"auto_retrain_min_label_changes": 2})
    decision = check_retrain_policy(session_factory, stricter, now=clock.advance(DEBOUNCE_S))
    assert decision.outcome == "up_to_date"  # 1 judgement, 2 needed
    judge([(ids[1], ids[3], False)], clock.advance(60))
    decision = check_retrain_policy(session_factory, stricter, now=clock.advance(DEBOUNCE_S / 2))
    assert decision.outcome == "debounce"  # the last judgement is 300 s old
    decision = check_retrain_policy(session_factory, stricter, now=clock.advance(DEBOUNCE_S / 2))
    assert decision.outcome == "queued"
    assert decision.reason == f"auto: 2 feedback pairs judged since model {version}"


def test_growth_by_the_set_fraction_queues_a_retrain(policy, session_factory, clock):
    _labeled_library(session_factory, clock())
    version = _trained_model(session_factory, clock.advance(10))
    _add_clips(session_factory, 1, now=clock.advance(60))  # +5 %: below 10 %
    decision = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S))
    assert decision.outcome == "up_to_date"
    assert "20 -> 21 (+5 %; a training needs +10 %)" in decision.reason

    _add_clips(session_factory, 2, now=clock.advance(60))  # +15 %
    assert check_retrain_policy(session_factory, policy, now=clock()).outcome == "debounce"
    decision = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S))
    assert decision.outcome == "queued"
    assert decision.reason == (
        f"auto: the library grew +15 % (20 -> 23 ready clips) since model {version}"
    )


def test_at_most_one_training_is_queued_and_a_race_is_harmless(
    policy, session_factory, clock, monkeypatch
):
    _labeled_library(session_factory, clock())
    first = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S))
    assert first.outcome == "queued"
    again = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S))
    assert again.outcome == "pending"
    assert again.reason == f"train job {first.job_id} is queued"

    # A manual retrain committed between the look and the insert: the partial unique index
    # refuses the second pending train job, and the look says so instead of raising.
    monkeypatch.setattr(JobRepository, "pending", lambda self, kind: None)
    raced = check_retrain_policy(session_factory, policy, now=clock())
    assert raced.outcome == "race"
    assert [j.public_id for j in _pending_train_jobs(session_factory)] == [first.job_id]
    with session_factory() as s:  # the refused insert left no model row behind either
        assert s.scalar(sa.select(sa.func.count()).select_from(Model)) == 1


def test_a_pending_reindex_or_missing_vectors_hold_the_policy(policy, session_factory, clock):
    _labeled_library(session_factory, clock())
    motion = policy.model_copy(update={"descriptor": "motion@1"})
    decision = check_retrain_policy(session_factory, motion, now=clock.advance(DEBOUNCE_S))
    assert decision.outcome == "missing_vectors"
    assert "20 ready clips have no motion@1 vector yet" in decision.reason
    with session_factory() as s, s.begin():
        JobRepository(s).enqueue("reindex", {"descriptor": "motion@1"}, now=clock())
    decision = check_retrain_policy(session_factory, motion, now=clock())
    assert decision.outcome == "pending" and "queues a training when it ends" in decision.reason


@pytest.mark.parametrize("status", ["ready", "failed"])
def test_no_retrain_loop_after_a_model_that_was_not_activated(
    policy, session_factory, clock, status
):
    ids = _labeled_library(session_factory, clock())
    _trained_model(session_factory, clock.advance(10))
    _relabel(session_factory, ids[10:14], "wave", now=clock.advance(60))
    decision = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S))
    assert decision.outcome == "queued"
    # The new model lost to the active one (or failed): it still saw the four changes.
    _finish(session_factory, decision.model_version, now=clock.advance(5), status=status)
    with session_factory() as s:
        assert ModelRepository(s).active().version == 1
    for _ in range(3):
        later = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S))
        assert later.outcome == "up_to_date"
        assert f"since model {decision.model_version}: 0 labels changed" in later.reason
    assert _pending_train_jobs(session_factory) == []


def test_a_change_just_before_the_snapshot_still_counts(policy, session_factory, clock):
    ids = _labeled_library(session_factory, clock())
    snapshot = clock.advance(DEBOUNCE_S)
    _relabel(session_factory, ids[10:11], "wave", now=snapshot - timedelta(seconds=1))
    _trained_model(session_factory, snapshot)
    decision = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S))
    assert decision.outcome == "queued"  # it may have committed after the training read
    assert decision.reason == "auto: 1 labels changed since model 1"


def test_a_change_well_before_the_snapshot_does_not(policy, session_factory, clock):
    ids = _labeled_library(session_factory, clock())
    snapshot = clock.advance(DEBOUNCE_S)
    early = snapshot - timedelta(seconds=SNAPSHOT_MARGIN_S + 1)
    _relabel(session_factory, ids[10:11], "wave", now=early)
    _trained_model(session_factory, snapshot)
    decision = check_retrain_policy(session_factory, policy, now=clock.advance(DEBOUNCE_S))
    assert decision.outcome == "up_to_date"


def test_the_worker_looks_at_a_bounded_rate(policy, session_factory, clock):
    _labeled_library(session_factory, clock() - timedelta(seconds=DEBOUNCE_S))
    worker = Worker(policy, session_factory, "w1", handlers={}, clock=clock)
    assert worker.check_retrain_policy().outcome == "queued"
    assert worker.check_retrain_policy() is None  # 0 s later
    clock.advance(59)
    assert worker.check_retrain_policy() is None
    clock.advance(1)
    assert worker.check_retrain_policy().outcome == "pending"
    assert worker.last_policy_decision.outcome == "pending"


def test_a_failing_look_is_logged_and_the_loop_goes_on(
    policy, session_factory, monkeypatch, caplog
):
    calls = []

    def broken(*args, **kwargs):
        calls.append(1)
        raise RuntimeError("database went away")

    monkeypatch.setattr(loop, "check_retrain_policy", broken)
    fast = policy.model_copy(update={"auto_retrain_check_s": 0.01, "worker_poll_s": 0.01})
    worker = Worker(fast, session_factory, "w1", handlers={})
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
    with caplog.at_level(logging.ERROR, logger="worker.loop"):
        thread.start()
        try:
            wait_for(lambda: len(calls) >= 3, timeout_s=10, what="three looks at the policy")
        finally:
            stop.set()
            thread.join(timeout=10)
    assert not thread.is_alive()
    assert "auto-retrain look failed" in caplog.text


@pytest.mark.parametrize(
    ("env", "message"),
    [
        ({"KINEMETRIC_AUTO_RETRAIN": "maybe"}, "auto_retrain='maybe': use on or off"),
        ({"KINEMETRIC_AUTO_RETRAIN_GROWTH": "0"}, "auto_retrain_growth"),
        ({"KINEMETRIC_AUTO_RETRAIN_GROWTH": "nan"}, "auto_retrain_growth"),
        ({"KINEMETRIC_AUTO_RETRAIN_DEBOUNCE_S": "-1"}, "auto_retrain_debounce_s"),
        ({"KINEMETRIC_AUTO_RETRAIN_CHECK_S": "0"}, "auto_retrain_check_s"),
        ({"KINEMETRIC_AUTO_RETRAIN_MIN_LABEL_CHANGES": "0"}, "auto_retrain_min_label_changes"),
        (
            {"KINEMETRIC_AUTO_RETRAIN_MIN_LABELED": "5", "KINEMETRIC_TRAIN_MIN_LABELED": "8"},
            "auto_retrain_min_labeled=5 is below train_min_labeled=8",
        ),
    ],
)
def test_invalid_settings_are_refused_naming_them(monkeypatch, tmp_path, env, message):
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError, match=message):
        Settings(data_dir=tmp_path)


@pytest.mark.parametrize(
    ("word", "on"), [("on", True), ("OFF", False), ("true", True), ("0", False)]
)
def test_auto_retrain_reads_on_and_off(monkeypatch, tmp_path, word, on):
    monkeypatch.setenv("KINEMETRIC_AUTO_RETRAIN", word)
    monkeypatch.setenv("KINEMETRIC_AUTO_RETRAIN_GROWTH", "0.25")
    settings = Settings(data_dir=tmp_path)
    assert (settings.auto_retrain, settings.auto_retrain_growth) == (on, 0.25)
    assert settings.auto_retrain_labeled == settings.train_min_labeled


@pytest.fixture(scope="module")
def library():
    motions = synth.generate_dataset(5, kinds=KINDS, seed=0, n_frames=40)
    return [
        (f"c{i}", m.kind if i % 3 else None, extract_features(m.to_bvh().encode(), format="bvh"))
        for i, m in enumerate(motions)
    ]


def test_the_worker_trains_on_its_own_once_and_records_the_snapshot(
    policy, session_factory, library
):
    _add_ready_clips(session_factory, library)
    fast = policy.model_copy(
        update={"auto_retrain_debounce_s": 0.0, "auto_retrain_check_s": 0.05, "worker_poll_s": 0.01}
    )
    handler = TrainHandler(grid=[{"beta_g": 0.3, "beta_sr": 0.03}])
    worker = Worker(fast, session_factory, "w1", handlers={"train": handler})
    stop = threading.Event()
    thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
    thread.start()
    try:

        def trained():
            with session_factory() as s:
                model = ModelRepository(s).get(1)
                return model is not None and model.status != "training" and model

        model = wait_for(trained, timeout_s=120, what="model 1 trained by the policy")
        wait_for(
            lambda: (d := worker.last_policy_decision) is not None and d.outcome == "up_to_date",
            timeout_s=30,
            what="a look after the training that finds nothing to do",
        )
    finally:
        stop.set()
        thread.join(timeout=30)
    assert model.status == "ready", model.error
    assert model.snapshot_clips == len(library)
    assert model.snapshot_at is not None and model.snapshot_at >= model.created_at
    with session_factory() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(Model)) == 1  # no second one
        n_labeled, n_classes = s.execute(
            sa.select(sa.func.count(Clip.label), sa.func.count(sa.distinct(Clip.label)))
        ).one()
    with session_factory() as s:
        [job] = list_jobs(s, kind="train")
    assert (job.trigger, job.status) == ("auto", "done")
    assert job.reason == f"auto: no model yet; {n_labeled} labeled clips in {n_classes} labels"
