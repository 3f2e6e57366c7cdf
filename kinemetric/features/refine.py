"""Query-time refinement of segment hits: a finer search of a hit's start and end.

The stored windows of a take (:mod:`kinemetric.features.windows`) sit on a grid: a few scales,
starts a quarter of a window apart. A motion rarely starts on the grid or lasts exactly one scale,
so the best window of a piece holds some of its neighbours' frames and misses some of its own.
:func:`refine_hit` searches the ranges around one hit, start and end each moved by
``-steps..steps`` times ``step_frac`` of the hit's length (:class:`RefineGrid`; by default 3
steps of 1/16 of the hit, so up to 3/16 of it either way, most of the grid's stride), computes the
exact descriptor of every such range from the take's frames in one GPD pass over the frames they
span (:func:`~kinemetric.features.windows.range_vectors`), and keeps the range nearest to the
query. The hit's own range is among them, so a refined distance is never larger than the hit's.

Cost: the GPD of about ``(1 + 4 * steps * step_frac)`` times the hit's frames, plus O(1) per
range; independent of the library's size.

Examples
--------
>>> a, b = neighbourhood(100, 164, 1000, RefineGrid(steps=1, step_frac=1 / 16))
>>> sorted(zip(a.tolist(), b.tolist()))[:3]
[(96, 160), (96, 164), (96, 168)]
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from kinemetric.features.descriptor import DEFAULT_DESCRIPTOR, Descriptor
from kinemetric.features.windows import range_vectors

__all__ = [
    "DEFAULT_GRID",
    "REFINE_STEPS",
    "REFINE_STEP_FRAC",
    "RefineGrid",
    "Refined",
    "neighbourhood",
    "refine_hit",
]

#: Offsets tried either way, for the start and for the end (``(2 * steps + 1) ** 2`` ranges):
#: 3 steps of 1/16, up to 3/16 of the hit (three quarters of the windows' stride). Chosen on the
#: dev takes (docs/RESULTS.md, "Refining segment hits"), refining 20 hits: R-precision of distinct
#: pieces +0.036 +- 0.009 (every seed), against +0.027 with 2 steps (3 steps gain more on every
#: seed) and +0.048 +- 0.014 with 4 (one seed lower, and -0.05 in the hits' IoU on every seed).
REFINE_STEPS = 3
#: Step of an offset, as a fraction of the hit's length.
REFINE_STEP_FRAC = 1.0 / 16.0
#: Fewest frames of a refined range.
MIN_FRAMES = 8


@dataclass(frozen=True)
class RefineGrid:
    """The ranges tried around a hit.

    Attributes
    ----------
    steps : int
        Offsets either way, for the start and for the end, ``>= 0``.
    step_frac : float
        Step as a fraction of the hit's length, ``> 0`` (at least one frame).
    min_frames : int
        Ranges shorter than this (or than the hit, when it is shorter) are left out.
    """

    steps: int = REFINE_STEPS
    step_frac: float = REFINE_STEP_FRAC
    min_frames: int = MIN_FRAMES

    def __post_init__(self) -> None:
        if self.steps < 0 or not (math.isfinite(self.step_frac) and self.step_frac > 0):
            raise ValueError(
                f"steps={self.steps!r} must be >= 0 and step_frac={self.step_frac!r} > 0"
            )


#: The grid a refinement uses unless told otherwise.
DEFAULT_GRID = RefineGrid()


@dataclass(frozen=True)
class Refined:
    """The best range found around one hit.

    Attributes
    ----------
    start, stop : int
        Its frames ``[start, stop)`` in the take.
    distance : float
        Its distance to the query (the ``score`` of :func:`refine_hit`).
    ranges : int
        Ranges compared.
    frames : int
        Frames of the take their GPD pass read.
    """

    start: int
    stop: int
    distance: float
    ranges: int
    frames: int


def neighbourhood(
    start: int,
    stop: int,
    n_frames: int,
    grid: RefineGrid = DEFAULT_GRID,
    *,
    max_frames: int | None = None,
    avoid: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Ranges around ``[start, stop)``: start and end each moved by ``-steps..steps`` steps.

    Parameters
    ----------
    start, stop : int
        The hit's frames, ``0 <= start < stop <= n_frames``.
    n_frames : int
        Frames of the take (ranges are clipped to it).
    grid : RefineGrid, default DEFAULT_GRID
        Offsets and step.
    max_frames : int, optional
        Ranges longer than this are left out (the hit's own length is always allowed).
    avoid : tuple of float, optional
        Frames ``(lo, hi)`` no range may overlap (the query's own range, ``exclude_self``); the
        hit's own range is kept regardless.

    Returns
    -------
    starts, stops : ndarray of shape (n_ranges,)
        int64, distinct ranges, the hit's own among them.
    """
    if not (0 <= start < stop <= n_frames):
        raise ValueError(f"range [{start}, {stop}) is not inside a take of {n_frames} frames")
    length = stop - start
    step = max(1, int(round(grid.step_frac * length)))
    offsets = np.arange(-grid.steps, grid.steps + 1, dtype=np.int64) * step
    a = np.clip(start + offsets[:, None], 0, n_frames).repeat(offsets.size, axis=1).ravel()
    b = np.clip(stop + offsets[None, :], 0, n_frames).repeat(offsets.size, axis=0).ravel()
    shortest = min(length, grid.min_frames)
    ok = (b - a) >= shortest
    if max_frames is not None:
        ok &= ((b - a) <= max(int(max_frames), length)) | ((a == start) & (b == stop))
    if avoid is not None:
        ok &= (b <= avoid[0]) | (a >= avoid[1]) | ((a == start) & (b == stop))
    pairs = np.unique(np.stack([a[ok], b[ok]], axis=1), axis=0)
    return pairs[:, 0].copy(), pairs[:, 1].copy()


def refine_hit(
    positions: np.ndarray,
    body_size: float,
    fps: float,
    start: int,
    stop: int,
    score: Callable[[np.ndarray], np.ndarray],
    *,
    descriptor: str | Descriptor = DEFAULT_DESCRIPTOR,
    grid: RefineGrid = DEFAULT_GRID,
    max_frames: int | None = None,
    avoid: tuple[float, float] | None = None,
) -> Refined:
    """Find the range near ``[start, stop)`` of a take whose descriptor is nearest the query.

    Parameters
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        The take's canonical joints at ``fps`` (as its windows were computed).
    body_size : float
        The take's length scale (as its windows were computed).
    fps : float
        Frame rate.
    start, stop : int
        The hit's frames.
    score : callable
        ``score(raw (n, n_features)) -> (n,)`` distances to the query (embedding included).
    descriptor : str or Descriptor, default DEFAULT_DESCRIPTOR
        The descriptor of the take's windows.
    grid, max_frames, avoid
        As for :func:`neighbourhood`.

    Returns
    -------
    Refined
        The best range (ties: the earliest start, then the earliest end).
    """
    p = np.asarray(positions)
    starts, stops = neighbourhood(start, stop, p.shape[0], grid, max_frames=max_frames, avoid=avoid)
    lo, hi = int(starts.min()), int(stops.max())
    raw = range_vectors(p[lo:hi], body_size, fps, starts - lo, stops - lo, descriptor)
    with np.errstate(over="ignore", invalid="ignore"):
        d = np.asarray(score(raw), dtype=np.float64).reshape(-1)
    d = np.where(np.isfinite(d), d, np.inf)
    best = int(np.argmin(d))
    return Refined(int(starts[best]), int(stops[best]), float(d[best]), int(d.size), hi - lo)
