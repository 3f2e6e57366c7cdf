"""Segment search: descriptors of time windows inside a long take.

A clip is one descriptor vector (:mod:`kinemetric.features.descriptor`). To find a motion inside a
long take, the take is cut into overlapping windows at a few time scales
(:class:`WindowSpec`), and each window gets the vector that
:func:`~kinemetric.features.descriptor.compute_descriptor` would give for the window's frames
alone, with the take's body size. The vectors are raw (unscaled) values of the same blocks, so a
model's ``feature_scale`` and ``components`` apply to them unchanged, and a query clip's embedding
can be compared with every window's.

Windows of one scale start every ``stride`` frames; a last window is aligned to the take's end
when the stride does not land on it, so every frame is covered at every scale that fits. A take
shorter than the smallest window gives one window covering it. A window never leaves the frames
it is computed on: :func:`compute_windows` of one clip's frames only describes that clip.

:func:`non_max_suppression` keeps the best of overlapping hits of one clip (greedy by distance,
temporal IoU, :func:`temporal_iou`).

Examples
--------
>>> starts, stops, scales = window_frames(100, 30.0, WindowSpec((1.0, 2.0), 0.5))
>>> starts[:4].tolist(), stops[:4].tolist()
([0, 15, 30, 45], [30, 45, 60, 75])
>>> temporal_iou(np.array([0.0]), np.array([2.0]), np.array([1.0]), np.array([3.0])).round(4)
array([0.3333])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from kinemetric.features.descriptor import (
    DEFAULT_DESCRIPTOR,
    Descriptor,
    compute_descriptor,
    get_descriptor,
)
from kinemetric.features.gpd import N_GPD_FEATURES, compute_gpd
from kinemetric.features.stats import FrameStatistics, _segment_means, pyramid_edges
from kinemetric.features.vgpd import _variance_about

__all__ = [
    "DEFAULT_WINDOWS",
    "WindowSpec",
    "Windows",
    "compute_windows",
    "non_max_suppression",
    "temporal_iou",
    "window_frames",
]


@dataclass(frozen=True)
class WindowSpec:
    """The time scales and stride of a take's windows.

    Parameters
    ----------
    scales_s : tuple of float, default (1.0, 2.0, 4.0)
        Window lengths in seconds (each rounded to whole frames, at least 2).
    stride_frac : float, default 0.25
        Step between window starts, as a fraction of the window's length (rounded to whole frames,
        at least 1).
    """

    scales_s: tuple[float, ...] = (1.0, 2.0, 4.0)
    stride_frac: float = 0.25

    def __post_init__(self) -> None:
        scales = tuple(self.scales_s)
        if not scales:
            raise ValueError("scales_s is empty: give at least one window length in seconds")
        for s in scales:
            if not (isinstance(s, int | float) and math.isfinite(s) and s > 0):
                raise ValueError(f"scales_s={scales!r}: every scale must be a positive number")
        if not (
            isinstance(self.stride_frac, int | float)
            and math.isfinite(self.stride_frac)
            and 0 < self.stride_frac <= 1
        ):
            raise ValueError(f"stride_frac={self.stride_frac!r} must be in (0, 1]")
        object.__setattr__(self, "scales_s", tuple(sorted(set(float(s) for s in scales))))

    def to_dict(self) -> dict[str, object]:
        """Plain, JSON-able form (recorded with stored windows)."""
        return {"scales_s": list(self.scales_s), "stride_frac": self.stride_frac}


#: The windows the library and the service use unless told otherwise.
DEFAULT_WINDOWS = WindowSpec()


@dataclass(frozen=True, eq=False)
class Windows:
    """Windows of one take and their raw descriptor vectors.

    Attributes
    ----------
    start_s : ndarray of shape (n_windows,)
        float64 start time in seconds (``start_frame / fps``).
    end_s : ndarray of shape (n_windows,)
        float64 end time in seconds, exclusive (``stop_frame / fps``).
    scale_s : ndarray of shape (n_windows,)
        float64 nominal window length of the window's scale, seconds (the
        :attr:`WindowSpec.scales_s` value; the take's own length when it is shorter than every
        scale).
    vectors : ndarray of shape (n_windows, n_features)
        float64 raw descriptor values of each window, in the descriptor's block order.
    """

    start_s: np.ndarray
    end_s: np.ndarray
    scale_s: np.ndarray
    vectors: np.ndarray

    def __len__(self) -> int:
        return int(self.start_s.shape[0])


def window_frames(
    n_frames: int, fps: float, spec: WindowSpec = DEFAULT_WINDOWS
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame ranges ``[start, stop)`` of a take's windows.

    Parameters
    ----------
    n_frames : int
        Frames in the take, ``>= 2``.
    fps : float
        Its frame rate.
    spec : WindowSpec, default DEFAULT_WINDOWS
        Scales and stride.

    Returns
    -------
    starts, stops : ndarray of shape (n_windows,)
        int64 frame indices, ``0 <= start < stop <= n_frames``, scale by scale (ascending), then
        by start.
    scales : ndarray of shape (n_windows,)
        float64 nominal length in seconds of each window's scale.
    """
    if n_frames < 2:
        raise ValueError(f"n_frames={n_frames!r}: a window needs at least 2 frames")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps={fps!r} must be a positive finite number")
    starts, stops, scales = [], [], []
    for scale in spec.scales_s:
        w = max(2, int(round(scale * fps)))
        if w > n_frames:
            continue
        stride = max(1, int(round(spec.stride_frac * w)))
        s = np.arange(0, n_frames - w + 1, stride, dtype=np.int64)
        if s[-1] + w < n_frames:  # the last window ends on the take's last frame
            s = np.append(s, n_frames - w)
        starts.append(s)
        stops.append(s + w)
        scales.append(np.full(s.shape, scale))
    if not starts:  # shorter than every window: one window of the whole take
        return (
            np.zeros(1, dtype=np.int64),
            np.full(1, n_frames, dtype=np.int64),
            np.full(1, n_frames / fps),
        )
    return np.concatenate(starts), np.concatenate(stops), np.concatenate(scales)


def compute_windows(
    positions: np.ndarray,
    body_size: float,
    fps: float,
    descriptor: str | Descriptor = DEFAULT_DESCRIPTOR,
    spec: WindowSpec = DEFAULT_WINDOWS,
) -> Windows:
    """Raw descriptor vectors of a take's windows.

    Parameters
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        Canonical joints of the take in metres, Y-up, resampled to ``fps``, ``n_frames >= 2``.
    body_size : float
        Length scale in metres (the take's body size H when body-size scaled, else 1), used for
        the GPD lengths and the ``root_motion`` / ``joint_speed`` blocks as in
        :func:`~kinemetric.pipeline.features_from_canonical`.
    fps : float
        Frame rate of ``positions``.
    descriptor : str or Descriptor, default DEFAULT_DESCRIPTOR
        Which descriptor.
    spec : WindowSpec, default DEFAULT_WINDOWS
        Scales and stride (:func:`window_frames`).

    Returns
    -------
    Windows
        One row per window of :func:`window_frames`; row ``i`` equals
        ``compute_descriptor(descriptor, stats, positions[a:b], body_size, fps)`` with ``stats``
        the frame statistics of ``positions[a:b]``.
    """
    desc = get_descriptor(descriptor)
    p = np.asarray(positions, dtype=np.float64)
    starts, stops, scales = window_frames(p.shape[0], fps, spec)
    gpd = compute_gpd(p, length_scale_m=body_size)
    vectors = np.empty((starts.shape[0], desc.n_features))
    for i, (a, b) in enumerate(zip(starts.tolist(), stops.tolist(), strict=True)):
        g = gpd[a:b]
        mean = g.mean(axis=0)
        variance = _variance_about(g, mean) if b - a >= 2 else np.zeros(N_GPD_FEATURES)
        stats = FrameStatistics(
            b - a, mean, variance, _segment_means(g, pyramid_edges(b - a)), None
        )
        vectors[i] = compute_descriptor(desc, stats, p[a:b], body_size, fps)
    return Windows(starts / fps, stops / fps, scales, vectors)


def temporal_iou(
    a_start: np.ndarray, a_end: np.ndarray, b_start: np.ndarray, b_end: np.ndarray
) -> np.ndarray:
    """Intersection over union of time ranges ``[start, end)``, broadcast.

    Parameters
    ----------
    a_start, a_end, b_start, b_end : array_like
        Range ends in seconds (or frames), broadcastable to one shape.

    Returns
    -------
    ndarray
        float64 IoU in [0, 1]; 0 where the ranges do not overlap or the union is empty.
    """
    a0, a1 = np.asarray(a_start, dtype=np.float64), np.asarray(a_end, dtype=np.float64)
    b0, b1 = np.asarray(b_start, dtype=np.float64), np.asarray(b_end, dtype=np.float64)
    inter = np.clip(np.minimum(a1, b1) - np.maximum(a0, b0), 0.0, None)
    union = np.clip(a1 - a0, 0.0, None) + np.clip(b1 - b0, 0.0, None) - inter
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    return np.asarray(out, dtype=np.float64)


def non_max_suppression(
    clip_idx: np.ndarray,
    start_s: np.ndarray,
    end_s: np.ndarray,
    distances: np.ndarray,
    k: int,
    iou: float = 0.5,
) -> np.ndarray:
    """Greedy non-maximum suppression of window hits, per clip.

    Hits are taken by increasing distance (ties by index); a hit is dropped when its temporal IoU
    with a hit already kept *of the same clip* exceeds ``iou``. Stops at ``k`` kept.

    Parameters
    ----------
    clip_idx : ndarray of shape (n_hits,)
        Clip (take) of each hit; hits of different clips never suppress each other.
    start_s, end_s : ndarray of shape (n_hits,)
        Each hit's time range.
    distances : ndarray of shape (n_hits,)
        Smaller is better; NaN hits are never kept.
    k : int
        Most hits kept, ``>= 0``.
    iou : float, default 0.5
        Suppression threshold in [0, 1].

    Returns
    -------
    ndarray of shape (n_kept,)
        int64 indices into the inputs, by increasing distance; ``n_kept <= k``.
    """
    clip = np.asarray(clip_idx).ravel()
    s0 = np.asarray(start_s, dtype=np.float64).ravel()
    s1 = np.asarray(end_s, dtype=np.float64).ravel()
    d = np.asarray(distances, dtype=np.float64).ravel()
    n = d.shape[0]
    if not (clip.shape[0] == s0.shape[0] == s1.shape[0] == n):
        raise ValueError(
            f"clip_idx, start_s, end_s and distances have lengths {clip.shape[0]}, "
            f"{s0.shape[0]}, {s1.shape[0]}, {n}: they must be equal"
        )
    if not (isinstance(k, int | np.integer) and k >= 0):
        raise ValueError(f"k={k!r} must be an integer >= 0")
    if not (math.isfinite(iou) and 0.0 <= iou <= 1.0):
        raise ValueError(f"iou={iou!r} must be in [0, 1]")
    order = np.lexsort((np.arange(n), d))
    order = order[~np.isnan(d[order])]
    kept: list[int] = []
    by_clip: dict[object, list[int]] = {}
    for i in order.tolist():
        same = by_clip.get(clip[i].item())
        if same and (temporal_iou(s0[i], s1[i], s0[same], s1[same]) > iou).any():
            continue
        kept.append(i)
        by_clip.setdefault(clip[i].item(), []).append(i)
        if len(kept) >= k:
            break
    return np.array(kept[:k], dtype=np.int64)
