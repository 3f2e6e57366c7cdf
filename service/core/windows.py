"""The time windows of stored clips (segment search, issue 16): computing, encoding, storing.

Ingestion (``worker.jobs.ingest``) and the reindex job (``worker.jobs.reindex``) compute each
clip's windows with the library (:func:`kinemetric.pipeline.features_and_windows`, under the one
feature configuration of :mod:`service.core.features` and :data:`WINDOW_SPEC`), store the raw
window vectors as one ``.npy`` blob per clip and descriptor (little-endian float32,
``(n_windows, n_features)``) and the windows' times as ``clip_window`` rows. The search index
reads them back (:func:`decode_vectors`) and embeds them under the model of its snapshot.

A query by a time range of a stored clip (:func:`range_vector_of` of its :func:`take_frames`) is
the window vector of exactly that range, computed from the clip's stored file as a window of the
take is: the take's frames resampled to 30 fps, its body size, the range's frames only.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from kinemetric.features.windows import DEFAULT_WINDOWS, Windows, WindowSpec
from service.core.blobstore import BlobStore
from service.core.refine import TakeFrames

__all__ = [
    "MIN_RANGE_FRAMES",
    "WINDOW_SPEC",
    "WINDOWS_KEY",
    "EncodedWindows",
    "decode_vectors",
    "encode_windows",
    "range_frames",
    "range_vector_of",
    "store_windows",
    "take_frames",
    "window_layout_key",
]

WINDOW_SPEC: WindowSpec = DEFAULT_WINDOWS
"""The window layout of every stored clip (the library's default: 1, 2 and 4 s, stride 1/4)."""

MIN_RANGE_FRAMES = 2
"""Fewest frames (at 30 fps) of a query range: a motion needs two different frames."""


def window_layout_key(spec: WindowSpec) -> str:
    """Return the short stable name of a window layout, stored with each clip's windows.

    Parameters
    ----------
    spec : WindowSpec
        Scales and stride.

    Returns
    -------
    str
        ``"w1+2+4s/0.25"`` for scales of 1, 2 and 4 s and a stride of a quarter window.
    """
    scales = "+".join(f"{s:g}" for s in spec.scales_s)
    return f"w{scales}s/{spec.stride_frac:g}"


WINDOWS_KEY: str = window_layout_key(WINDOW_SPEC)
"""Key of :data:`WINDOW_SPEC`: windows stored under another key are computed again by a reindex."""


@dataclass(frozen=True, eq=False)
class EncodedWindows:
    """One clip's windows under one descriptor, ready to store.

    Attributes
    ----------
    descriptor : str
        The descriptor's key.
    data : bytes or None
        The ``.npy`` file of the raw vectors (float32), None when there is no window.
    sha256 : str or None
        Its blob name once stored (:func:`store_windows`).
    n_features : int
        Length of each vector.
    start_s, end_s, scale_s : ndarray of shape (n_windows,)
        float64 times in seconds.
    """

    descriptor: str
    data: bytes | None
    n_features: int
    start_s: np.ndarray
    end_s: np.ndarray
    scale_s: np.ndarray
    sha256: str | None = None

    @property
    def n_windows(self) -> int:
        """Number of windows."""
        return int(self.start_s.shape[0])

    @property
    def size_bytes(self) -> int:
        """Size of the blob in bytes (0 without windows)."""
        return 0 if self.data is None else len(self.data)


def encode_windows(descriptor: str, windows: Windows) -> EncodedWindows:
    """Encode a clip's windows for storage: float32 ``.npy`` vectors and float64 times.

    Parameters
    ----------
    descriptor : str
        The descriptor's key.
    windows : Windows
        What the library computed.

    Returns
    -------
    EncodedWindows
        Not stored yet (``sha256`` None).

    Raises
    ------
    ValueError
        When a vector is not finite in float32 (the index could not rank it).
    """
    vectors = np.asarray(windows.vectors)
    if vectors.ndim != 2 or vectors.shape[0] != len(windows):
        raise ValueError(
            f"window vectors of shape {vectors.shape} do not match {len(windows)} windows"
        )
    with np.errstate(over="ignore", invalid="ignore"):
        v32 = np.ascontiguousarray(vectors, dtype="<f4")
    if not np.all(np.isfinite(v32)):
        bad = int(np.flatnonzero(~np.isfinite(v32).all(axis=1))[0])
        raise ValueError(
            f"window {bad} ({float(windows.start_s[bad]):.2f}-{float(windows.end_s[bad]):.2f} s) "
            "has a vector that is not finite in float32"
        )
    data = None
    if v32.shape[0]:  # the .npy header, then the values copied once (np.save copies them twice)
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(v32))
        data = b"".join([buf.getvalue(), v32.data.cast("B")])
    return EncodedWindows(
        descriptor=descriptor,
        data=data,
        n_features=int(v32.shape[1]),
        start_s=np.asarray(windows.start_s, dtype=np.float64).copy(),
        end_s=np.asarray(windows.end_s, dtype=np.float64).copy(),
        scale_s=np.asarray(windows.scale_s, dtype=np.float64).copy(),
    )


def store_windows(blobs: BlobStore, encoded: EncodedWindows) -> EncodedWindows:
    """Write the vectors' blob (content-addressed); return the windows with their ``sha256``."""
    if encoded.data is None:
        return encoded
    sha256, _ = blobs.put_bytes(encoded.data)
    return EncodedWindows(
        descriptor=encoded.descriptor,
        data=encoded.data,
        n_features=encoded.n_features,
        start_s=encoded.start_s,
        end_s=encoded.end_s,
        scale_s=encoded.scale_s,
        sha256=sha256,
    )


def blob_contents(encoded: Mapping[str, EncodedWindows]) -> dict[str, bytes]:
    """Return ``{sha256: bytes}`` of the stored blobs among ``encoded`` (for ``ensure_blobs``)."""
    return {e.sha256: e.data for e in encoded.values() if e.sha256 is not None and e.data}


def decode_vectors(data: bytes, *, n_windows: int, n_features: int) -> np.ndarray:
    """Read a window blob back.

    Parameters
    ----------
    data : bytes
        The ``.npy`` file.
    n_windows, n_features : int
        The shape its ``clip_window_set`` row records.

    Returns
    -------
    ndarray of shape (n_windows, n_features)
        float32 raw window vectors.

    Raises
    ------
    ValueError
        When the file is not a float32 ``.npy`` of that shape (a damaged blob).
    """
    arr = np.load(io.BytesIO(data), allow_pickle=False)
    if arr.dtype != np.dtype("<f4") or arr.shape != (n_windows, n_features):
        raise ValueError(
            f"window blob holds {arr.dtype} {arr.shape}, expected float32 "
            f"({n_windows}, {n_features})"
        )
    return np.asarray(arr, dtype=np.float32)


def range_frames(start_s: float, end_s: float, fps: float, n_frames: int) -> tuple[int, int]:
    """Return the frames ``[a, b)`` of a time range at ``fps`` (nearest frame boundaries).

    Parameters
    ----------
    start_s, end_s : float
        The range in seconds from the first frame.
    fps : float
        Frame rate of the resampled take.
    n_frames : int
        Frames of the resampled take.

    Returns
    -------
    a, b : int
        ``0 <= a < b <= n_frames`` after clipping to the take.
    """
    a = max(0, min(n_frames, int(math.floor(start_s * fps + 0.5))))
    b = max(0, min(n_frames, int(math.floor(end_s * fps + 0.5))))
    return a, b


def range_vector_of(
    take: TakeFrames, *, descriptor: str, start_s: float, end_s: float
) -> np.ndarray:
    """Compute the window vector of one time range of a parsed take (:func:`take_frames`).

    Parameters
    ----------
    take : TakeFrames
        The clip's frames as its windows were computed from them.
    descriptor : str
        The descriptor's key.
    start_s, end_s : float
        The range, seconds from the clip's first frame; already checked against the clip.

    Returns
    -------
    ndarray of shape (n_features,)
        float64 raw window vector of the range: the range's frames only, with the take's body
        size, as the take's own windows are (a window's vector is that of its frames alone, to
        round-off: ``tests/kinemetric/features/test_windows.py``), so the cost is the range's,
        not the take's up to it.

    Raises
    ------
    ValueError
        When the range holds fewer than :data:`MIN_RANGE_FRAMES` frames of the take.
    """
    from kinemetric.features.windows import range_vectors

    positions = take.positions  # (n_frames, 15, 3) at the take's resampled rate
    a, b = range_frames(start_s, end_s, take.fps, positions.shape[0])
    if b - a < MIN_RANGE_FRAMES:
        raise ValueError(
            f"the range {start_s:g}-{end_s:g} s holds {b - a} frame(s) at {take.fps:g} fps; "
            f"a query range needs at least {MIN_RANGE_FRAMES}"
        )
    return range_vectors(positions[a:b], take.scale, take.fps, [0], [b - a], descriptor)[0]


def take_frames(
    data: bytes,
    *,
    format: str,
    skeleton: bytes | None,
    name: str,
    descriptor: str,
    max_frames: int | None = None,
) -> TakeFrames:
    """Parse a stored clip's file into the frames its windows were computed from.

    Parameters
    ----------
    data, skeleton : bytes
        The clip's stored file, and the ASF of an AMC.
    format, name : str
        Its format and name (for messages).
    descriptor : str
        The descriptor's key.
    max_frames : int, optional
        The frame cap (``KINEMETRIC_MAX_FRAMES``): a longer take is refused.

    Returns
    -------
    TakeFrames
        The canonical joints resampled to the service's rate and the windows' length scale (the
        take's body size when the configuration scales by it).

    Raises
    ------
    kinemetric.errors.MotionParseError
        When the stored file no longer parses.
    """
    from kinemetric.features.gpd import estimate_body_size
    from kinemetric.pipeline import canonical_positions
    from service.core.features import feature_config

    config = feature_config(descriptor, max_frames=max_frames)
    canonical = canonical_positions(
        data, format=format, skeleton=skeleton, name=name, fps=config.fps,
        max_frames=config.max_frames,
    )  # fmt: skip
    positions = np.asarray(canonical.positions, dtype=np.float64)
    scale = estimate_body_size(positions) if config.body_scale else 1.0
    return TakeFrames(positions, float(canonical.fps), float(scale))
