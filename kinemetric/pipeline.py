"""From a motion file to what ingestion stores per clip (ARCHITECTURE.md "Per-clip features").

``extract_features`` parses the clip, maps it onto the 15 canonical joints, resamples it to 30 fps
by frame decimation, computes the raw (body-size scaled) GPD of every kept frame in bounded chunks
(:mod:`kinemetric.features.stats`), and keeps: the raw vector of the configured clip descriptor
(:mod:`kinemetric.features.descriptor`), the VGPD, and the clip's quantile sketch. Normalisation is
a per-feature scale fitted later on the training clips
(:func:`kinemetric.features.descriptor.fit_descriptor_scale`), so the frames are never needed
again.

Every clip is checked before its features are computed: joint positions must be finite and within
:data:`MAX_ABS_POSITION_M` of the origin (a larger value is a corrupt file, not a capture), the clip
must move (identical frames have no motion, like a single frame), and it must fit the frame budget
(``FeatureConfig.max_frames``, :class:`~kinemetric.errors.ClipTooLongError`). The stored vector must
be finite and within float32 range, since the search index holds float32.

Examples
--------
>>> resample_indices(9, 120.0).tolist()          # every 4th frame of a 120 fps clip
[0, 4, 8]
>>> resample_indices(5, 25.0).tolist()           # below 30 fps every frame is kept
[0, 1, 2, 3, 4]
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from kinemetric.errors import ClipTooLongError, MotionParseError
from kinemetric.features.descriptor import DEFAULT_DESCRIPTOR, compute_descriptor, get_descriptor
from kinemetric.features.gpd import estimate_body_size
from kinemetric.features.stats import FrameStatistics, frame_statistics
from kinemetric.features.windows import (
    DEFAULT_WINDOWS,
    Windows,
    WindowSpec,
    compute_clip_and_windows,
    compute_windows,
)
from kinemetric.io import CanonicalMotion, load_motion, sniff_format, to_canonical
from kinemetric.io.joints import npz_frame_count

__all__ = [
    "MAX_ABS_POSITION_M",
    "MAX_DECIMATION",
    "ClipFeatures",
    "FeatureConfig",
    "canonical_positions",
    "extract_features",
    "features_and_windows",
    "features_and_windows_from_canonical",
    "features_from_canonical",
    "frames_upper_bound",
    "resample_indices",
    "window_features",
    "windows_from_canonical",
]

Source = str | os.PathLike | bytes | bytearray | memoryview

# A body size below this (metres) means the mapped joints collapse: body scaling is impossible.
_MIN_BODY_SIZE_M = 1e-6

#: Largest joint coordinate accepted, in metres (a capture volume is tens of metres; 100 km is a
#: corrupt or hostile file, and its squares would overflow float32 in the index).
MAX_ABS_POSITION_M = 1e5

# Largest absolute value of a stored vector: float32's range, with a margin for the scale.
_MAX_ABS_FEATURE = 1e30
#: With ``FeatureConfig.max_frames`` set, a text file holding more than ``max_frames`` times this
#: many frames is refused before parsing (a 120 fps file decimated to 30 fps keeps every 4th).
MAX_DECIMATION = 4

# A clip whose joints move less than this (metres) over all its frames does not move.
_MIN_MOTION_M = 1e-9


@dataclass(frozen=True)
class FeatureConfig:
    """How a clip is turned into features.

    Parameters
    ----------
    fps : float, default 30.0
        Target frame rate; faster clips are decimated to it (METHOD.md sec 1), slower ones keep
        every frame.
    body_scale : bool, default True
        Divide every length feature by the clip's body size H (METHOD.md sec 3).
    descriptor : str, default DEFAULT_DESCRIPTOR
        Name of the clip descriptor to compute (:data:`kinemetric.features.descriptor.DESCRIPTORS`).
    max_frames : int or None, default None
        Most frames accepted after resampling; a longer clip raises
        :class:`~kinemetric.errors.ClipTooLongError`, and :func:`extract_features` refuses a BVH
        or AMC file that can hold more than ``MAX_DECIMATION * max_frames`` frames before parsing
        it (:func:`frames_upper_bound`), so that memory stays bounded. None: no limit.
    """

    fps: float = 30.0
    body_scale: bool = True
    descriptor: str = DEFAULT_DESCRIPTOR
    max_frames: int | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.fps, int | float) and math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps={self.fps!r} must be a positive finite number")
        get_descriptor(self.descriptor)  # raises for an unknown name
        if self.max_frames is not None and not (
            isinstance(self.max_frames, int) and self.max_frames >= 2
        ):
            raise ValueError(f"max_frames={self.max_frames!r} must be an integer >= 2 or None")

    @property
    def descriptor_key(self) -> str:
        """``"name@version"`` of the descriptor."""
        return get_descriptor(self.descriptor).key

    def to_dict(self) -> dict[str, object]:
        """Return the fields as a plain dict (for JSON and NPZ metadata)."""
        return dataclasses.asdict(self)


@dataclass(frozen=True, eq=False)
class ClipFeatures:
    """What ingestion stores for one clip.

    Parameters
    ----------
    descriptor : str
        Key (``"name@version"``) of the descriptor of ``vector``.
    vector : ndarray of shape (n_descriptor_features,)
        float64 raw descriptor vector (:func:`kinemetric.features.descriptor.compute_descriptor`);
        for ``vgpd`` it equals ``vgpd``.
    vgpd : ndarray of shape (n_features,)
        float64 population variance over time of the raw GPD (body-size scaled when
        ``config.body_scale``), after resampling to ``config.fps``.
    sketch : ndarray of shape (n_levels, n_features) or None
        float32 per-feature quantiles of the raw GPD over the kept frames at ``SKETCH_LEVELS``
        (level 0 = min, last = max); None when computed with ``with_sketch=False`` (a query,
        which is never stored: :meth:`require_sketch` refuses it where a sketch is needed).
    n_frames_used : int
        Frames after resampling (the clip's weight in merged percentiles).
    frames : int
        Frames in the file.
    fps : float
        Frame rate of the file.
    format : str
        Format name (``"bvh"``, ``"amc"``, ``"c3d"``, ``"joints"``).
    mapping : dict of str to str
        Canonical joint name -> source joint name.
    source_joints : int
        Number of joints of the file's own skeleton.
    body_size_m : float
        Body size H in metres (median over the kept frames), whether or not it was applied.
    """

    descriptor: str
    vector: np.ndarray
    vgpd: np.ndarray
    sketch: np.ndarray | None
    n_frames_used: int
    frames: int
    fps: float
    format: str
    mapping: dict[str, str]
    source_joints: int
    body_size_m: float

    def require_sketch(self) -> np.ndarray:
        """Return :attr:`sketch`, which storing or fitting a normalisation needs.

        Returns
        -------
        ndarray of shape (n_levels, n_features)
            The float32 sketch.

        Raises
        ------
        ValueError
            When the features were computed with ``with_sketch=False``.
        """
        if self.sketch is None:
            raise ValueError(
                "these features were computed with with_sketch=False (a query's): they have no "
                "frame sketch to store or fit a normalisation on"
            )
        return self.sketch


def resample_indices(n_frames: int, fps: float, target_fps: float = 30.0) -> np.ndarray:
    """Frames kept when resampling a clip to ``target_fps`` by decimation.

    Parameters
    ----------
    n_frames : int
        Frames in the clip.
    fps : float
        The clip's frame rate.
    target_fps : float, default 30.0
        The rate to reach.

    Returns
    -------
    ndarray of shape (n_kept,)
        Increasing frame indices. At or below ``target_fps`` every frame is kept. Above it, the
        frame nearest to each instant ``k / target_fps`` (``k = 0, 1, ...`` within the clip) is
        kept, ties going to the later frame; for an integer ratio this is exactly every
        ``fps / target_fps``-th frame (120 -> 30 fps: frames 0, 4, 8, ...).
    """
    if n_frames < 0:
        raise ValueError(f"n_frames={n_frames!r} must be >= 0")
    for name, value in (("fps", fps), ("target_fps", target_fps)):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name}={value!r} must be a positive finite number")
    if fps <= target_fps or n_frames == 0:
        return np.arange(n_frames)
    ratio = fps / target_fps
    n_kept = int(math.floor((n_frames - 1) / ratio + 1e-9)) + 1
    idx = np.floor(np.arange(n_kept) * ratio + 0.5).astype(np.intp)
    return np.minimum(idx, n_frames - 1)


def _resampled(canonical: CanonicalMotion, fps: float, target_fps: float) -> np.ndarray:
    return canonical.positions[resample_indices(canonical.n_frames, fps, target_fps)]


def _prepared(
    canonical: CanonicalMotion, config: FeatureConfig
) -> tuple[np.ndarray, float, float, float]:
    """Resample and check a clip: ``(positions, body_size_m, length_scale, kept_fps)``.

    Raises what :func:`features_from_canonical` documents (frame budget, too few frames,
    non-finite or absurd positions, no body size, no motion).
    """
    source = canonical.source
    where = source.name or "<clip>"
    if canonical.n_frames == 0:
        raise MotionParseError("the clip has no frames", path=where)
    kept = resample_indices(canonical.n_frames, canonical.fps, config.fps)
    if config.max_frames is not None and kept.size > config.max_frames:
        raise ClipTooLongError(
            f"the clip has {kept.size} frames after resampling to {config.fps:g} fps "
            f"({canonical.n_frames} at {canonical.fps:g} fps); at most {config.max_frames} are "
            "accepted: cut it into shorter clips",
            path=where,
        )
    positions = canonical.positions[kept]  # (n_kept, 15, 3)
    if positions.shape[0] < 2:  # one pose has no motion: its VGPD would be all zeros
        raise MotionParseError(
            f"the clip has {canonical.n_frames} frame(s) at {canonical.fps:g} fps, "
            f"{positions.shape[0]} after resampling to {config.fps:g} fps: a motion needs at "
            "least 2",
            path=where,
        )
    _check_finite_positions(positions, kept, where)
    body_size = estimate_body_size(positions)
    if config.body_scale and not body_size >= _MIN_BODY_SIZE_M:
        raise MotionParseError(
            f"body size {body_size:.3g} m: the canonical joints collapse to a point, so the "
            "lengths cannot be body-scaled (map the skeleton with mapping= or turn off body_scale)",
            path=where,
        )
    _check_moves(positions, where)
    scale = body_size if config.body_scale else 1.0
    kept_fps = min(float(canonical.fps), float(config.fps))
    return positions, float(body_size), float(scale), kept_fps


def features_from_canonical(
    canonical: CanonicalMotion, config: FeatureConfig = FeatureConfig(), *, with_sketch: bool = True
) -> ClipFeatures:
    """Compute a clip's stored features from its canonical joints.

    Parameters
    ----------
    canonical : CanonicalMotion
        The clip on the 15 canonical joints (from :func:`kinemetric.io.to_canonical`).
    config : FeatureConfig, optional
        Resampling, body-size scaling, descriptor and frame budget.
    with_sketch : bool, default True
        Compute the frame sketch. Every stored clip needs it (the normalisation is fitted on the
        sketches); a query does not, and skipping it saves the per-feature sort of its frames
        (about a sixth of a 600-frame clip's time, docs/BENCHMARKS.md).

    Returns
    -------
    ClipFeatures
        Descriptor vector, VGPD, sketch (None without ``with_sketch``) and the clip's metadata.

    Raises
    ------
    ClipTooLongError
        When the clip has more than ``config.max_frames`` frames after resampling.
    MotionParseError
        When the clip has fewer than 2 frames after resampling (a single pose has no motion), its
        frames are all the same pose, a joint position is not finite or absurdly far (naming the
        frame), its joints collapse to a point (no body size), or its vector leaves float32 range.
    """
    positions, body_size, scale, kept_fps = _prepared(canonical, config)
    stats = frame_statistics(positions, length_scale_m=scale, with_sketch=with_sketch)
    return _clip_features(canonical, config, positions, body_size, scale, kept_fps, stats)


def _clip_features(
    canonical: CanonicalMotion,
    config: FeatureConfig,
    positions: np.ndarray,
    body_size: float,
    scale: float,
    kept_fps: float,
    stats: FrameStatistics,
) -> ClipFeatures:
    """Assemble and check a clip's :class:`ClipFeatures` from its frame statistics."""
    where = canonical.source.name or "<clip>"
    source = canonical.source
    desc = get_descriptor(config.descriptor)
    vector = compute_descriptor(desc, stats, positions, scale, kept_fps)
    for name, values in (("descriptor", vector), ("VGPD", stats.variance)):
        bad = ~(np.abs(values) <= _MAX_ABS_FEATURE)  # also catches NaN
        if bad.any():
            raise MotionParseError(
                f"the clip's {name} has {int(bad.sum())} value(s) that are not finite or beyond "
                f"{_MAX_ABS_FEATURE:g} (feature {int(np.argmax(bad))}): the joint positions are "
                "inconsistent",
                path=where,
            )
    return ClipFeatures(
        descriptor=desc.key,
        vector=vector,
        vgpd=stats.variance,
        sketch=stats.sketch,
        n_frames_used=int(positions.shape[0]),
        frames=canonical.n_frames,
        fps=float(canonical.fps),
        format=source.format,
        mapping=dict(canonical.mapping),
        source_joints=source.n_joints,
        body_size_m=float(body_size),
    )


def _check_vectors(values: np.ndarray, what: str, where: str) -> None:
    """Refuse values that are not finite or leave float32 range (the index holds float32)."""
    # Two reductions prove every value in range (a NaN makes max and min NaN, which compare
    # False); only a bad array pays for the element-wise mask (228 MB of float64 windows in a
    # 10-minute take: 0.08 s against 0.02).
    if values.size == 0 or (values.max() <= _MAX_ABS_FEATURE and values.min() >= -_MAX_ABS_FEATURE):
        return
    bad = ~(np.abs(values) <= _MAX_ABS_FEATURE)  # also catches NaN
    if bad.any():
        raise MotionParseError(
            f"the clip's {what} has {int(bad.sum())} value(s) that are not finite or beyond "
            f"{_MAX_ABS_FEATURE:g}: the joint positions are inconsistent",
            path=where,
        )


def windows_from_canonical(
    canonical: CanonicalMotion,
    config: FeatureConfig = FeatureConfig(),
    spec: WindowSpec = DEFAULT_WINDOWS,
    *,
    dtype: type[np.floating] = np.float64,
) -> Windows:
    """Compute the window vectors of a take from its canonical joints (segment search).

    Parameters
    ----------
    canonical : CanonicalMotion
        The take on the 15 canonical joints.
    config : FeatureConfig, optional
        Resampling, body-size scaling, descriptor and frame budget, exactly as for
        :func:`features_from_canonical` (the same checks and errors).
    spec : WindowSpec, default DEFAULT_WINDOWS
        Window scales and stride (:mod:`kinemetric.features.windows`).
    dtype : {np.float64, np.float32}, default np.float64
        Type of the window vectors (computed in float64 and rounded once either way).

    Returns
    -------
    Windows
        Times in seconds of the resampled take, raw descriptor vectors.

    Raises
    ------
    ClipTooLongError, MotionParseError
        As :func:`features_from_canonical`.
    """
    positions, _, scale, kept_fps = _prepared(canonical, config)
    windows = compute_windows(positions, scale, kept_fps, config.descriptor, spec, dtype=dtype)
    _check_vectors(windows.vectors, "window descriptors", canonical.source.name or "<clip>")
    return windows


def _check_finite_positions(positions: np.ndarray, kept: np.ndarray, where: str) -> None:
    """Refuse non-finite or absurd joint positions, naming the file's frame."""
    bad = ~(np.abs(positions) <= MAX_ABS_POSITION_M)  # (n, 15, 3); NaN compares False
    if bad.any():
        i = int(np.argmax(bad.any(axis=(1, 2))))
        value = float(positions[i][bad[i]][0])
        raise MotionParseError(
            f"a joint position is {value:g} m, which is not finite or beyond "
            f"{MAX_ABS_POSITION_M:g} m from the origin: the file is corrupt",
            path=where,
            frame=int(kept[i]),
        )


def _check_moves(positions: np.ndarray, where: str) -> None:
    """Refuse a clip whose frames all hold the same pose (a T-pose: no motion to describe)."""
    spread = positions.max(axis=0) - positions.min(axis=0)  # (15, 3)
    if not float(spread.max()) > _MIN_MOTION_M:
        raise MotionParseError(
            f"all {positions.shape[0]} frames hold the same pose: a still clip has no motion to "
            "describe (a motion needs at least 2 different frames)",
            path=where,
        )


def frames_upper_bound(data: bytes, format: str | None = None) -> int | None:
    """Most frames a motion file's bytes can hold, counted without parsing them.

    Text formats can spend as little as two bytes a frame (a one-channel skeleton), so a small
    file can ask for millions of frames, each of which the reader turns into a pose of every joint.
    This bound lets a caller refuse such a file before the reader allocates anything.

    Parameters
    ----------
    data : bytes
        The file.
    format : str, optional
        Its format (told from the content when not given).

    Returns
    -------
    int or None
        For BVH the lines after the ``Frame Time`` line (after ``MOTION`` when it is missing),
        for AMC the file's lines (every frame starts a line): at least the number of frames. For
        an NPZ joint array the frames its ``positions`` header declares (a compressed array can
        declare far more than its bytes: read without inflating it). None for C3D and JSON,
        whose frames cost at least two bytes per coordinate of every point.
    """
    fmt = format or sniff_format(data)
    if fmt == "bvh":
        at = data.find(b"MOTION")
        if at < 0:
            return None
        header = data.find(b"Frame Time", at)  # frame lines start on the line after it
        start = data.find(b"\n", header) if header >= 0 else at
        if start < 0:
            return 0
        return data.count(b"\n", start + 1) + (0 if data.endswith(b"\n") else 1)
    if fmt == "amc":
        return data.count(b"\n") + 1
    if fmt == "joints":
        return npz_frame_count(data)
    return None


def _load_canonical(
    source: Source,
    *,
    format: str | None,
    skeleton: Source | None,
    mapping: Mapping[str, str] | None,
    name: str | None,
    fps: float | None,
    max_frames: int | None = None,
) -> CanonicalMotion:
    if max_frames is not None:
        if isinstance(source, bytes | bytearray | memoryview):
            data = source
        else:
            with open(source, "rb") as fh:
                data = fh.read()
            name = name or os.path.basename(os.fspath(source))  # messages keep the file name
        bound = frames_upper_bound(bytes(data), format)
        if bound is not None and bound > max_frames * MAX_DECIMATION:
            where = name or "<bytes>"
            raise ClipTooLongError(
                f"the file holds up to {bound} frames; at most {max_frames} are accepted after "
                f"resampling to 30 fps ({max_frames * MAX_DECIMATION} in the file at 120 fps): "
                "cut it into shorter clips",
                path=where,
            )
        source = data
    motion = load_motion(source, format, skeleton, fps=fps, name=name)
    return to_canonical(motion, mapping)


def extract_features(
    source: Source,
    *,
    format: str | None = None,
    skeleton: Source | None = None,
    mapping: Mapping[str, str] | None = None,
    name: str | None = None,
    fps: float | None = None,
    config: FeatureConfig = FeatureConfig(),
    with_sketch: bool = True,
) -> ClipFeatures:
    """Parse a clip and compute what ingestion stores for it.

    Parameters
    ----------
    source : str, path-like or bytes
        The motion file.
    format : {"bvh", "amc", "c3d", "joints"}, optional
        Told from the content when not given.
    skeleton : str, path-like or bytes, optional
        The ASF skeleton of an AMC clip.
    mapping : mapping of str to str, optional
        Canonical joint name -> source joint name, overriding the name search.
    name : str, optional
        Clip name for messages (the file name when ``source`` is a path).
    fps : float, optional
        The file's frame rate, when the file has none (AMC: 120 is assumed) or it is wrong.
    config : FeatureConfig, optional
        Resampling and body-size scaling.
    with_sketch : bool, default True
        Compute the frame sketch (:func:`features_from_canonical`); a query passes False.

    Returns
    -------
    ClipFeatures
        VGPD, sketch and metadata (ARCHITECTURE.md "Per-clip features").

    Raises
    ------
    MotionParseError
        The format's own subclass for malformed content, ``SkeletonMappingError`` when the 15
        joints cannot be found, or a clip without frames or body size.
    OSError
        When a path cannot be read.
    """
    canonical = _load_canonical(
        source,
        format=format,
        skeleton=skeleton,
        mapping=mapping,
        name=name,
        fps=fps,
        max_frames=config.max_frames,
    )
    return features_from_canonical(canonical, config, with_sketch=with_sketch)


def canonical_positions(
    source: Source,
    *,
    format: str | None = None,
    skeleton: Source | None = None,
    mapping: Mapping[str, str] | None = None,
    name: str | None = None,
    fps: float = 30.0,
    file_fps: float | None = None,
    max_frames: int | None = None,
) -> CanonicalMotion:
    """Load the 15 canonical joints of a clip, decimated to ``fps``: what a viewer draws.

    Parameters
    ----------
    source : str, path-like or bytes
        The motion file.
    format, skeleton, mapping, name
        As for :func:`extract_features`.
    fps : float, default 30.0
        Rate to decimate to (slower clips keep every frame).
    file_fps : float, optional
        The file's frame rate, when the file has none or it is wrong.
    max_frames : int, optional
        Most frames after decimation (``FeatureConfig.max_frames``); a text or NPZ file that
        can hold more than ``MAX_DECIMATION`` times as many is refused before parsing.

    Returns
    -------
    CanonicalMotion
        ``positions`` (n_kept, 15, 3) in metres, Y-up, and the resulting ``fps``.

    Raises
    ------
    ClipTooLongError
        Over ``max_frames``.
    """
    canonical = _load_canonical(
        source, format=format, skeleton=skeleton, mapping=mapping, name=name, fps=file_fps,
        max_frames=max_frames,
    )  # fmt: skip
    positions = _resampled(canonical, canonical.fps, fps)
    if max_frames is not None and positions.shape[0] > max_frames:
        raise ClipTooLongError(
            f"the clip has {positions.shape[0]} frames at {fps:g} fps; at most {max_frames} are "
            "accepted: cut it into shorter clips",
            path=name or "<bytes>",
        )
    kept_fps = min(canonical.fps, fps) if canonical.n_frames > 1 else canonical.fps
    return dataclasses.replace(
        canonical, positions=np.ascontiguousarray(positions), fps=float(kept_fps)
    )


def window_features(
    source: Source,
    *,
    format: str | None = None,
    skeleton: Source | None = None,
    mapping: Mapping[str, str] | None = None,
    name: str | None = None,
    fps: float | None = None,
    config: FeatureConfig = FeatureConfig(),
    spec: WindowSpec = DEFAULT_WINDOWS,
    dtype: type[np.floating] = np.float64,
) -> Windows:
    """Parse a take and compute its window vectors (segment search).

    Parameters
    ----------
    source, format, skeleton, mapping, name, fps, config
        As for :func:`extract_features` (the same frame budget: ``config.max_frames`` is checked
        before parsing a text file and after resampling).
    spec : WindowSpec, default DEFAULT_WINDOWS
        Window scales and stride.
    dtype : {np.float64, np.float32}, default np.float64
        Type of the window vectors (:func:`windows_from_canonical`).

    Returns
    -------
    Windows
        :func:`windows_from_canonical` of the parsed take.
    """
    canonical = _load_canonical(
        source,
        format=format,
        skeleton=skeleton,
        mapping=mapping,
        name=name,
        fps=fps,
        max_frames=config.max_frames,
    )
    return windows_from_canonical(canonical, config, spec, dtype=dtype)


def features_and_windows(
    source: Source,
    *,
    format: str | None = None,
    skeleton: Source | None = None,
    mapping: Mapping[str, str] | None = None,
    name: str | None = None,
    fps: float | None = None,
    config: FeatureConfig = FeatureConfig(),
    spec: WindowSpec = DEFAULT_WINDOWS,
    with_sketch: bool = True,
    dtype: type[np.floating] = np.float64,
) -> tuple[ClipFeatures, Windows]:
    """Parse a take once and compute both its clip features and its window vectors.

    Parameters
    ----------
    source, format, skeleton, mapping, name, fps, config, with_sketch
        As for :func:`extract_features`.
    spec : WindowSpec, default DEFAULT_WINDOWS
        Window scales and stride.
    dtype : {np.float64, np.float32}, default np.float64
        Type of the window vectors (:func:`windows_from_canonical`).

    Returns
    -------
    ClipFeatures
        What :func:`extract_features` returns.
    Windows
        What :func:`window_features` returns.
    """
    canonical = _load_canonical(
        source,
        format=format,
        skeleton=skeleton,
        mapping=mapping,
        name=name,
        fps=fps,
        max_frames=config.max_frames,
    )
    return features_and_windows_from_canonical(
        canonical, config, spec, with_sketch=with_sketch, dtype=dtype
    )


def features_and_windows_from_canonical(
    canonical: CanonicalMotion,
    config: FeatureConfig = FeatureConfig(),
    spec: WindowSpec = DEFAULT_WINDOWS,
    *,
    with_sketch: bool = True,
    dtype: type[np.floating] = np.float64,
) -> tuple[ClipFeatures, Windows]:
    """Compute the clip features and window vectors of a take in one GPD pass over its frames.

    Parameters
    ----------
    canonical : CanonicalMotion
        The take on the 15 canonical joints.
    config, spec, with_sketch
        As for :func:`features_and_windows`.
    dtype : {np.float64, np.float32}, default np.float64
        Type of the window vectors (computed in float64 and rounded once either way).

    Returns
    -------
    ClipFeatures
        As :func:`features_from_canonical` gives them, to round-off (the take's statistics come
        from the same chunks; :func:`kinemetric.features.windows.compute_clip_and_windows`).
    Windows
        As :func:`windows_from_canonical`.
    """
    positions, body_size, scale, kept_fps = _prepared(canonical, config)
    stats, windows = compute_clip_and_windows(
        positions, scale, kept_fps, config.descriptor, spec, with_sketch=with_sketch, dtype=dtype
    )
    clip = _clip_features(canonical, config, positions, body_size, scale, kept_fps, stats)
    _check_vectors(windows.vectors, "window descriptors", canonical.source.name or "<clip>")
    return clip, windows
