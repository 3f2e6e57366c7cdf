"""Per-clip statistics of the per-frame GPD, computed in bounded memory.

Every clip descriptor of :mod:`kinemetric.features.descriptor` needs only a few summaries of the
per-frame GPD: its mean and variance over time, the means over the segments of a temporal pyramid,
and the quantile sketch that the normalisation merges (:mod:`kinemetric.features.sketch`). The GPD
itself is 1683 float64 values a frame, 13 KB, so a long clip (or a small crafted file that asks
for millions of frames) must never hold it whole. :func:`frame_statistics` therefore computes the
GPD in chunks of ``chunk_frames`` frames and merges the chunks' sums:

- the variance by Chan's pairwise update (each chunk's mean and centred sum of squares), so a large
  offset cancels no digits;
- the segment means by summing each chunk's rows into the segments they fall in;
- the sketch from at most ``sketch_frames`` evenly spaced frames when the clip is longer (exact
  quantiles of those frames; the sketch's accuracy is then that of a sample of ``sketch_frames``
  frames, far below the 33-level grid's own resolution for the normalisation's 0.1/99.9
  percentiles).

A clip of at most ``chunk_frames`` frames (every clip of the dev set) is computed in one piece,
exactly as :func:`~kinemetric.features.vgpd.compute_vgpd` and
:func:`~kinemetric.features.sketch.compute_sketch` compute it. GPD falls back to the previous
frame's heading or plane normal where a frame's own is degenerate (a straight arm has no arm
plane), so each chunk is computed with :data:`LOOKBACK_FRAMES` frames of the previous one in front:
the result differs from one piece only where a heading or a plane stays degenerate for longer than
that (and then by the choice of fallback frame).

Peak memory is about ``8 * 1683 * (chunk_frames + sketch_frames)`` bytes (55 MB + 110 MB at the
defaults), whatever the clip's length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinemetric.features.gpd import N_GPD_FEATURES, compute_gpd
from kinemetric.features.sketch import compute_sketch
from kinemetric.features.vgpd import _variance_about, compute_vgpd

__all__ = [
    "CHUNK_FRAMES",
    "LOOKBACK_FRAMES",
    "PYRAMID_LEVELS",
    "SKETCH_FRAMES",
    "FrameStatistics",
    "frame_statistics",
    "merge_moments",
    "pyramid_edges",
]

#: Frames of GPD computed at a time (55 MB of float64).
CHUNK_FRAMES = 4096
#: Frames of the previous chunk recomputed before each chunk (the degenerate-frame fallbacks).
LOOKBACK_FRAMES = 256
#: Frames behind the sketch of a longer clip (evenly spaced).
SKETCH_FRAMES = 8192
#: Segments per level of the temporal pyramid: the clip in halves, then in thirds.
PYRAMID_LEVELS: tuple[int, ...] = (2, 3)


@dataclass(frozen=True, eq=False)
class FrameStatistics:
    """Summaries over time of a clip's per-frame GPD.

    Attributes
    ----------
    n_frames : int
        Frames summarised.
    mean : ndarray of shape (1683,)
        float64 mean over frames.
    variance : ndarray of shape (1683,)
        float64 population variance over frames (the VGPD).
    segment_means : ndarray of shape (sum(PYRAMID_LEVELS), 1683)
        float64 mean over the frames of each pyramid segment, level by level, in time order
        (:func:`pyramid_edges`).
    sketch : ndarray of shape (n_levels, 1683) or None
        float32 per-feature quantiles (:func:`~kinemetric.features.sketch.compute_sketch`); None
        when not asked for (``with_sketch=False``).
    """

    n_frames: int
    mean: np.ndarray
    variance: np.ndarray
    segment_means: np.ndarray
    sketch: np.ndarray | None


def pyramid_edges(n_frames: int, levels: tuple[int, ...] = PYRAMID_LEVELS) -> list[tuple[int, int]]:
    """Frame ranges ``[start, stop)`` of the temporal pyramid's segments.

    Parameters
    ----------
    n_frames : int
        Frames in the clip, ``>= 1``.
    levels : tuple of int, default PYRAMID_LEVELS
        Segments per level.

    Returns
    -------
    list of (int, int)
        ``sum(levels)`` ranges, level by level; each level splits ``[0, n_frames)`` into near-equal
        parts, and a part is never empty (a clip shorter than a level's count repeats frames).

    Examples
    --------
    >>> pyramid_edges(6)
    [(0, 3), (3, 6), (0, 2), (2, 4), (4, 6)]
    >>> pyramid_edges(2, (3,))
    [(0, 1), (1, 2), (1, 2)]
    """
    if n_frames < 1:
        raise ValueError(f"n_frames={n_frames!r} must be >= 1")
    out = []
    for count in levels:
        edges = np.floor(np.linspace(0, n_frames, count + 1) + 0.5).astype(int)
        for a, b in zip(edges[:-1], edges[1:], strict=True):
            a = min(int(a), n_frames - 1)
            out.append((a, max(int(b), a + 1)))
    return out


def _segment_means(gpd: np.ndarray, segments: list[tuple[int, int]]) -> np.ndarray:
    """Mean of ``gpd`` (n_frames, 1683) over each ``[start, stop)`` of ``segments``.

    The segments' edges cut the clip into pieces; each piece is summed once and a segment adds
    its pieces, so a pyramid of halves and thirds reads the frames once instead of 2.5 times
    (the two differ by round-off only).
    """
    cuts = sorted({e for seg in segments for e in seg})
    sums = np.stack([gpd[a:b].sum(axis=0) for a, b in zip(cuts[:-1], cuts[1:], strict=True)])
    where = {e: i for i, e in enumerate(cuts)}
    out = np.empty((len(segments), gpd.shape[1]))
    for i, (a, b) in enumerate(segments):
        np.sum(sums[where[a] : where[b]], axis=0, out=out[i])
        out[i] /= b - a
    return out


def merge_moments(
    mean: np.ndarray, m2: np.ndarray, seen: int, part_mean: np.ndarray, part_m2: np.ndarray, k: int
) -> int:
    """Fold a part's mean and centred sum of squares into running ones (Chan's update).

    Parameters
    ----------
    mean, m2 : ndarray of shape (n_features,)
        Running mean and centred sum of squares of ``seen`` frames, updated in place.
    seen : int
        Frames behind them so far.
    part_mean, part_m2 : ndarray of shape (n_features,)
        The same of the part's ``k`` frames.
    k : int
        Frames in the part, ``>= 1``.

    Returns
    -------
    int
        ``seen + k``.
    """
    delta = part_mean - mean
    total = seen + k
    mean += delta * (k / total)
    m2 += part_m2 + delta * delta * (seen * k / total)
    return total


def frame_statistics(
    positions: np.ndarray,
    length_scale_m: float = 1.0,
    *,
    chunk_frames: int = CHUNK_FRAMES,
    sketch_frames: int = SKETCH_FRAMES,
    levels: tuple[int, ...] = PYRAMID_LEVELS,
    with_sketch: bool = True,
) -> FrameStatistics:
    """Compute the GPD of every frame in chunks and keep only its summaries.

    Parameters
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        Canonical joint positions in metres, Y-up, ``n_frames >= 1``.
    length_scale_m : float, default 1.0
        Lengths are divided by it (the body size H for body-size scaling).
    chunk_frames : int, default CHUNK_FRAMES
        Frames of GPD held at a time.
    sketch_frames : int, default SKETCH_FRAMES
        Most frames behind the sketch.
    levels : tuple of int, default PYRAMID_LEVELS
        Segments per pyramid level.
    with_sketch : bool, default True
        Compute the sketch. It is what the normalisation is fitted on, so every stored clip needs
        it, but a query vector does not; it is the per-feature sort of every frame, about a fifth
        of the time of a 600-frame clip (docs/BENCHMARKS.md).

    Returns
    -------
    FrameStatistics
    """
    p = np.asarray(positions, dtype=np.float64)
    n = p.shape[0]
    if n < 1:
        raise ValueError("positions has no frames")
    if chunk_frames < 1 or sketch_frames < 1:
        raise ValueError("chunk_frames and sketch_frames must be >= 1")
    segments = pyramid_edges(n, levels)
    if n <= chunk_frames:  # one piece: exactly compute_vgpd and compute_sketch
        gpd = compute_gpd(p, length_scale_m=length_scale_m)
        mean = gpd.mean(axis=0)
        variance = _variance_about(gpd, mean) if n >= 2 else np.zeros(N_GPD_FEATURES)
        seg = _segment_means(gpd, segments)
        return FrameStatistics(n, mean, variance, seg, compute_sketch(gpd) if with_sketch else None)

    mean = np.zeros(N_GPD_FEATURES)
    m2 = np.zeros(N_GPD_FEATURES)
    seg_sum = np.zeros((len(segments), N_GPD_FEATURES))
    seen = 0
    for start in range(0, n, chunk_frames):
        stop = min(start + chunk_frames, n)
        # Each chunk starts LOOKBACK frames early, so that a frame whose heading or plane is
        # degenerate takes its fallback from the frames before it, as in one piece.
        first = max(start - LOOKBACK_FRAMES, 0)
        gpd = compute_gpd(p[first:stop], length_scale_m=length_scale_m)[start - first :]
        k = stop - start
        chunk_mean = gpd.mean(axis=0)
        chunk_m2 = compute_vgpd(gpd) * k
        seen = merge_moments(mean, m2, seen, chunk_mean, chunk_m2, k)
        for i, (a, b) in enumerate(segments):
            lo, hi = max(a, start), min(b, stop)
            if lo < hi:
                seg_sum[i] += gpd[lo - start : hi - start].sum(axis=0)
        del gpd
    sizes = np.array([b - a for a, b in segments], dtype=np.float64)
    sketch = None
    if with_sketch:
        spaced = np.floor(np.linspace(0, n - 1, min(n, sketch_frames)) + 0.5).astype(np.intp)
        keep = np.unique(spaced)
        sketch = compute_sketch(compute_gpd(p[keep], length_scale_m=length_scale_m))
    return FrameStatistics(n, mean, m2 / n, seg_sum / sizes[:, None], sketch)
