"""Ingest job: a stored upload becomes a ``ready`` clip with its features, or a ``failed`` one.

Payload: ``{"clip_id": <internal clip id>}`` (a public ``"c_…"`` id is accepted too); the job's
``clip_id`` column names the same clip. The handler reads the raw blob (and, for AMC, the ASF
skeleton blob), calls :func:`kinemetric.pipeline.extract_features`, and returns the write that the
worker runs with the job's completion: the features row and the descriptor vectors (upserts keyed
by the clip and the descriptor, so running a clip twice never duplicates its vectors), the clip
``ready`` with frames, fps, duration and the skeleton mapping, and a catalog version bump so API
replicas rebuild their index.

Descriptors computed (:func:`descriptors_needed`): the configured one (``Settings.descriptor``),
plus those search uses now when they differ (the active model's, the catalog's Euclidean one),
so a clip uploaded while a reindex runs is searchable under the old model as well as the new. The
``vgpd@1`` vector is always stored too: extraction computes VGPD whatever the descriptor.

A file that does not parse (:class:`~kinemetric.errors.MotionParseError`) is final: the job and
the clip end ``failed`` with the parser's message, which says where (line, column or frame).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from datetime import datetime

import numpy as np
from sqlalchemy.orm import Session

from kinemetric.errors import MotionParseError
from kinemetric.pipeline import ClipFeatures, FeatureConfig, extract_features
from service.blobstore import BlobNotFound
from service.db.models import Clip
from service.db.queue import Apply, ClaimedJob, begin_write
from service.db.repositories import (
    CatalogRepository,
    ClipRepository,
    JobRepository,
    ModelRepository,
)
from service.settings import Settings
from worker.jobs import FatalJobError, JobContext, LeaseLost

__all__ = [
    "FEATURE_CONFIG",
    "HANDLER",
    "IngestHandler",
    "descriptors_needed",
    "extract_vectors",
    "feature_config_version",
]

log = logging.getLogger(__name__)

#: The feature configuration of the service (every stored vector is comparable); the
#: descriptor of each extraction is set from it with ``dataclasses.replace``.
FEATURE_CONFIG = FeatureConfig()


def feature_config_version(config: FeatureConfig = FEATURE_CONFIG) -> str:
    """Return a short stable name of a feature configuration, stored beside each vector.

    Parameters
    ----------
    config : FeatureConfig
        The configuration.

    Returns
    -------
    str
        ``"fc-"`` and 12 hex digits of the hash of the fields that shape the frames (fps and
        body scaling): the descriptor is recorded with each vector instead, so the name of a
        configuration stays what it was before descriptors had names.
    """
    fields = {k: v for k, v in config.to_dict().items() if k in ("fps", "body_scale")}
    text = json.dumps(fields, sort_keys=True)
    return "fc-" + hashlib.sha256(text.encode()).hexdigest()[:12]


def descriptors_needed(session: Session, settings: Settings) -> list[str]:
    """Return the keys of the descriptors a newly ingested clip needs, configured one first.

    Parameters
    ----------
    session : Session
        A session on the service database (read only).
    settings : Settings
        Gives the configured descriptor.

    Returns
    -------
    list of str
        ``settings.descriptor``, then the active model's descriptor and the catalog's Euclidean
        descriptor when they differ from it (while a reindex migrates the library, searches
        still use those).
    """
    keys = [settings.descriptor]
    active = ModelRepository(session).active()
    for key in (active.descriptor if active else None, CatalogRepository(session).descriptor()):
        if key is not None and key not in keys:
            keys.append(key)
    return keys


def extract_vectors(
    data: bytes,
    *,
    format: str,
    skeleton: bytes | None,
    name: str,
    descriptors: list[str],
) -> tuple[ClipFeatures, dict[str, ClipFeatures | str]]:
    """Extract a clip's features for each descriptor.

    Parameters
    ----------
    data, skeleton : bytes
        The clip's file, and the ASF of an AMC clip.
    format, name : str
        Format and display name.
    descriptors : list of str
        Descriptor keys; the first is the one that must succeed.

    Returns
    -------
    first : ClipFeatures
        Features of ``descriptors[0]``.
    others : dict of str to ClipFeatures or str
        For each further descriptor, its features, or why they could not be computed (a
        descriptor of an older library version: the clip is then left out of searches under it).

    Raises
    ------
    MotionParseError
        When the file does not parse (under the first descriptor).
    """
    from kinemetric.features.descriptor import get_descriptor

    def extract(key: str) -> ClipFeatures:
        config = dataclasses.replace(FEATURE_CONFIG, descriptor=get_descriptor(key).name)
        return extract_features(data, format=format, skeleton=skeleton, name=name, config=config)

    first = extract(descriptors[0])
    others: dict[str, ClipFeatures | str] = {}
    for key in descriptors[1:]:
        if key == first.descriptor:
            continue
        try:
            others[key] = extract(key)
        except (ValueError, MotionParseError) as exc:  # unknown descriptor, or it refuses
            others[key] = f"{type(exc).__name__}: {exc}"
    return first, others


def _clip_for(session: Session, job: ClaimedJob, *, include_deleted: bool = False) -> Clip | None:
    ref = job.payload.get("clip_id", job.clip_id)
    repo = ClipRepository(session)
    if isinstance(ref, str) and ref.startswith("c_"):
        return repo.get_by_public_id(ref, include_deleted=include_deleted)
    if ref is None:
        raise FatalJobError(f"ingest job {job.public_id} names no clip (payload {job.payload})")
    return repo.get(int(ref), include_deleted=include_deleted)


class IngestHandler:
    """Turns a clip's stored file into its features."""

    def run(self, ctx: JobContext) -> Apply | None:
        """Parse the clip and extract its features; return the write of the results."""
        with ctx.session_factory() as session, begin_write(session):
            # Fenced, and in the transaction that marks the clip processing: a job cancelled
            # just after its claim must not leave its clip processing for ever.
            if not JobRepository(session).set_progress(
                ctx.job.id, ctx.job.worker_id, 0.0, "reading the file"
            ):
                raise LeaseLost(f"job {ctx.job.public_id}: no longer held (cancelled?)")
            clip = _clip_for(session, ctx.job, include_deleted=True)
            if clip is None or clip.is_deleted:
                if clip is not None:
                    ClipRepository(session).settle_deleted(clip, now=ctx.clock())
                log.info("job %s: the clip was deleted; nothing to ingest", ctx.job.public_id)
                return None
            clip_id, name, fmt = clip.id, clip.name, clip.format
            sha256, skeleton_sha = clip.sha256, clip.skeleton_sha256
            if clip.status in ("queued", "failed"):  # a ready clip stays searchable meanwhile
                ClipRepository(session).mark_processing(clip, now=ctx.clock())
            descriptors = descriptors_needed(session, ctx.settings)
        try:
            data = ctx.blobs.read_bytes(sha256)
            skeleton = ctx.blobs.read_bytes(skeleton_sha) if skeleton_sha else None
        except BlobNotFound as exc:
            raise FatalJobError(f"the stored file of clip {name!r} is missing: {exc}") from exc
        if fmt == "amc" and skeleton is None:
            raise FatalJobError(f"{name}: an AMC clip needs its ASF skeleton, and none was stored")
        try:
            features, others = extract_vectors(
                data, format=fmt, skeleton=skeleton, name=name, descriptors=descriptors
            )
        except MotionParseError as exc:
            raise FatalJobError(str(exc)) from exc
        vectors = {features.descriptor: features.vector}
        for key, other in others.items():
            if isinstance(other, str):
                log.warning("clip %s: no %s vector: %s", name, key, other)
            else:
                vectors[key] = other.vector
        ctx.check_interrupted()
        return _writer(clip_id, features, vectors, ctx.settings.descriptor)

    def on_failed(self, session: Session, job: ClaimedJob, error: str, now: datetime) -> None:
        """Mark the clip ``failed`` with the error, unless it is ready from an earlier run."""
        clip = _clip_for(session, job, include_deleted=True)
        if clip is not None and clip.status != "ready":
            ClipRepository(session).mark_failed(clip, error, now=now)


def _writer(
    clip_id: int, features: ClipFeatures, vectors: dict[str, np.ndarray], configured: str
) -> Apply:
    def apply(session: Session, now: datetime) -> None:
        clips = ClipRepository(session)
        clip = clips.get(clip_id, include_deleted=True)
        if clip is None or clip.is_deleted:  # deleted while it was being parsed
            if clip is not None:
                clips.settle_deleted(clip, now=now)
            return
        clips.upsert_features(
            clip_id,
            vgpd=features.vgpd,
            sketch=features.sketch,
            n_frames_used=features.n_frames_used,
            body_size_m=features.body_size_m,
            config_version=feature_config_version(),
            now=now,
            vectors=vectors,
        )
        # The first clip pins the Euclidean descriptor; later, only a reindex moves it.
        CatalogRepository(session).set_descriptor(configured, only_if_unset=True)
        clips.mark_ready(
            clip,
            frames=features.frames,
            fps=features.fps,
            duration_s=features.frames / features.fps if features.fps > 0 else 0.0,
            skeleton={"source_joints": features.source_joints, "mapped": dict(features.mapping)},
            now=now,
        )
        CatalogRepository(session).bump(now=now)

    return apply


HANDLER = IngestHandler()
