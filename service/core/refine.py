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
    "PARSE_BUDGET",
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

PARSE_BUDGET = 300_000
"""Most frames of uncached files one query's refinement parses (as the clip rows count them:
about 1.5 s of one core, one 37-minute 120 fps BVH take or four 10-minute ones): the candidates
after the first whose take would pass it stay unrefined, unparsed."""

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

    def __contains__(self, key: object) -> bool:
        """Whether frames are kept under ``key``."""
        with self._lock:
            return key in self._items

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
        Hits of the answer whose range was refined (the budgets, a clip's unreadable file or the
        second suppression may leave fewer than the candidates asked for).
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
    fps: float | None = None,
    parse_cost: Callable[[str], int] | None = None,
    parse_budget: int = PARSE_BUDGET,
) -> Refinement:
    """Refine the first ``candidates`` of a first pass's hits and rank the answer again.

    Parameters
    ----------
    hits : WindowHits
        The first pass, nearest first, already suppressed (at least ``k + candidates`` of them
        when there are that many, so that the second suppression still finds ``k``).
    frames_of : callable
        ``frames_of(clip_id)``: the clip's :class:`TakeFrames`, or None when its file cannot be
        read (its hits stay unrefined). A MemoryError while refining a hit leaves it unrefined
        (logged).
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
    fps : float, optional
        The rate of the frames ``frames_of`` returns: a hit's need is then estimated from its
        length before its take is read, so a hit past the budget is not parsed.
    parse_cost : callable, optional
        ``parse_cost(clip_id)``: frames a parse of the clip's file reads, 0 when its frames are
        cached.
    parse_budget : int, default PARSE_BUDGET
        Most frames ``frames_of`` parses (by ``parse_cost``); the candidates after the first one
        that would exceed it stay unrefined.

    Returns
    -------
    Refinement
    """
    from kinemetric.features.refine import refine_hit
    from kinemetric.features.windows import non_max_suppression

    n = len(hits.clip_ids)
    start = hits.start_s.copy()
    end = hits.end_s.copy()
    dist = hits.distances.copy()
    used = parsed = considered = 0
    refined = np.zeros(n, dtype=bool)  # (n,) hits whose range was refined
    for i in range(min(candidates, n)):
        # The need before the take is read: an upper bound, as if the take went on past the hit.
        if fps is not None and used + _hit_frames(hits, i, fps, None)[2] > frame_budget:
            break
        cost = 0 if parse_cost is None else parse_cost(hits.clip_ids[i])
        if parsed + cost > parse_budget:
            break
        parsed += cost
        frames = frames_of(hits.clip_ids[i])
        if frames is not None:
            a, b, need = _hit_frames(hits, i, frames.fps, frames.positions.shape[0])
            if used + need > frame_budget:
                break
            avoid = None
            if exclude is not None and exclude[0] == hits.clip_ids[i]:
                avoid = (exclude[1] * frames.fps, exclude[2] * frames.fps)
            try:
                best = refine_hit(frames.positions, frames.scale, frames.fps, a, b, score,
                                  descriptor=descriptor, avoid=avoid)  # fmt: skip
            except MemoryError:
                best = None  # logged below, once the failed attempt's arrays are freed
            if best is None:
                log.warning("segment hit of clip %s not refined: out of memory", hits.clip_ids[i])
            else:
                used += best.frames
                refined[i] = True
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
    return Refinement(answer, int(refined[kept].sum()), used)


def _hit_frames(hits: WindowHits, i: int, fps: float, total: int | None) -> tuple[int, int, int]:
    """Hit ``i``'s frames ``[a, b)`` at ``fps`` and the frames refining it reads.

    ``total``: the take's frames (the range is clipped to them); None before the take is read,
    when the neighbourhood is bounded as if the take went on past the hit.
    """
    from kinemetric.features.refine import neighbourhood

    a, b = int(round(hits.start_s[i] * fps)), int(round(hits.end_s[i] * fps))
    if total is not None:
        a, b = min(total - 1, a), min(total, b)
    a = max(0, a)
    b = max(a + 1, b)
    starts, stops = neighbourhood(a, b, 2 * b if total is None else total)
    return a, b, int(stops.max() - starts.min())
