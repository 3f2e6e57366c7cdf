"""The reindex job: batches committed with their progress, resumable, failures per clip."""

from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa

from kinemetric import synth
from kinemetric.pipeline import FeatureConfig, extract_features
from service.core.blobstore import BlobStore
from service.core.db.base import utcnow
from service.core.db.models import Clip, ClipVector, ClipWindowSet, Job
from service.core.db.queue import enqueue_ingest, enqueue_reindex
from service.core.db.repositories import CatalogRepository, ClipRepository, ModelRepository
from service.core.index import LoadedModel, SearchIndex
from worker.jobs import ingest
from worker.jobs.ingest import descriptors_needed
from worker.jobs.reindex import ReindexHandler
from worker.loop import Worker

N_CLIPS = 7


class Crash(BaseException):
    """Stands for the worker process dying (not an Exception: nothing catches it)."""


def _vgpd_settings(settings):
    return settings.model_copy(update={"descriptor": "vgpd@1"})


def _ingest_all(settings, session_factory, blobs, n=N_CLIPS, start=0):
    ids = []
    motions = synth.generate_dataset(2, kinds=("walk", "jump", "wave", "squat"), n_frames=30)
    with session_factory() as s, s.begin():
        for i, m in enumerate(motions[start : start + n]):
            sha, size = blobs.put_bytes(m.to_bvh().encode())
            clip = ClipRepository(s).add(
                name=f"{m.kind}_{start + i}",
                format="bvh",
                sha256=sha,
                size_bytes=size,
                label=m.kind,
                now=utcnow(),
            )
            enqueue_ingest(s, clip, now=clip.created_at)
            ids.append(clip.id)
    worker = Worker(settings, session_factory, "w-ingest", handlers={"ingest": ingest.HANDLER})
    while worker.run_once():
        pass
    return ids


@pytest.fixture
def vgpd_library(settings, session_factory):
    """Clips ingested by a service configured for VGPD: they hold vgpd@1 vectors only."""
    assert settings.descriptor != "vgpd@1"
    blobs = BlobStore(settings.blob_dir)
    ids = _ingest_all(_vgpd_settings(settings), session_factory, blobs)
    with session_factory() as s:
        assert {v for c in ids for v in ClipRepository(s).descriptors_of(c)} == {"vgpd@1"}
        assert CatalogRepository(s).descriptor() == "vgpd@1"  # the first ingest pinned it
    return ids


def _queue(session_factory, descriptor, now=None):
    with session_factory() as s, s.begin():
        return enqueue_reindex(s, now=now or utcnow(), descriptor=descriptor).public_id


def _job(session_factory, public_id) -> Job:
    with session_factory() as s:
        return s.scalars(sa.select(Job).where(Job.public_id == public_id)).one()


def _with_vector(session_factory, descriptor) -> list[int]:
    with session_factory() as s:
        stmt = sa.select(ClipVector.clip_id).where(ClipVector.descriptor == descriptor)
        return sorted(s.scalars(stmt))


def _count_extractions(monkeypatch) -> list[str]:
    calls: list[str] = []
    real = ingest.features_and_windows  # the reindex parses each clip once (vector, windows)

    def counting(data, **kw):
        calls.append(kw["name"])
        return real(data, **kw)

    monkeypatch.setattr(ingest, "features_and_windows", counting)
    return calls


def test_reindex_computes_every_ready_clip_from_its_blob(
    settings, session_factory, vgpd_library, monkeypatch
):
    calls = _count_extractions(monkeypatch)
    job_id = _queue(session_factory, settings.descriptor)
    worker = Worker(
        settings, session_factory, "w1", handlers={"reindex": ReindexHandler(batch_size=3)}
    )
    assert worker.run_once()
    job = _job(session_factory, job_id)
    assert job.status == "done" and job.progress == 1.0, job.last_error
    assert job.progress_message.startswith(f"{N_CLIPS}/{N_CLIPS} ready clips have")
    assert len(calls) == N_CLIPS
    assert _with_vector(session_factory, settings.descriptor) == sorted(vgpd_library)
    with session_factory() as s:  # and their windows of the new descriptor (issue 16)
        stmt = sa.select(ClipWindowSet.clip_id).where(
            ClipWindowSet.descriptor == settings.descriptor, ClipWindowSet.n_windows > 0
        )
        assert sorted(s.scalars(stmt)) == sorted(vgpd_library)
    with session_factory() as s:
        repo = ClipRepository(s)
        clip = repo.get(vgpd_library[0])
        blob = BlobStore(settings.blob_dir).read_bytes(clip.sha256)
        config = FeatureConfig(descriptor=settings.descriptor.split("@")[0])
        want = extract_features(blob, format="bvh", name=clip.name, config=config).vector
        np.testing.assert_allclose(  # features_and_windows: up to the summation order
            repo.get_vector(clip.id, settings.descriptor), want, rtol=1e-12, atol=1e-14
        )
        assert repo.get_vector(clip.id, "vgpd@1") is not None  # the old vectors stay
        assert CatalogRepository(s).descriptor() == settings.descriptor  # Euclidean moves now


def test_reindex_resumes_after_a_crash_without_redoing_committed_batches(
    settings, session_factory, clock, vgpd_library, monkeypatch
):
    class CrashAfterFirstBatch(ReindexHandler):
        def _commit(self, ctx, key, results, tally):
            super()._commit(ctx, key, results, tally)
            raise Crash("killed between batches")

    calls = _count_extractions(monkeypatch)
    job_id = _queue(session_factory, settings.descriptor, now=clock.now)
    first = Worker(
        settings,
        session_factory,
        "w-dies",
        handlers={"reindex": CrashAfterFirstBatch(batch_size=3)},
        clock=clock,
    )
    with pytest.raises(Crash):
        first.run_once()
    job = _job(session_factory, job_id)
    assert job.status == "running" and job.worker_id == "w-dies"  # nobody settled it
    assert job.progress == pytest.approx(3 / N_CLIPS)
    assert len(_with_vector(session_factory, settings.descriptor)) == 3  # batch 1 committed
    assert len(calls) == 3

    clock.advance(settings.worker_lease_s + 1)  # the dead worker's lease runs out
    second = Worker(
        settings,
        session_factory,
        "w-takes-over",
        handlers={"reindex": ReindexHandler(batch_size=3)},
        clock=clock,
    )
    assert second.run_once()
    job = _job(session_factory, job_id)
    assert job.status == "done" and job.attempts == 2 and job.worker_id == "w-takes-over"
    assert len(calls) == N_CLIPS  # the 3 committed clips were not extracted again
    assert sorted(calls) == sorted(set(calls))
    assert _with_vector(session_factory, settings.descriptor) == sorted(vgpd_library)


def test_a_lost_lease_writes_nothing_of_the_batch(settings, session_factory, vgpd_library):
    class StolenBeforeCommit(ReindexHandler):
        def _commit(self, ctx, key, results, tally):
            with ctx.session_factory() as s, s.begin():  # another worker took the job
                s.execute(sa.update(Job).where(Job.id == ctx.job.id).values(worker_id="thief"))
            super()._commit(ctx, key, results, tally)

    _queue(session_factory, settings.descriptor)
    worker = Worker(
        settings, session_factory, "w1", handlers={"reindex": StolenBeforeCommit(batch_size=3)}
    )
    assert worker.run_once()
    assert _with_vector(session_factory, settings.descriptor) == []


def test_a_clip_that_fails_is_recorded_and_the_job_goes_on(settings, session_factory, vgpd_library):
    with session_factory() as s:
        gone = s.get(Clip, vgpd_library[2])
        sha, public_id = gone.sha256, gone.public_id
    BlobStore(settings.blob_dir).delete(sha)
    job_id = _queue(session_factory, settings.descriptor)
    worker = Worker(
        settings, session_factory, "w1", handlers={"reindex": ReindexHandler(batch_size=3)}
    )
    assert worker.run_once()
    job = _job(session_factory, job_id)
    assert job.status == "done", job.last_error
    assert f"{N_CLIPS - 1}/{N_CLIPS} ready clips have" in job.progress_message
    assert "1 failed" in job.progress_message
    with session_factory() as s:
        clip = ClipRepository(s).get_by_public_id(public_id)
        assert clip.status == "ready"  # still searchable under the descriptor it has
        assert clip.error.startswith(f"reindex to {settings.descriptor} failed: ")
        assert "missing" in clip.error
        assert ClipRepository(s).descriptors_of(clip.id) == ["vgpd@1"]
    assert len(_with_vector(session_factory, settings.descriptor)) == N_CLIPS - 1


def test_an_unknown_descriptor_fails_the_job_naming_the_known_ones(settings, session_factory):
    job_id = _queue(session_factory, "nosuch@1")
    worker = Worker(settings, session_factory, "w1", handlers={"reindex": ReindexHandler()})
    assert worker.run_once()
    job = _job(session_factory, job_id)
    assert job.status == "failed" and job.attempts == 1
    assert "nosuch@1" in job.last_error and "vgpd" in job.last_error


def test_euclidean_search_keeps_the_old_vectors_until_the_reindex_ends(
    settings, session_factory, vgpd_library
):
    blobs = BlobStore(settings.blob_dir)

    def no_model(row):
        raise AssertionError("no model should be loaded")

    index = SearchIndex(session_factory, no_model, settings.descriptor)
    before = index.current()
    assert before.descriptor == "vgpd@1" and before.size == N_CLIPS and before.n_missing == 0

    # Uploaded under the new configuration, while search still uses vgpd@1: both vectors.
    new_ids = _ingest_all(settings, session_factory, blobs, n=1, start=N_CLIPS)
    with session_factory() as s:
        assert ClipRepository(s).descriptors_of(new_ids[0]) == sorted(
            [settings.descriptor, "vgpd@1"]
        )
        assert descriptors_needed(s, settings) == [settings.descriptor, "vgpd@1"]
    during = index.current()
    assert during.descriptor == "vgpd@1" and during.size == N_CLIPS + 1

    _queue(session_factory, settings.descriptor)
    Worker(settings, session_factory, "w1", handlers={"reindex": ReindexHandler()}).run_once()
    after = index.current()
    assert after.descriptor == settings.descriptor
    assert after.size == N_CLIPS + 1 and after.n_missing == 0
    assert after.feature_scale.shape != before.feature_scale.shape  # the new descriptor's scale


def test_ingest_also_computes_the_active_models_descriptor(settings, session_factory):
    with session_factory() as s, s.begin():
        model = ModelRepository(s).create(now=utcnow(), descriptor="vgpd@1")
        model.status = "ready"
        ModelRepository(s).activate(model, now=utcnow())
        CatalogRepository(s).set_descriptor(settings.descriptor)
    with session_factory() as s:
        assert descriptors_needed(s, settings) == [settings.descriptor, "vgpd@1"]
        assert descriptors_needed(s, _vgpd_settings(settings)) == [
            "vgpd@1",
            settings.descriptor,
        ]


def test_a_model_of_one_descriptor_never_embeds_the_vectors_of_another(
    settings, session_factory, vgpd_library
):
    from kinemetric.features.descriptor import get_descriptor

    n_new = get_descriptor(settings.descriptor).n_features
    rng = np.random.default_rng(0)
    components, scale = rng.standard_normal((4, n_new)), rng.random(n_new)
    with session_factory() as s, s.begin():
        models = ModelRepository(s)
        model = models.create(now=utcnow(), descriptor=settings.descriptor)
        model.status = "ready"
        models.activate(model, now=utcnow())
        CatalogRepository(s).bump(now=utcnow())

    def load(row):
        return LoadedModel(
            version=row.version,
            descriptor=settings.descriptor,
            components=components,
            feature_scale=scale,
        )

    index = SearchIndex(session_factory, load, settings.descriptor)
    snap = index.current()  # the clips hold vgpd@1 vectors only: none is embedded
    assert snap.descriptor == settings.descriptor
    assert snap.size == 0 and snap.n_missing == N_CLIPS
    with pytest.raises(ValueError, match="cannot be embedded"):
        snap.embed(np.ones(1683), "learned")

    with session_factory() as s, s.begin():  # two clips get the model's vectors
        repo = ClipRepository(s)
        for clip_id in vgpd_library[:2]:
            repo.upsert_vector(clip_id, settings.descriptor, rng.random(n_new), now=utcnow())
        CatalogRepository(s).bump(now=utcnow())
        vectors = {c: repo.get_vector(c, settings.descriptor) for c in vgpd_library[:2]}
        public = {c: repo.get(c).public_id for c in vgpd_library[:2]}
    snap = index.current()
    assert snap.size == 2 and snap.n_missing == N_CLIPS - 2
    for clip_id, vector in vectors.items():
        np.testing.assert_allclose(
            snap.learned.vector(public[clip_id]), (vector * scale) @ components.T, rtol=1e-5
        )

    def wrong_file(row):
        return LoadedModel(
            version=row.version, descriptor="vgpd@1", components=components, feature_scale=scale
        )

    with session_factory() as s, s.begin():
        CatalogRepository(s).bump(now=utcnow())
    with pytest.raises(ValueError, match="refusing to apply it"):
        SearchIndex(session_factory, wrong_file, settings.descriptor).current()


def test_a_vector_the_index_cannot_hold_is_not_stored_by_the_reindex(
    settings, session_factory, vgpd_library, monkeypatch
):
    """Issue 10's bound on the new vectors: a poisoned one is a failure, never a stored row."""
    import dataclasses

    with session_factory() as s:
        poisoned = s.get(Clip, vgpd_library[1])
        name, public_id = poisoned.name, poisoned.public_id
    real = ingest.features_and_windows

    def poisoning(data, **kw):
        features, windows = real(data, **kw)
        if kw["name"] != name:
            return features, windows
        vector = features.vector.copy()
        vector[5] = 4.76e43  # finite in float64, beyond float32: what a 1e25 coordinate gives
        return dataclasses.replace(features, vector=vector), windows

    monkeypatch.setattr(ingest, "features_and_windows", poisoning)
    job_id = _queue(session_factory, settings.descriptor)
    Worker(settings, session_factory, "w1", handlers={"reindex": ReindexHandler()}).run_once()
    job = _job(session_factory, job_id)
    assert job.status == "done" and "1 failed" in job.progress_message, job.last_error
    with session_factory() as s:
        clip = ClipRepository(s).get_by_public_id(public_id)
        assert clip.status == "ready" and clip.error.startswith(
            f"reindex to {settings.descriptor} failed: {name}: its {settings.descriptor} vector "
            "cannot be searched: feature 5 is 4.76e+43, beyond float32"
        ), clip.error
        assert ClipRepository(s).descriptors_of(clip.id) == ["vgpd@1"]
    assert len(_with_vector(session_factory, settings.descriptor)) == N_CLIPS - 1


def test_ingest_extracts_once_when_search_uses_vgpd(
    settings, session_factory, vgpd_library, monkeypatch
):
    """Every extraction gives the VGPD: a clip needing motion@1 and vgpd@1 is parsed once."""
    calls: list[str] = []
    real = ingest.features_and_windows

    def counting(data, **kw):
        calls.append(kw["config"].descriptor)
        return real(data, **kw)

    monkeypatch.setattr(ingest, "features_and_windows", counting)
    new_ids = _ingest_all(settings, session_factory, BlobStore(settings.blob_dir), n=1, start=7)
    assert calls == [settings.descriptor.split("@")[0]]
    with session_factory() as s:
        repo = ClipRepository(s)
        assert repo.descriptors_of(new_ids[0]) == sorted([settings.descriptor, "vgpd@1"])
        clip = repo.get(new_ids[0])
        blob = BlobStore(settings.blob_dir).read_bytes(clip.sha256)
        want = extract_features(blob, format="bvh", config=FeatureConfig(descriptor="vgpd")).vgpd
        np.testing.assert_allclose(  # features_and_windows: up to the summation order
            repo.get_vector(clip.id, "vgpd@1"), want, rtol=1e-12, atol=1e-14
        )
