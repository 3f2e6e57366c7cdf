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
the clip end ``failed`` with the parser's message, which says where (line, column or frame). So is
a clip over ``KINEMETRIC_MAX_FRAMES`` (``ClipTooLongError``), one whose extraction runs out of
memory (never retried: the same file asks for the same memory), and one whose features the search
index could not hold (:func:`check_storable`).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Mapping
from datetime import datetime

import numpy as np
from sqlalchemy.orm import Session

from kinemetric.errors import ClipTooLongError, MotionParseError
from kinemetric.features.windows import Windows
from kinemetric.pipeline import (
    ClipFeatures,
    FeatureConfig,
    extract_features,
    features_and_windows,
    window_features,
)
from service.core.blobgc import ensure_blobs, lock_blobs
from service.core.blobstore import BlobNotFound, BlobStore
from service.core.db.enums import ClipStatus
from service.core.db.models import Clip
from service.core.db.queue import Apply, ClaimedJob, JobRepository, begin_write
from service.core.db.repositories import (
    VGPD_KEY,
    CatalogRepository,
    ClipRepository,
    ModelRepository,
)
from service.core.features import FEATURE_CONFIG
from service.core.features import feature_config as descriptor_config
from service.core.index import row_problem
from service.core.settings import Settings
from service.core.windows import (
    WINDOW_SPEC,
    WINDOWS_KEY,
    EncodedWindows,
    blob_contents,
    encode_windows,
    store_windows,
)
from worker.jobs import FatalJobError, JobContext, LeaseLost

__all__ = [
    "FEATURE_CONFIG",
    "HANDLER",
    "IngestHandler",
    "check_storable",
    "descriptors_needed",
    "extract_vectors",
    "extract_windows",
    "store_clip_windows",
    "feature_config",
    "feature_config_version",
]

log = logging.getLogger(__name__)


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


def feature_config(settings: Settings, descriptor: str | None = None) -> FeatureConfig:
    """Return the service's feature configuration with the frame cap of ``settings``.

    ``max_frames`` only refuses clips: it never changes the features of a clip it accepts, so
    :func:`feature_config_version` stays that of :data:`FEATURE_CONFIG`.

    Parameters
    ----------
    settings : Settings
        Gives ``max_frames`` (``KINEMETRIC_MAX_FRAMES``) and the configured descriptor.
    descriptor : str, optional
        The descriptor to compute; ``settings.descriptor`` (``KINEMETRIC_DESCRIPTOR``) by default.

    Returns
    -------
    FeatureConfig
        :func:`service.core.features.feature_config` of that descriptor and
        ``max_frames=settings.max_frames``.
    """
    return descriptor_config(descriptor or settings.descriptor, max_frames=settings.max_frames)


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
    max_frames: int | None = None,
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
    max_frames : int, optional
        The frame cap (``KINEMETRIC_MAX_FRAMES``).

    Returns
    -------
    first : ClipFeatures
        Features of ``descriptors[0]``.
    others : dict of str to ClipFeatures or str
        For each further descriptor, its features, or why they could not be computed (a
        descriptor of an older library version: the clip is then left out of searches under it).
        ``vgpd@1`` is never among them: every extraction gives the VGPD (``first.vgpd``).

    Raises
    ------
    MotionParseError
        When the file does not parse (under the first descriptor).
    ClipTooLongError
        When the clip has more than ``max_frames`` frames.
    """

    def extract(key: str) -> ClipFeatures:
        config = descriptor_config(key, max_frames=max_frames)
        return extract_features(data, format=format, skeleton=skeleton, name=name, config=config)

    first = extract(descriptors[0])
    others: dict[str, ClipFeatures | str] = {}
    for key in descriptors[1:]:
        if key in (first.descriptor, VGPD_KEY):
            continue
        try:
            others[key] = extract(key)
        except (ValueError, MotionParseError) as exc:  # unknown descriptor, or it refuses
            others[key] = f"{type(exc).__name__}: {exc}"
    return first, others


def extract_windows(
    data: bytes,
    *,
    format: str,
    skeleton: bytes | None,
    name: str,
    descriptors: list[str],
    max_frames: int | None = None,
    with_features: bool = True,
    with_sketch: bool = True,
) -> tuple[dict[str, ClipFeatures | str], dict[str, EncodedWindows | str]]:
    """Compute a clip's windows for each descriptor, and its features, parsing once per key.

    Parameters
    ----------
    data, skeleton, format, name, max_frames
        As for :func:`extract_vectors`.
    descriptors : list of str
        Descriptor keys; the first is the one that must succeed.
    with_features : bool, default True
        Also compute the clip's features (:func:`kinemetric.pipeline.features_and_windows`),
        else only its windows (a reindex of a clip whose vector is stored).
    with_sketch : bool, default True
        Compute the frame sketch with the first descriptor's features (ingestion stores it).

    Returns
    -------
    features : dict of str to ClipFeatures or str
        Per descriptor key, its features or why they could not be computed (empty without
        ``with_features``).
    windows : dict of str to EncodedWindows or str
        Per descriptor key, its encoded windows (not stored yet), or why they could not be
        computed (the clip is then left out of segment searches under it).

    Raises
    ------
    MotionParseError, ClipTooLongError
        When the first descriptor's computation refuses the file.
    ValueError
        For an unknown first descriptor.
    """
    features: dict[str, ClipFeatures | str] = {}
    windows: dict[str, EncodedWindows | str] = {}
    first: Windows | None = None
    for i, key in enumerate(descriptors):
        if i > 0 and key == VGPD_KEY and first is not None:
            derived = _vgpd_windows(descriptors[0], first)  # no parse: a block of the first
            if derived is not None:
                windows[key] = encode_windows(key, derived)
                continue
        try:
            config = descriptor_config(key, max_frames=max_frames)
            if with_features:
                clip, found = features_and_windows(
                    data,
                    format=format,
                    skeleton=skeleton,
                    name=name,
                    config=config,
                    spec=WINDOW_SPEC,
                    with_sketch=with_sketch and i == 0,
                    dtype=np.float32,  # what the blob stores: no float64 copy of the windows
                )
                features[clip.descriptor] = clip
            else:
                found = window_features(
                    data,
                    format=format,
                    skeleton=skeleton,
                    name=name,
                    config=config,
                    spec=WINDOW_SPEC,
                    dtype=np.float32,
                )
        except (ValueError, MotionParseError) as exc:
            if i == 0:
                raise  # the clip itself cannot be read: the caller fails it
            features[key] = windows[key] = f"{type(exc).__name__}: {exc}"
            continue
        if i == 0:
            first = found
        try:
            windows[config.descriptor_key] = encode_windows(config.descriptor_key, found)
        except ValueError as exc:  # a window not finite in float32: no windows, the clip stays
            windows[config.descriptor_key] = str(exc)
    return features, windows


def _vgpd_windows(first_key: str, first: Windows) -> Windows | None:
    """Return the ``vgpd@1`` windows as the ``vgpd`` block of another descriptor's, if any.

    ``vgpd@1`` is the VGPD alone, and descriptors that start with a ``vgpd`` block (``motion@1``)
    hold exactly those values there, so a clip needing both is parsed once.
    """
    from kinemetric.features.descriptor import get_descriptor

    try:
        spec = get_descriptor(first_key)
    except ValueError:
        return None
    block = spec.block_slices().get("vgpd")
    if block is None or block.stop - block.start != get_descriptor(VGPD_KEY).n_features:
        return None
    return Windows(first.start_s, first.end_s, first.scale_s, first.vectors[:, block])


def store_clip_windows(
    session: Session,
    blobs: BlobStore,
    clip_id: int,
    windows: dict[str, EncodedWindows],
    *,
    now: datetime,
) -> None:
    """Record a clip's stored windows in the caller's write transaction.

    The blobs were written before the transaction; under the blob lock (shared) any that the
    collector removed meanwhile is written again (:func:`service.core.blobgc.ensure_blobs`), so
    a committed reference always names a file.
    """
    if not windows:
        return
    lock_blobs(session, exclusive=False)
    ensure_blobs(blobs, blob_contents(windows))
    clips = ClipRepository(session)
    for key, enc in windows.items():
        clips.replace_windows(
            clip_id,
            key,
            windows=WINDOWS_KEY,
            sha256=enc.sha256,
            n_features=enc.n_features,
            size_bytes=enc.size_bytes,
            start_s=enc.start_s,
            end_s=enc.end_s,
            scale_s=enc.scale_s,
            now=now,
        )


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
            # a ready clip stays searchable meanwhile
            if clip.status in (ClipStatus.QUEUED, ClipStatus.FAILED):
                ClipRepository(session).mark_processing(clip, now=ctx.clock())
            descriptors = descriptors_needed(session, ctx.settings)
        try:
            data = ctx.blobs.read_bytes(sha256)
            skeleton = ctx.blobs.read_bytes(skeleton_sha) if skeleton_sha else None
        except BlobNotFound as exc:
            raise FatalJobError(f"the stored file of clip {name!r} is missing: {exc}") from exc
        if fmt == "amc" and skeleton is None:
            raise FatalJobError(f"{name}: an AMC clip needs its ASF skeleton, and none was stored")
        out_of_memory = False
        try:
            features, others, windows = _extract_all(
                data,
                format=fmt,
                skeleton=skeleton,
                name=name,
                descriptors=descriptors,
                max_frames=ctx.settings.max_frames,
            )
        except ClipTooLongError as exc:
            raise FatalJobError(f"{exc} (KINEMETRIC_MAX_FRAMES)") from exc
        except MotionParseError as exc:
            raise FatalJobError(str(exc)) from exc
        except MemoryError:
            out_of_memory = True  # raised below, once the failed attempt's arrays are freed
        if out_of_memory:
            raise FatalJobError(
                f"{name}: ran out of memory computing the features of this "
                f"{len(data):,}-byte {fmt} file; it is not retried (send a shorter clip, or "
                f"lower KINEMETRIC_MAX_FRAMES, now {ctx.settings.max_frames:,})"
            )
        vectors = {features.descriptor: features.vector}
        for key, other in others.items():
            if isinstance(other, str):
                log.warning("clip %s: no %s vector: %s", name, key, other)
            else:
                vectors[key] = other.vector
        check_storable(features, name, vectors)
        stored: dict[str, EncodedWindows] = {}
        for key, found in windows.items():
            if isinstance(found, str):
                log.warning("clip %s: no %s windows: %s", name, key, found)
            elif key in vectors or key == VGPD_KEY:
                stored[key] = store_windows(ctx.blobs, found)
        # The job's last word is what it did, not its first step ("reading the file" beside
        # "done 100%" in `kinemetric jobs` read as stuck).
        ctx.progress(
            0.95,
            f"features computed: {features.n_frames_used:,} frames at 30 fps, "
            f"{', '.join(sorted({*vectors, VGPD_KEY}))}"  # the VGPD is always stored
            + _windows_note(stored),
        )
        return _writer(clip_id, features, vectors, ctx.settings.descriptor, stored, ctx.blobs)

    def on_failed(self, session: Session, job: ClaimedJob, error: str, now: datetime) -> None:
        """Mark the clip ``failed`` with the error, unless it is ready from an earlier run."""
        clip = _clip_for(session, job, include_deleted=True)
        if clip is not None and clip.status != ClipStatus.READY:
            ClipRepository(session).mark_failed(clip, error, now=now)


def check_storable(
    features: ClipFeatures, name: str, vectors: Mapping[str, np.ndarray] | None = None
) -> None:
    """Refuse features the search index could not hold, so the clip fails instead of poisoning.

    A vector outside float32 range (a root coordinate of ``1e25`` in one frame gives a VGPD of
    about ``1e43``, finite in float64) would otherwise be stored ``ready`` and break every
    search; :func:`service.core.index.finite_rows` gives the bounds.

    Parameters
    ----------
    features : ClipFeatures
        What :func:`~kinemetric.pipeline.extract_features` returned.
    name : str
        The clip's name, for the message.
    vectors : mapping of str to ndarray of shape (n_features,), optional
        The vectors of other descriptors about to be stored with it, by descriptor key.

    Raises
    ------
    FatalJobError
        Naming the vector and the first bad value.
    """
    checked = [("VGPD", features.vgpd), (f"{features.descriptor} vector", features.vector)]
    for key, vector in (vectors or {}).items():
        if key not in (VGPD_KEY, features.descriptor):
            checked.append((f"{key} vector", vector))
    for what, vector in checked:
        problem = row_problem(vector)
        if problem is not None:
            raise FatalJobError(
                f"{name}: the clip's {what} cannot be searched: {problem}; the file most likely "
                "holds an absurd coordinate or offset"
            )
    stored = features.require_sketch()  # ingestion always computes it
    with np.errstate(over="ignore", invalid="ignore"):
        sketch = np.asarray(stored, dtype=np.float32)
    if not np.isfinite(sketch).all():
        raise FatalJobError(
            f"{name}: the clip's frame sketch is not finite in float32 (its features reach "
            f"{float(np.nanmax(np.abs(np.asarray(stored, dtype=np.float64)))):.3g}); "
            "the file most likely holds an absurd coordinate or offset"
        )


def _extract_all(
    data: bytes,
    *,
    format: str,
    skeleton: bytes | None,
    name: str,
    descriptors: list[str],
    max_frames: int | None,
) -> tuple[ClipFeatures, dict[str, ClipFeatures | str], dict[str, EncodedWindows | str]]:
    """Features of the first descriptor, of the others, and windows of each (one parse each)."""
    found, windows = extract_windows(
        data,
        format=format,
        skeleton=skeleton,
        name=name,
        descriptors=descriptors,
        max_frames=max_frames,
    )
    first = found[next(iter(found))]
    if isinstance(first, str):  # pragma: no cover - the first descriptor raises instead
        raise FatalJobError(first)
    others = {k: v for k, v in found.items() if k not in (first.descriptor, VGPD_KEY)}
    return first, others, windows


def _windows_note(stored: dict[str, EncodedWindows]) -> str:
    if not stored:
        return "; no windows"
    n = max(e.n_windows for e in stored.values())
    size = sum(e.size_bytes for e in stored.values())
    return f"; {n:,} windows ({size / 1e6:.1f} MB)"


def _writer(
    clip_id: int,
    features: ClipFeatures,
    vectors: dict[str, np.ndarray],
    configured: str,
    windows: dict[str, EncodedWindows] | None = None,
    blobs: BlobStore | None = None,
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
            sketch=features.require_sketch(),
            n_frames_used=features.n_frames_used,
            body_size_m=features.body_size_m,
            config_version=feature_config_version(),
            now=now,
            vectors=vectors,
        )
        if windows and blobs is not None:
            store_clip_windows(session, blobs, clip_id, windows, now=now)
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
