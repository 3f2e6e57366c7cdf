from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.exc import IntegrityError, StatementError

from service.db.models import CatalogState, Clip, ClipFeatures, ClipVector, Job, Model
from service.db.queue import begin_write
from service.db.repositories import (
    UNSET,
    CatalogRepository,
    ClipRepository,
    JobRepository,
    ModelRepository,
)

NOW = datetime(2026, 12, 13, 21, 0, tzinfo=UTC)


def _add(session, i, *, label=None, status=None):
    clip = ClipRepository(session).add(
        name=f"clip{i}", format="bvh", sha256=f"{i:064x}", size_bytes=10 + i, label=label, now=NOW
    )
    if status:
        clip.status = status
    return clip


def _features(session, clip, seed=0, n_levels=5):
    rng = np.random.default_rng(seed)
    vgpd, sketch = rng.random(1683), rng.random((n_levels, 1683)).astype(np.float32)
    ClipRepository(session).upsert_features(
        clip.id,
        vgpd=vgpd,
        sketch=sketch,
        n_frames_used=40 + seed,
        body_size_m=1.7,
        config_version="fc-1",
        now=NOW,
    )
    return vgpd, sketch


def test_clip_ids_timestamps_and_lookups(session_factory):
    with session_factory() as s, s.begin():
        clip = _add(s, 1, label="walk")
        public_id = clip.public_id
    assert public_id.startswith("c_") and len(public_id) == 18
    with session_factory() as s:
        repo = ClipRepository(s)
        got = repo.get_by_public_id(public_id)
        assert got.sha256 == f"{1:064x}" and got.status == "queued"
        assert got.created_at == NOW and got.created_at.tzinfo is not None
        assert repo.get_by_sha256(f"{1:064x}").id == got.id
        assert repo.get(got.id) is got
        assert repo.get_by_public_id("c_nope") is None
        assert repo.get_many_by_public_id([public_id, "c_nope"]) == {public_id: got}


def test_non_utc_times_are_stored_as_utc_and_naive_times_refused(session_factory):
    paris = timezone(timedelta(hours=1))
    with session_factory() as s, s.begin():
        clip = ClipRepository(s).add(
            name="x", format="bvh", sha256="f" * 64, size_bytes=1, now=NOW.astimezone(paris)
        )
        clip_id = clip.id
    with session_factory() as s:
        created = s.get(Clip, clip_id).created_at
        assert created == NOW and created.utcoffset() == timedelta(0)
    with pytest.raises(StatementError, match="naive datetime"), session_factory() as s:
        s.add(
            Clip(
                name="y",
                format="bvh",
                sha256="e" * 64,
                size_bytes=1,
                created_at=datetime(2026, 1, 1),
            )
        )
        s.flush()


def test_live_hash_is_unique_but_a_deleted_clip_frees_it(session_factory):
    with session_factory() as s, s.begin():
        first = _add(s, 1)
        first_id = first.id
    with pytest.raises(IntegrityError), session_factory() as s, s.begin():
        _add(s, 1)
    with session_factory() as s, s.begin():
        repo = ClipRepository(s)
        repo.soft_delete(repo.get(first_id), now=NOW)
    with session_factory() as s, s.begin():
        repo = ClipRepository(s)
        assert repo.get(first_id) is None and repo.get(first_id, include_deleted=True)
        assert repo.get_by_sha256(f"{1:064x}") is None
        again = _add(s, 1)
        assert again.id != first_id


def test_pages_filter_and_follow_the_cursor(session_factory):
    with session_factory() as s, s.begin():
        for i in range(7):
            _add(s, i, label="kick" if i % 2 else "walk", status="ready" if i < 5 else None)
        ClipRepository(s).soft_delete(
            s.scalars(sa.select(Clip).where(Clip.name == "clip3")).one(), now=NOW
        )
    with session_factory() as s:
        repo = ClipRepository(s)
        names, after = [], None
        while True:
            page, after = repo.page(limit=2, after_id=after)
            names += [c.name for c in page]
            if after is None:
                break
        assert names == ["clip0", "clip1", "clip2", "clip4", "clip5", "clip6"]
        kicks, nxt = repo.page(limit=10, label="kick")
        assert [c.name for c in kicks] == ["clip1", "clip5"] and nxt is None
        ready, _ = repo.page(limit=10, status="ready", label="walk")
        assert [c.name for c in ready] == ["clip0", "clip2", "clip4"]
        assert repo.count_by_status() == {"ready": 4, "queued": 2}


def test_update_reports_what_changed(session_factory):
    with session_factory() as s, s.begin():
        clip = _add(s, 1, label="walk")
        repo = ClipRepository(s)
        later = NOW + timedelta(minutes=1)
        change = repo.update(clip, now=later, label="walk")
        assert not change.affects_search and clip.updated_at == NOW
        change = repo.update(clip, now=later, label=None)
        assert change.label_changed and not change.name_changed and clip.label is None
        change = repo.update(clip, now=later, name="renamed", label=UNSET)
        assert change.name_changed and clip.label is None and clip.updated_at == later


def test_status_transitions_record_what_the_file_told(session_factory):
    with session_factory() as s, s.begin():
        clip = _add(s, 1)
        repo = ClipRepository(s)
        repo.mark_processing(clip, now=NOW)
        assert clip.status == "processing"
        repo.mark_failed(clip, "walk.bvh:3:1: bad", now=NOW)
        assert (clip.status, clip.error) == ("failed", "walk.bvh:3:1: bad")
        repo.mark_processing(clip, now=NOW)
        assert clip.error is None
        repo.mark_ready(
            clip,
            frames=412,
            fps=120,
            duration_s=3.43,
            skeleton={"source_joints": 31, "mapped": {"root": "root"}},
            now=NOW,
        )
        clip_id = clip.id
    with session_factory() as s:
        clip = s.get(Clip, clip_id)
        assert (clip.status, clip.frames, clip.fps, clip.duration_s) == ("ready", 412, 120.0, 3.43)
        assert clip.skeleton == {"source_joints": 31, "mapped": {"root": "root"}}


def test_status_outside_the_set_is_refused_by_the_database(session_factory):
    with pytest.raises(IntegrityError), session_factory() as s, s.begin():
        _add(s, 1, status="done")


def test_features_upsert_replaces_and_round_trips(session_factory):
    with session_factory() as s, s.begin():
        clip = _add(s, 1, status="ready")
        _features(s, clip, seed=0)
        vgpd, sketch = _features(s, clip, seed=1)  # the same clip again: replaced
        clip_id = clip.id
    with session_factory() as s:
        rows = s.scalars(sa.select(ClipFeatures)).all()
        assert len(rows) == 1
        vectors = s.scalars(sa.select(ClipVector)).all()
        assert [(v.clip_id, v.descriptor, v.n_features) for v in vectors] == [
            (clip_id, "vgpd@1", 1683)
        ]
        np.testing.assert_array_equal(vectors[0].array(), vgpd)
        np.testing.assert_array_equal(rows[0].sketch_array(), sketch)
        assert rows[0].n_frames_used == 41
        snapshot = ClipRepository(s).ready_clips(descriptor="vgpd@1")
        assert [c.id for c in snapshot] == [clip_id]
        assert snapshot[0].sketch.shape == (5, 1683) and snapshot[0].vector.dtype == np.float64


def test_features_shape_mismatch_is_refused(session_factory):
    with pytest.raises(ValueError, match="does not match"), session_factory() as s, s.begin():
        clip = _add(s, 1)
        ClipRepository(s).upsert_features(
            clip.id,
            vgpd=np.ones(1683),
            sketch=np.ones((3, 10)),
            n_frames_used=1,
            body_size_m=1.0,
            config_version="x",
            now=NOW,
        )


def test_ready_snapshot_and_training_counts_skip_deleted_and_unready(session_factory):
    with session_factory() as s, s.begin():
        clips = [
            _add(s, i, label=lab, status="ready")
            for i, lab in enumerate(["walk", "walk", "kick", None, None])
        ]
        for i, clip in enumerate(clips):
            _features(s, clip, seed=i)
        queued = _add(s, 9, label="walk")
        _features(s, queued, seed=9)
        ClipRepository(s).soft_delete(clips[4], now=NOW)
    with session_factory() as s:
        repo = ClipRepository(s)
        snap = repo.ready_clips(descriptor="vgpd@1")
        assert [c.name for c in snap] == ["clip0", "clip1", "clip2", "clip3"]
        assert [c.name for c in repo.ready_clips(descriptor="vgpd@1", label="walk")] == [
            "clip0",
            "clip1",
        ]
        counts = repo.training_counts()
        assert (counts.n_labeled, counts.n_unlabeled, counts.n_classes) == (3, 1, 2)


def test_deleting_a_clip_row_cascades_to_its_features(session_factory):
    with session_factory() as s, s.begin():
        clip = _add(s, 1)
        _features(s, clip)
    with session_factory() as s, s.begin():
        s.execute(sa.delete(Clip))
    with session_factory() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(ClipFeatures)) == 0


def test_model_versions_count_from_one_and_one_model_is_active(session_factory):
    with session_factory() as s, s.begin():
        models = ModelRepository(s)
        assert models.active() is None and models.next_version() == 1
        first, second = (
            models.create(now=NOW, descriptor="vgpd@1"),
            models.create(now=NOW, descriptor="vgpd@1", params={"beta_g": 0.3}),
        )
        assert (first.version, second.version) == (1, 2)
        with pytest.raises(ValueError, match="not ready"):
            models.activate(first, now=NOW)
        first.status = second.status = "ready"
        assert models.activate(first, now=NOW, note="first") is True
        assert models.activate(first, now=NOW) is False  # already active
        assert models.activate(second, now=NOW) is True
        assert [(m.version, m.active) for m in models.list()] == [(2, True), (1, False)]
        assert models.active().version == 2 and models.get(1).activation_note == "first"


def test_the_database_refuses_two_active_models(session_factory):
    with session_factory() as s, s.begin():
        ModelRepository(s).create(now=NOW, descriptor="vgpd@1")
        ModelRepository(s).create(now=NOW, descriptor="vgpd@1")
    with pytest.raises(IntegrityError), session_factory() as s, s.begin():
        s.execute(sa.update(Model).values(active=True))


def test_failed_model_records_its_error(session_factory):
    with session_factory() as s, s.begin():
        models = ModelRepository(s)
        model = models.create(now=NOW, descriptor="vgpd@1")
        models.mark_failed(model, "too few labels", now=NOW)
        assert (model.status, model.error, model.active) == ("failed", "too few labels", False)


def test_catalog_version_bumps_in_the_callers_transaction(session_factory):
    with session_factory() as s:
        assert CatalogRepository(s).version() == 0
    with session_factory() as s, s.begin():
        assert CatalogRepository(s).bump(now=NOW) == 1
        assert CatalogRepository(s).bump(now=NOW) == 2
    with pytest.raises(RuntimeError), session_factory() as s, s.begin():
        CatalogRepository(s).bump(now=NOW)
        raise RuntimeError("rolled back")
    with session_factory() as s:
        assert CatalogRepository(s).version() == 2
        assert s.get(CatalogState, 1).updated_at == NOW


def test_catalog_row_is_created_when_a_schema_lacks_it(tmp_path):
    from service.db.base import Base
    from service.db.engine import make_engine, make_session_factory

    engine = make_engine(f"sqlite:///{tmp_path / 'k.db'}")
    Base.metadata.create_all(engine)
    factory = make_session_factory(engine)
    with factory() as s, s.begin():
        assert CatalogRepository(s).version() == 0
        assert CatalogRepository(s).bump(now=NOW) == 1
    with factory() as s:
        assert CatalogRepository(s).version() == 1
    engine.dispose()


def test_job_counts_and_pending_train(session_factory):
    with session_factory() as s, s.begin():
        jobs = JobRepository(s)
        jobs.enqueue("ingest", {"clip_id": 1}, now=NOW)
        jobs.enqueue("ingest", {"clip_id": 2}, now=NOW)
        assert jobs.pending_train() is None
        train = jobs.enqueue("train", {"model_version": 1}, now=NOW)
        assert jobs.pending_train().id == train.id
        assert train.public_id.startswith("j_") and jobs.get_by_public_id(train.public_id) is train
        assert jobs.counts() == {("ingest", "queued"): 2, ("train", "queued"): 1}
    with pytest.raises(IntegrityError), session_factory() as s, s.begin():
        s.add(Job(kind="export", payload={}, run_after=NOW))


def test_concurrent_activations_serialise_instead_of_failing(session_factory):
    import threading

    with session_factory() as s, s.begin():
        models = ModelRepository(s)
        for _ in range(3):
            models.create(now=NOW, descriptor="vgpd@1").status = "ready"
        models.activate(models.get(1), now=NOW)
    first = session_factory()
    first_txn = begin_write(first)  # how use cases write (BEGIN IMMEDIATE on SQLite)
    first_txn.__enter__()
    ModelRepository(first).activate(ModelRepository(first).get(2), now=NOW)  # holds the lock
    errors, done = [], threading.Event()

    def activate_third():
        try:
            with session_factory() as s, begin_write(s):
                ModelRepository(s).activate(ModelRepository(s).get(3), now=NOW)
        except Exception as exc:  # reported below
            errors.append(exc)
        done.set()

    thread = threading.Thread(target=activate_third)
    thread.start()
    finished_early = done.wait(0.5)
    first_txn.__exit__(None, None, None)
    first.close()
    thread.join(timeout=30)
    assert errors == []
    with session_factory() as s:
        assert [(m.version, m.active) for m in ModelRepository(s).list()] == [
            (3, True),
            (2, False),
            (1, False),
        ]
    assert not finished_early  # it waited for the first activation's commit


def test_a_page_needs_a_positive_limit(session_factory):
    with pytest.raises(ValueError, match="limit=0"), session_factory() as s:
        ClipRepository(s).page(limit=0)


def _mark_ready(session, clip, now):
    ClipRepository(session).mark_ready(
        clip, frames=10, fps=30.0, duration_s=0.3, skeleton={"source_joints": 1}, now=now
    )


def test_label_changed_at_follows_the_labeled_training_set(session_factory):
    later = [NOW + timedelta(minutes=m) for m in range(6)]
    with session_factory() as s, s.begin():
        repo = ClipRepository(s)
        labeled, plain = _add(s, 1, label="walk"), _add(s, 2)
        assert labeled.label_changed_at is None  # queued: not trainable yet
        _mark_ready(s, labeled, later[1])
        _mark_ready(s, plain, later[1])
        assert (labeled.label_changed_at, plain.label_changed_at) == (later[1], None)
        repo.update(plain, now=later[2], name="renamed")  # a rename is no label change
        repo.update(labeled, now=later[2], label="walk")  # nor is the same label
        assert (labeled.label_changed_at, plain.label_changed_at) == (later[1], None)
        repo.update(plain, now=later[3], label="jump")
        assert plain.label_changed_at == later[3]
        assert repo.label_changes(since=later[1]) == (1, later[3])
        assert repo.label_changes(since=None) == (2, later[3])
        repo.soft_delete(labeled, now=later[4])  # a deleted labeled clip left the training set
        unlabeled = _add(s, 3)
        _mark_ready(s, unlabeled, later[4])
        repo.soft_delete(unlabeled, now=later[5])  # an unlabeled one changed no label
        assert repo.label_changes(since=later[1]) == (2, later[4])
        assert repo.label_changes(since=later[4]) == (0, later[4])
        assert repo.last_ready_at() == later[3]  # the newest write to a live ready clip
