"""Query-time refinement of segment hits (issue 16): a hit's start and end off the window grid.

The window index (:mod:`service.core.window_index`) ranks the stored windows, which sit on a grid
(scales sqrt(2) apart, starts a quarter of a window apart). :func:`refine_hits` takes the first
``candidates`` hits of that first pass and, for each, compares the ranges around it (start and
end each moved by up to 3/16 of the hit, :func:`kinemetric.features.refine.refine_hit`)
by the exact descriptor of their frames, computed from the clip's stored file as its windows
were (:func:`service.core.windows.take_frames`), embedded under the same snapshot as the query.
Each refined hit takes its best range and distance; the refined hits are ranked by distance and
suppressed again (temporal IoU per clip), and the first pass's later hits follow unrefined.
A refined distance is never larger than the hit's own, so the answer stays sorted.

Cost is per candidate, not per indexed hour: the GPD of about 1.4 times the hit's frames
(docs/RESULTS.md, "Refining segment hits"). :data:`FRAME_BUDGET` bounds the frames one query
reads; the parsed frames of recent clips are kept in a byte-bounded cache (:class:`FramesCache`)
keyed by the file's content hash, so a take searched again is not parsed again.
"""

from __future__ import annotations

import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from service.core.window_index import WindowHits

__all__ = [
    "DEFAULT_CANDIDATES",
    "FRAME_BUDGET",
    "MAX_CANDIDATES",
    "FramesCache",
    "Refinement",
    "TakeFrames",
    "refine_hits",
]

log = logging.getLogger(__name__)

DEFAULT_CANDIDATES = 20
"""First-pass hits refined unless the request says otherwise (docs/RESULTS.md)."""

MAX_CANDIDATES = 50
"""Most first-pass hits one request may refine."""

FRAME_BUDGET = 9_000
"""Most frames one query's refinement reads (the GPD of its candidates' neighbourhoods, 1.375
times each hit's frames at 30 fps; about 0.5-1.5 s of one core): later candidates stay
unrefined. 20 hits of 10 s fit."""

CACHE_BYTES = 256 << 20
"""Bytes of parsed clip frames kept between queries (float64 joints: 360 bytes a frame, about
40 ten-minute takes)."""


@dataclass(frozen=True, eq=False)
class TakeFrames:
    """A stored clip's frames as its windows were computed from them.

    Attributes
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        float64 canonical joints at ``fps``.
    fps : float
        Their rate.
    scale : float
        The length scale of its windows (the clip's body size, or 1).
    """

    positions: np.ndarray
    fps: float
    scale: float

    @property
    def nbytes(self) -> int:
        """Bytes held."""
        return int(self.positions.nbytes)


class FramesCache:
    """Least-recently-used parsed frames, bounded in bytes; thread-safe.

    Parameters
    ----------
    max_bytes : int
        Bytes kept at most (an entry larger than this is returned but not kept).
    """

    def __init__(self, max_bytes: int = CACHE_BYTES) -> None:
        self.max_bytes = int(max_bytes)
        self._items: OrderedDict[tuple[object, ...], TakeFrames] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, key: tuple[object, ...], load: Callable[[], TakeFrames]) -> TakeFrames:
        """Return the frames under ``key``, loading (and keeping) them when absent."""
        with self._lock:
            found = self._items.get(key)
            if found is not None:
                self._items.move_to_end(key)
                return found
        frames = load()  # outside the lock: parsing a long take takes a while
        with self._lock:
            if key not in self._items and frames.nbytes <= self.max_bytes:
                self._items[key] = frames
                self._bytes += frames.nbytes
                while self._bytes > self.max_bytes:
                    _, old = self._items.popitem(last=False)
                    self._bytes -= old.nbytes
        return frames


@dataclass(frozen=True, eq=False)
class Refinement:
    """What :func:`refine_hits` returns.

    Attributes
    ----------
    hits : WindowHits
        At most ``k`` hits, nearest first.
    refined : int
        First-pass hits refined (the budget or a clip's unreadable file may stop short of the
        candidates asked for).
    frames : int
        Frames their GPD read.
    """

    hits: WindowHits
    refined: int
    frames: int


def refine_hits(
    hits: WindowHits,
    frames_of: Callable[[str], TakeFrames | None],
    score: Callable[[np.ndarray], np.ndarray],
    *,
    k: int,
    candidates: int,
    descriptor: str,
    iou: float,
    exclude: tuple[str, float, float] | None = None,
    frame_budget: int = FRAME_BUDGET,
) -> Refinement:
    """Refine the first ``candidates`` of a first pass's hits and rank the answer again.

    Parameters
    ----------
    hits : WindowHits
        The first pass, nearest first, already suppressed (at least ``max(k, candidates)`` of
        them when there are that many).
    frames_of : callable
        ``frames_of(clip_id)``: the clip's :class:`TakeFrames`, or None when its file cannot be
        read (its hits stay unrefined).
    score : callable
        ``score(raw (n, n_features)) -> (n,)`` distances to the query, as the first pass's.
    k : int
        Hits returned at most.
    candidates : int
        First-pass hits refined at most.
    descriptor : str
        The descriptor of the windows.
    iou : float
        Suppression threshold of the second ranking.
    exclude : tuple of (str, float, float), optional
        ``(clip_id, start_s, end_s)``: a refined range of that clip never overlaps that range.
    frame_budget : int, default FRAME_BUDGET
        Most frames read; the candidates after the first one that would exceed it stay
        unrefined.

    Returns
    -------
    Refinement
    """
    from kinemetric.features.refine import neighbourhood, refine_hit
    from kinemetric.features.windows import non_max_suppression

    n = len(hits.clip_ids)
    start = hits.start_s.copy()
    end = hits.end_s.copy()
    dist = hits.distances.copy()
    refined = used = considered = 0
    for i in range(min(candidates, n)):
        frames = frames_of(hits.clip_ids[i])
        if frames is not None:
            total = frames.positions.shape[0]
            a = max(0, min(total - 1, int(round(hits.start_s[i] * frames.fps))))
            b = max(a + 1, min(total, int(round(hits.end_s[i] * frames.fps))))
            starts, stops = neighbourhood(a, b, total)
            need = int(stops.max() - starts.min())
            if used + need > frame_budget:
                break
            avoid = None
            if exclude is not None and exclude[0] == hits.clip_ids[i]:
                avoid = (exclude[1] * frames.fps, exclude[2] * frames.fps)
            best = refine_hit(frames.positions, frames.scale, frames.fps, a, b, score,
                              descriptor=descriptor, avoid=avoid)  # fmt: skip
            used += best.frames
            refined += 1
            if best.distance < dist[i]:
                start[i], end[i] = best.start / frames.fps, best.stop / frames.fps
                dist[i] = best.distance
        considered += 1
    # The hits considered by their (refined) distance, then the first pass's later ones in order:
    # a refined distance is at most the hit's own, so the distances stay non-decreasing.
    rank = dist.copy()
    if considered < n:
        top = float(dist[:considered].max()) if considered else 0.0
        rank[considered:] = top + 1.0 + np.arange(n - considered)
    clip_rows = np.unique(np.asarray(hits.clip_ids, dtype=object), return_inverse=True)[1]
    kept = non_max_suppression(clip_rows, start, end, rank, k, iou=iou)
    answer = WindowHits(
        clip_ids=[hits.clip_ids[int(j)] for j in kept],
        start_s=start[kept],
        end_s=end[kept],
        distances=dist[kept],
    )
    return Refinement(answer, refined, used)
