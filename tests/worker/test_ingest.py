from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa

from kinemetric import synth
from kinemetric.features.windows import window_frames
from kinemetric.pipeline import FeatureConfig, extract_features
from service.core.blobstore import BlobStore
from service.core.db.base import utcnow
from service.core.db.models import Clip, ClipFeatures, ClipVector, ClipWindowSet, Job
from service.core.db.queue import enqueue_ingest
from service.core.db.repositories import DELETED_DURING_INGEST, CatalogRepository, ClipRepository
from service.core.windows import WINDOW_SPEC
from worker.jobs import ingest
from worker.loop import Worker


@pytest.fixture(scope="module")
def walk_bvh() -> bytes:
    return synth.generate("walk", seed=1, n_frames=60).to_bvh().encode()


@pytest.fixture(scope="module")
def kick_asf_amc() -> tuple[bytes, bytes]:
    asf, amc = synth.generate("kick", seed=2, n_frames=48, fps=120.0).to_asf_amc()
    return asf.encode(), amc.encode()


def _store(settings, session_factory, data, *, fmt, name, label=None, skeleton=None):
    blobs = BlobStore(settings.blob_dir)
    sha, size = blobs.put_bytes(data)
    skeleton_sha = blobs.put_bytes(skeleton)[0] if skeleton is not None else None
    with session_factory() as s, s.begin():
        clip = ClipRepository(s).add(
            name=name,
            format=fmt,
            sha256=sha,
            size_bytes=size,
            label=label,
            skeleton_sha256=skeleton_sha,
            now=utcnow(),
        )
        job = enqueue_ingest(s, clip, now=clip.created_at, max_attempts=3)
        return clip.id, job.public_id


def _work(settings, session_factory):
    worker = Worker(settings, session_factory, "w1", handlers={"ingest": ingest.HANDLER})
    while worker.run_once():
        pass


def _clip(session_factory, clip_id) -> Clip:
    with session_factory() as s:
        return s.get(Clip, clip_id)


def _job(session_factory, public_id) -> Job:
    with session_factory() as s:
        return s.scalars(sa.select(Job).where(Job.public_id == public_id)).one()


def _catalog(session_factory) -> int:
    with session_factory() as s:
        return CatalogRepository(s).version()


def test_a_bvh_clip_becomes_ready_with_its_features(settings, session_factory, walk_bvh):
    clip_id, job_id = _store(settings, session_factory, walk_bvh, fmt="bvh", name="walk_1")
    before = _catalog(session_factory)
    _work(settings, session_factory)
    clip = _clip(session_factory, clip_id)
    assert clip.status == "ready" and clip.error is None
    assert (clip.frames, clip.fps) == (60, 30.0)
    assert clip.duration_s == pytest.approx(2.0)
    assert clip.skeleton["source_joints"] == 24
    assert set(clip.skeleton["mapped"]) >= {"root", "neck", "head", "lwri", "rank"}
    expected = extract_features(
        walk_bvh, format="bvh", name="walk_1", config=FeatureConfig(descriptor=settings.descriptor)
    )
    assert expected.descriptor == settings.descriptor != "vgpd@1"
    with session_factory() as s:
        feats = s.get(ClipFeatures, clip_id)
        repo = ClipRepository(s)
        assert repo.descriptors_of(clip_id) == sorted([settings.descriptor, "vgpd@1"])
        # one pass computes the clip statistics and the windows (features_and_windows): the
        # same values as extract_features up to the summation order (about 1e-15)
        np.testing.assert_allclose(
            repo.get_vector(clip_id, "vgpd@1"), expected.vgpd, rtol=1e-12, atol=1e-14
        )
        np.testing.assert_allclose(
            repo.get_vector(clip_id, settings.descriptor), expected.vector, rtol=1e-12, atol=1e-14
        )
        np.testing.assert_array_equal(feats.sketch_array(), expected.sketch.astype(np.float32))
        assert feats.n_frames_used == expected.n_frames_used
        assert feats.body_size_m == pytest.approx(expected.body_size_m)
        assert feats.config_version == ingest.feature_config_version()
    job = _job(session_factory, job_id)
    assert job.status == "done"
    # its last message says what it did, not its first step ("reading the file")
    with session_factory() as s:
        n_windows = s.get(ClipWindowSet, (clip_id, settings.descriptor)).n_windows
    assert n_windows == len(window_frames(60, 30.0, WINDOW_SPEC)[0])  # the library's layout
    assert job.progress_message.startswith(
        f"features computed: {expected.n_frames_used:,} frames at 30 fps, "
        f"{', '.join(sorted([settings.descriptor, 'vgpd@1']))}; {n_windows} windows ("
    )
    assert _catalog(session_factory) == before + 1


def test_an_amc_clip_is_read_with_its_skeleton(settings, session_factory, kick_asf_amc):
    asf, amc = kick_asf_amc
    clip_id, _ = _store(
        settings, session_factory, amc, fmt="amc", name="kick", label="kick", skeleton=asf
    )
    _work(settings, session_factory)
    clip = _clip(session_factory, clip_id)
    assert clip.status == "ready", clip.error
    assert (clip.frames, clip.fps) == (48, 120.0)
    assert clip.duration_s == pytest.approx(0.4)


def test_ingesting_a_clip_twice_keeps_one_vector(settings, session_factory, walk_bvh):
    clip_id, _ = _store(settings, session_factory, walk_bvh, fmt="bvh", name="walk")
    _work(settings, session_factory)
    with session_factory() as s:
        first = s.get(ClipVector, (clip_id, settings.descriptor)).vector
    with session_factory() as s, s.begin():  # the same clip queued again (a retry, a re-run)
        enqueue_ingest(s, s.get(Clip, clip_id), now=_clip(session_factory, clip_id).updated_at)
    _work(settings, session_factory)
    with session_factory() as s:
        rows = s.scalars(sa.select(ClipFeatures)).all()
        assert [r.clip_id for r in rows] == [clip_id]
        vectors = s.scalars(sa.select(ClipVector)).all()
        assert sorted((v.clip_id, v.descriptor) for v in vectors) == sorted(
            [(clip_id, settings.descriptor), (clip_id, "vgpd@1")]
        )
        assert s.get(ClipVector, (clip_id, settings.descriptor)).vector == first
        assert ClipRepository(s).get(clip_id).status == "ready"
        assert len(ClipRepository(s).ready_clips(descriptor=settings.descriptor)) == 1


def test_a_file_that_does_not_parse_fails_at_once_with_the_parser_message(
    settings, session_factory, walk_bvh
):
    text = walk_bvh.decode().splitlines()
    broken = "\n".join(text[:-5] + ["0.0 1.0 oops"] + text[-4:]).encode()
    clip_id, job_id = _store(settings, session_factory, broken, fmt="bvh", name="broken.bvh")
    _work(settings, session_factory)
    clip, job = _clip(session_factory, clip_id), _job(session_factory, job_id)
    assert clip.status == "failed" and job.status == "failed"
    assert job.attempts == 1  # a parse failure is final, not retried
    assert clip.error == job.last_error
    assert clip.error.startswith("broken.bvh:")  # the message says where
    with session_factory() as s:
        assert s.get(ClipFeatures, clip_id) is None


def test_a_missing_blob_fails_the_clip(settings, session_factory, walk_bvh):
    clip_id, job_id = _store(settings, session_factory, walk_bvh, fmt="bvh", name="gone")
    BlobStore(settings.blob_dir).delete(hashlib.sha256(walk_bvh).hexdigest())
    _work(settings, session_factory)
    clip = _clip(session_factory, clip_id)
    assert clip.status == "failed" and "missing" in clip.error


def test_a_deleted_clip_is_skipped(settings, session_factory, walk_bvh):
    clip_id, job_id = _store(settings, session_factory, walk_bvh, fmt="bvh", name="deleted")
    with session_factory() as s, s.begin():
        clip = s.get(Clip, clip_id)
        ClipRepository(s).soft_delete(clip, now=clip.created_at)
    _work(settings, session_factory)
    assert _job(session_factory, job_id).status == "done"
    with session_factory() as s:
        assert s.get(ClipFeatures, clip_id) is None
        deleted = s.get(Clip, clip_id)  # a final status, not "queued" forever
        assert (deleted.status, deleted.error) == ("failed", DELETED_DURING_INGEST)


@pytest.mark.realdata
def test_real_clips_ingest(settings, session_factory, dev_manifest):
    rows = {}
    for row in dev_manifest:
        rows.setdefault(row["format"], row)
    ids = {}
    for fmt, row in rows.items():
        skeleton = Path(row["skeleton"]).read_bytes() if row.get("skeleton") else None
        ids[fmt] = _store(
            settings,
            session_factory,
            Path(row["path"]).read_bytes(),
            fmt=fmt,
            name=Path(row["path"]).stem,
            label=row["label"],
            skeleton=skeleton,
        )[0]
    _work(settings, session_factory)
    for fmt, row in rows.items():
        clip = _clip(session_factory, ids[fmt])
        assert clip.status == "ready", f"{fmt}: {clip.error}"
        assert clip.frames == int(row["frames"])
        assert clip.fps == pytest.approx(float(row["fps"]))


def test_a_job_cancelled_right_after_its_claim_leaves_its_clip_failed_not_processing(
    settings, session_factory, walk_bvh
):
    from service.core.db.queue import JobRepository
    from worker.jobs import FunctionHandler

    clip_id, job_id = _store(settings, session_factory, walk_bvh, fmt="bvh", name="walk")

    def cancel_then_ingest(ctx):
        with session_factory() as s, s.begin():  # what POST /v1/jobs/{id}/cancel writes
            JobRepository(s).cancel(ctx.job.id, "cancelled by an admin", now=utcnow())
            clip = ClipRepository(s).get(clip_id)
            ClipRepository(s).mark_failed(clip, "cancelled by an admin", now=utcnow())
        return ingest.HANDLER.run(ctx)

    handler = FunctionHandler(cancel_then_ingest, failed=ingest.HANDLER.on_failed)
    Worker(settings, session_factory, "w1", handlers={"ingest": handler}).run_once()
    clip = _clip(session_factory, clip_id)
    assert (clip.status, clip.error) == ("failed", "cancelled by an admin")
    with session_factory() as s:
        assert s.scalar(sa.select(sa.func.count()).select_from(ClipFeatures)) == 0
        assert JobRepository(s).get_by_public_id(job_id).status == "cancelled"


@pytest.mark.parametrize(
    ("what", "value", "message"),
    [
        ("vgpd", 4.76e43, "beyond float32"),  # a root coordinate of 1e25: finite in float64
        ("vgpd", np.inf, "not finite"),  # 1e160 and above
        ("vgpd", np.nan, "not finite"),
        ("sketch", 1e39, "frame sketch is not finite in float32"),
        ("vector", 4.76e43, "vector cannot be searched"),  # the descriptor's own vector
    ],
)
def test_features_the_index_cannot_hold_fail_the_clip_with_the_reason(
    settings, session_factory, walk_bvh, monkeypatch, what, value, message
):
    """The ingest job double-checks what it stores, whatever the library let through."""
    import dataclasses

    real = ingest.features_and_windows  # features and windows of a clip, parsed once

    def poisoned(*args, **kwargs):
        features, windows = real(*args, **kwargs)
        if what in ("vgpd", "vector"):
            vector = getattr(features, what).copy()
            vector[42] = value
            return dataclasses.replace(features, **{what: vector}), windows
        sketch = features.sketch.astype(np.float64)
        sketch[-1, 42] = value
        return dataclasses.replace(features, sketch=sketch), windows

    monkeypatch.setattr(ingest, "features_and_windows", poisoned)
    clip_id, job_id = _store(settings, session_factory, walk_bvh, fmt="bvh", name="walk_bad")
    before = _catalog(session_factory)
    _work(settings, session_factory)
    clip, job = _clip(session_factory, clip_id), _job(session_factory, job_id)
    assert clip.status == "failed" and job.status == "failed" and job.attempts == 1
    assert clip.error.startswith("walk_bad: ") and message in clip.error, clip.error
    if what != "sketch":
        assert "feature 42" in clip.error
    with session_factory() as s:
        assert s.get(ClipFeatures, clip_id) is None  # nothing stored
    assert _catalog(session_factory) == before


def test_running_out_of_memory_fails_the_clip_at_once(
    settings, session_factory, walk_bvh, monkeypatch
):
    def too_big(*args, **kwargs):
        raise MemoryError("Unable to allocate 5.02 GiB for an array with shape (400000, 1683)")

    monkeypatch.setattr(ingest, "features_and_windows", too_big)
    clip_id, job_id = _store(settings, session_factory, walk_bvh, fmt="bvh", name="bomb")
    _work(settings, session_factory)
    clip, job = _clip(session_factory, clip_id), _job(session_factory, job_id)
    assert (clip.status, job.status, job.attempts) == ("failed", "failed", 1)
    assert clip.error.startswith("bomb: ran out of memory") and "not retried" in clip.error
    assert "KINEMETRIC_MAX_FRAMES" in clip.error
