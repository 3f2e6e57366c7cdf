"""Per-clip quantile sketches of the raw GPD, and their merge into global percentiles.

The global_robust normalisation (METHOD.md sec 3) needs, per feature, the 0.1st and 99.9th
percentiles over all frames of the training clips. Ingestion sees each clip once and does not keep
its frames, so it stores a *sketch* instead: the per-feature quantiles of the clip's raw GPD at the
fixed probability levels :data:`SKETCH_LEVELS` (level 0 is the minimum, the last level the maximum,
dense in both tails). A training job then merges any set of sketches without the frames.

**The merge.** A clip ``c`` with ``T_c`` frames and sketch values ``v_0 <= ... <= v_{L-1}`` at
levels ``q_0 = 0 < ... < q_{L-1} = 1`` stands for the frame count function

    ``G_c(x) = 0`` for ``x < v_0``,  ``1 + (T_c - 1) F_c(x)`` for ``v_0 <= x < v_{L-1}``,
    ``T_c`` for ``x >= v_{L-1}``,

with ``F_c`` the piecewise-linear interpolation of ``(v_i, q_i)``: the number of frames at or below
``x`` as numpy's linear-interpolation quantile sees it (``F_c(x_(r)) = r / (T_c - 1)`` at the
``r``-th order statistic). The merged count is ``G = sum_c G_c``: a sum, so merging is associative
and commutative, and weighting is by frame count. The global ``p``-quantile is the smallest ``x``
with ``G(x) >= p (N - 1) + 1``, ``N = sum_c T_c``, numpy's convention for the pooled frames. ``G``
is piecewise linear between the sorted sketch values, with jumps at each clip's minimum and at
equal neighbouring values, so the quantile is solved exactly by sweeping the sorted breakpoints
from the nearer end; a tail quantile (the normalisation's 0.1st and 99.9th percentiles) needs
only the few breakpoints beyond it, a few per tail frame, picked with ``np.partition`` in blocks
of features (the former 30-step bisection over every breakpoint took 136 s of CPU at 3634 clips,
this sweep 7.5 s wall at load 8; the two agree to the bisection's resolution, 2**-30 of the
feature's range).
For one clip the merge returns the clip's own (interpolated) quantiles; a feature that is the
same constant in every clip merges to that constant exactly.

Examples
--------
>>> import numpy as np
>>> g = np.arange(10.0)[:, None]           # one feature, ten frames
>>> s = compute_sketch(g)
>>> s.shape, float(s[0, 0]), float(s[-1, 0])
((33, 1), 0.0, 9.0)
>>> float(sketch_quantiles(s[None], [10], [0.5])[0, 0])
4.5
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "N_SKETCH_LEVELS",
    "SKETCH_LEVELS",
    "compute_sketch",
    "merge_sketches",
    "sketch_levels",
    "sketch_quantiles",
]

#: Number of levels of a stored sketch (chosen on the dev set: see docs/FEATURES.md).
N_SKETCH_LEVELS = 33


def sketch_levels(n_levels: int) -> np.ndarray:
    """Probability levels dense in both tails: ``(1 - cos(pi k / (n - 1))) / 2``.

    Parameters
    ----------
    n_levels : int
        Number of levels, at least 2.

    Returns
    -------
    ndarray of shape (n_levels,)
        Increasing levels from exactly 0 to exactly 1, symmetric about 0.5. With 33 levels the
        first steps are 0.0024, 0.0096, 0.0215: the 0.1st and 99.9th percentiles sit between
        the extremes and the first interior level of every clip.

    Examples
    --------
    >>> sketch_levels(5).round(4).tolist()
    [0.0, 0.1464, 0.5, 0.8536, 1.0]
    """
    if int(n_levels) != n_levels or n_levels < 2:
        raise ValueError(f"n_levels={n_levels!r} must be an integer >= 2")
    k = np.arange(int(n_levels))
    levels = 0.5 - 0.5 * np.cos(np.pi * k / (n_levels - 1))
    levels[0], levels[-1] = 0.0, 1.0
    if n_levels % 2:
        levels[n_levels // 2] = 0.5
    return levels


#: The levels of every stored sketch; level 0 is the minimum, the last the maximum.
SKETCH_LEVELS = sketch_levels(N_SKETCH_LEVELS)
SKETCH_LEVELS.flags.writeable = False


def _check_levels(levels: np.ndarray | Sequence[float]) -> np.ndarray:
    q = np.asarray(levels, dtype=np.float64)
    if q.ndim != 1 or len(q) < 2 or q[0] != 0.0 or q[-1] != 1.0 or np.any(np.diff(q) <= 0):
        raise ValueError("levels must increase strictly from 0 to 1")
    return q


#: Features sorted at a time by :func:`compute_sketch` (a 600-frame block is 300 KB of float32).
_BLOCK = 128


def compute_sketch(
    gpd: np.ndarray, levels: np.ndarray | Sequence[float] = SKETCH_LEVELS
) -> np.ndarray:
    """Per-feature quantiles of a clip's frames, stored as float32.

    Parameters
    ----------
    gpd : ndarray of shape (n_frames, n_features)
        Raw (body-scaled) per-frame features of one clip; ``n_frames >= 1``.
    levels : array_like of shape (n_levels,), default SKETCH_LEVELS
        Probability levels from 0 to 1.

    Returns
    -------
    ndarray of shape (n_levels, n_features)
        float32 quantiles, numpy's ``"linear"`` method, non-decreasing along the levels. A level
        that falls on one frame (the minimum, the maximum) is that frame's value rounded to
        float32, exactly; a level between two frames is within one float32 ulp of the larger of
        the two from the float64 quantile (the frames are rounded to float32 before the
        interpolation, see Notes).

    Notes
    -----
    The frames are sorted in float32, 128 features at a time in one reused buffer: rounding is
    monotone, so the sorted float32 values are the float64 order statistics rounded, and numpy
    sorts float32 about 1.7x faster than float64 on this host (x86-simd-sort, AVX2: 4.1 against
    6.8 ms for 1683 x 600 values), without an 8 MB copy of the whole clip.
    """
    q = _check_levels(levels)
    g = np.asarray(gpd, dtype=np.float64)
    if g.ndim != 2 or g.shape[0] < 1:
        raise ValueError(f"gpd has shape {g.shape}, expected (n_frames >= 1, n_features)")
    n_frames, n_features = g.shape
    pos = q * (n_frames - 1)
    lo = np.floor(pos).astype(np.intp)
    hi = np.minimum(lo + 1, n_frames - 1)
    frac = pos - lo
    out = np.empty((len(q), n_features), dtype=np.float32)
    buf = np.empty((min(_BLOCK, n_features), n_frames), dtype=np.float32)
    for start in range(0, n_features, _BLOCK):
        stop = min(start + _BLOCK, n_features)
        frames = buf[: stop - start]  # (k, n_frames), one feature per row
        np.copyto(frames, g[:, start:stop].T, casting="same_kind")
        frames.sort(axis=1)
        a = frames[:, lo].astype(np.float64)  # (k, n_levels)
        b = frames[:, hi]
        vals = a + frac * (b - a)
        # Where both frames round to the same value take it as it is: a feature beyond float32's
        # range is inf in both, and inf - inf would make the interpolation nan.
        out[:, start:stop] = np.where(b == a, a, vals).T
    return out


def _check_sketches(
    sketches: np.ndarray, n_frames: np.ndarray | Sequence[int], levels: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(sketches)
    if s.ndim != 3 or s.shape[0] < 1:
        raise ValueError(
            f"sketches has shape {s.shape}, expected (n_clips >= 1, n_levels, n_features)"
        )
    if s.shape[1] != len(levels):
        raise ValueError(
            f"sketches have {s.shape[1]} levels but levels has {len(levels)}; "
            "sketches made with other levels cannot be merged"
        )
    t = np.asarray(n_frames, dtype=np.float64).reshape(-1)
    if t.shape != (s.shape[0],):
        raise ValueError(f"n_frames has {t.size} entries for {s.shape[0]} sketches")
    if np.any(t < 1) or np.any(t != np.round(t)):
        raise ValueError("n_frames must hold positive integer frame counts")
    return s, t


# A block of features holds about this many sketch values (16 MB of float32), and at least
# _MIN_BLOCK features, so that copying it out of the (n_clips, n_levels, n_features) sketches
# reads whole cache lines.
_MAX_WORK = 1 << 22
_MIN_BLOCK = 16
# Segments narrower than this share of the feature's range are jumps (see _events): it moves a
# quantile by at most 2**-36 of the range, far below the bisection's 2**-30 that it replaced.
_NARROW = 2.0**-36


# The sweep's end is found among the first (last) _END_LEVELS levels of every clip, where the
# tails' breakpoints are: a quarter of the data to partition instead of all of it.
_END_LEVELS = 8


def _first_events(n_candidates: int, n_frames_target: float) -> int:
    """Breakpoints before the first sweep's end, for a tail that ``n_frames_target`` frames decide.

    Every clip with a breakpoint beyond the answer adds at least one frame there, and a clip adds
    its next level's breakpoint after a few more frames, so a few breakpoints per tail frame
    suffice (the dev clips resampled to 3634: at most 1.9 below the 0.1st percentile and 2.8
    above the 99.9th, medians 0.8 and 0.9); a feature that needs more is redone with four times
    as many.
    """
    return int(min(n_candidates, 3 * math.ceil(n_frames_target) + 64))


def _events(
    v: np.ndarray,
    t: np.ndarray,
    q: np.ndarray,
    col: np.ndarray,
    clip: np.ndarray,
    level: np.ndarray,
    tol: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Value, jump and slope change of the merged count at some breakpoints of a block.

    Parameters
    ----------
    v : ndarray of shape (n_clips, n_levels, f)
        float32 sketch values of a block of ``f`` features.
    t : ndarray of shape (n_clips,)
        Frame counts.
    q : ndarray of shape (n_levels,)
        The levels.
    col, clip, level : ndarray of int, same shape
        Feature (column of ``v``), clip and level of each breakpoint.
    tol : ndarray, same shape
        Width below which a segment counts as a jump (``_NARROW`` of the feature's range).

    Returns
    -------
    value, jump, dslope : ndarray, the shape of ``col``
        float64. ``G`` jumps by ``jump`` frames at ``value`` (1 at a clip's minimum; the frames
        between two equal sketch values) and its slope (frames per unit) grows by ``dslope``.
    """
    n_levels = v.shape[1]
    x = v[clip, level, col].astype(np.float64)
    tm1 = t[clip] - 1.0
    nxt, prv = np.minimum(level + 1, n_levels - 1), np.maximum(level - 1, 0)
    w_next = v[clip, nxt, col].astype(np.float64) - x  # 0 at the last level
    w_prev = x - v[clip, prv, col].astype(np.float64)  # 0 at level 0
    dq_next, dq_prev = q[nxt] - q[level], q[level] - q[prv]
    # A segment narrower than tol (of the feature's range) is a jump at its start: its slope
    # would be so steep that adding and later removing it in a running sum leaves round-off of
    # whole frames (seen at 1e-9-wide segments of a feature with values near 1e-9).
    wide_next, wide_prev = w_next > tol, w_prev > tol
    after = np.where(wide_next, tm1 * dq_next / np.where(wide_next, w_next, 1.0), 0.0)
    before = np.where(wide_prev, tm1 * dq_prev / np.where(wide_prev, w_prev, 1.0), 0.0)
    jump = (level == 0) + np.where(wide_next, 0.0, tm1 * dq_next)  # dq_next 0 at the top
    return x, jump, after - before


def _jump_at(
    v: np.ndarray, t: np.ndarray, q: np.ndarray, x: np.ndarray, tol: np.ndarray
) -> np.ndarray:
    """Total jump of the merged count at ``x`` (f,) float32 for each feature of the block ``v``."""
    eq = v == x[None, None, :]  # (n_clips, n_levels, f)
    width = v[:, 1:].astype(np.float64) - v[:, :-1]
    flat_pair = eq[:, :-1] & (width <= tol[None, None, :])  # narrow segments starting at x
    weight = (t[:, None] - 1.0) * np.diff(q)[None, :]  # (n_clips, n_levels - 1) frames
    return eq[:, 0].sum(axis=0) + np.einsum("clf,cl->f", flat_pair, weight)


def _crossing(
    key: np.ndarray, jump: np.ndarray, dslope: np.ndarray, target: float, strict: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Where a piecewise-linear count given by its sorted events first reaches ``target``.

    ``key`` (r, k) is sorted along each row, ``jump`` and ``dslope`` are the events' jumps and
    slope changes; the count is 0 before the first event. Returns the smallest point where the
    count is ``>= target`` (``> target`` when ``strict``) and whether the row reaches it.
    """
    slope = np.maximum(np.cumsum(dslope, axis=1), 0.0)  # slope right after each event
    slope_before = np.zeros_like(slope)
    slope_before[:, 1:] = slope[:, :-1]
    gap = np.zeros_like(key)
    gap[:, 1:] = np.diff(key, axis=1)
    after = np.cumsum(slope_before * gap + jump, axis=1)  # count right after each event
    before = after - jump
    hit = after > target if strict else after >= target
    k = np.argmax(hit, axis=1)[:, None]
    km1 = np.maximum(k - 1, 0)
    b_k = np.take_along_axis(key, k, axis=1)[:, 0]
    b_prev = np.take_along_axis(key, km1, axis=1)[:, 0]
    in_gap = np.take_along_axis(before > target if strict else before >= target, k, axis=1)[:, 0]
    s = np.take_along_axis(slope_before, k, axis=1)[:, 0]
    g_prev = np.take_along_axis(after, km1, axis=1)[:, 0]
    step = (target - g_prev) / np.where(in_gap, s, 1.0)
    x = np.where(in_gap, np.clip(b_prev + step, b_prev, b_k), b_k)
    return x, hit[:, -1]


def _sweep(
    v: np.ndarray,
    t: np.ndarray,
    q: np.ndarray,
    cols: np.ndarray,
    thr: np.ndarray,
    targets: np.ndarray,
    upper: bool,
    tol: np.ndarray,
) -> tuple[list[np.ndarray], np.ndarray]:
    """Quantiles of some features of a block from their breakpoints up to ``thr``.

    ``thr`` (r,) float32 is a sketch value of each feature ``cols`` (r,) of ``v``
    (n_clips, n_levels, f); the sweep runs from the bottom (from the top when ``upper``) to it.
    Returns the quantile of each target for every feature, and whether each feature reaches all
    of its targets by ``thr`` (the others need a farther ``thr``).
    """
    n = cols.size
    # A clip has breakpoints before thr only if its minimum (maximum) is: a sketch is sorted.
    ends = v[:, -1 if upper else 0][:, cols]  # (n_clips, r)
    clip_i, r_i = np.nonzero(ends > thr if upper else ends < thr)
    vals = v[clip_i, :, cols[r_i]]  # (n_pairs, n_levels)
    pair, level = np.nonzero(vals > thr[r_i, None] if upper else vals < thr[r_i, None])
    r_loc, clip = r_i[pair], clip_i[pair]
    order = np.argsort(r_loc, kind="stable")
    r_loc, clip, level = r_loc[order], clip[order], level[order]
    counts = np.bincount(r_loc, minlength=n)
    k = int(counts.max(initial=0)) + 1  # a pad at thr closes every row
    pos = np.arange(r_loc.size) - (np.cumsum(counts) - counts)[r_loc]
    sign = -1.0 if upper else 1.0  # the upper sweep runs on -x
    key = np.repeat(sign * thr.astype(np.float64)[:, None], k, axis=1)  # pads at thr
    jump = np.zeros((n, k))
    dslope = np.zeros((n, k))
    x, jmp, ds = _events(v, t, q, cols[r_loc], clip, level, tol[cols[r_loc]])
    key[r_loc, pos] = sign * x
    jump[r_loc, pos] = jmp
    dslope[r_loc, pos] = sign * ds  # W's slope in -x is G's in x
    order = np.argsort(key, axis=1)
    key = np.take_along_axis(key, order, axis=1)
    jump = np.take_along_axis(jump, order, axis=1)
    dslope = np.take_along_axis(dslope, order, axis=1)
    # The last column is a pad at thr. Without thr's own jumps the count is exact below thr;
    # the rows that do not reach a target there get those jumps and a second look.
    answers, ok = [], np.ones(n, dtype=bool)
    for target in targets:
        ans, found = _crossing(key, jump, dslope, float(target), strict=upper)
        answers.append(ans)
        ok &= found
    if not ok.all():
        miss = np.flatnonzero(~ok)
        jump[miss, -1] = _jump_at(v[:, :, cols[miss]], t, q, thr[miss], tol[cols[miss]])
        ok[miss] = True
        for i, target in enumerate(targets):
            ans, found = _crossing(key[miss], jump[miss], dslope[miss], float(target), upper)
            answers[i][miss] = ans
            ok[miss] &= found
    return [sign * a for a in answers], ok


def _block_quantiles(v: np.ndarray, t: np.ndarray, q: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """Return the merged quantiles of one block of features, exact on the merged count.

    Parameters
    ----------
    v : ndarray of shape (n_clips, n_levels, f)
        float32 sketch values, non-decreasing along the levels.
    t : ndarray of shape (n_clips,)
        Frame counts.
    q : ndarray of shape (n_levels,)
        The levels.
    probs : ndarray of shape (n_q,)
        Probabilities in [0, 1].

    Returns
    -------
    ndarray of shape (n_q, f)
        float64 quantiles.

    Notes
    -----
    ``G`` is piecewise linear between the sorted breakpoints (all sketch values of a feature),
    so its crossing of the target is found exactly from the breakpoints on one side of it: a
    quantile at ``p <= 0.5`` sweeps up from the minimum, counting ``G`` itself; one above sweeps
    down from the maximum, counting the frames at or above ``x``, ``W(x) = N - G(x^-)``, on
    ``-x`` (where the answer is the smallest ``-x`` with ``W > N - target``). Only the
    breakpoints before the ``k``-th value of the clips' first (last) levels from the end
    (``np.partition``) are gathered; a feature whose crossing lies beyond is redone with
    ``4 k``.
    """
    n_clips, n_levels, f = v.shape
    total = float(t.sum())
    tol = _NARROW * (v[:, -1].max(axis=0).astype(np.float64) - v[:, 0].min(axis=0))  # (f,)
    out = np.empty((len(probs), f))
    for upper in (False, True):
        which = np.flatnonzero((probs > 0.5) == upper)
        if which.size == 0:
            continue
        if upper:  # W(x) = N - G(x^-) > N - target, on -x
            targets = (1.0 - probs[which]) * (total - 1.0)
            need = float(targets.max()) + 1.0
        else:
            targets = probs[which] * (total - 1.0) + 1.0
            need = float(targets.max())
        n_end = min(n_levels, _END_LEVELS)
        ends = v[:, n_levels - n_end :] if upper else v[:, :n_end]  # (n_clips, n_end, f)
        n_cand = n_clips * n_end
        pending = [(np.arange(f), _first_events(n_cand, need))]
        while pending:
            cols_all, k = pending.pop()
            group = max(1, _MAX_WORK // (n_levels * k))  # a sweep of up to n_levels k events
            for g in range(0, cols_all.size, group):
                cols = cols_all[g : g + group]
                if k == n_cand:  # the whole feature, up to its far extreme
                    thr = v[:, 0, cols].min(axis=0) if upper else v[:, -1, cols].max(axis=0)
                else:  # the k-th value of the end levels from the end: at least k before it
                    e = ends[:, :, cols].reshape(n_cand, cols.size)
                    kth = n_cand - k if upper else k - 1
                    thr = np.partition(e, kth, axis=0)[kth]
                ans, ok = _sweep(v, t, q, cols, thr, targets, upper, tol)
                if k == n_cand:  # G reaches N there: found up to round-off
                    ok[:] = True
                for j, a in zip(which, ans, strict=True):
                    out[j, cols[ok]] = a[ok]
                if not ok.all():
                    pending.append((cols[~ok], min(n_cand, 4 * k)))
    return out


def sketch_quantiles(
    sketches: np.ndarray,
    n_frames: np.ndarray | Sequence[int],
    q: np.ndarray | Sequence[float],
    *,
    levels: np.ndarray | Sequence[float] = SKETCH_LEVELS,
) -> np.ndarray:
    """Quantiles of the pooled frames of many clips, from their sketches alone.

    Parameters
    ----------
    sketches : ndarray of shape (n_clips, n_levels, n_features)
        Sketches of :func:`compute_sketch`: finite, non-decreasing along the levels.
    n_frames : array_like of shape (n_clips,)
        Frames behind each sketch (its weight).
    q : array_like of shape (n_q,)
        Probabilities in [0, 1] (0.001 for the 0.1st percentile).
    levels : array_like of shape (n_levels,), default SKETCH_LEVELS
        The levels the sketches were made with.

    Returns
    -------
    ndarray of shape (n_q, n_features)
        float64 merged quantiles (see the module docstring for the merged count function).
    """
    lv = _check_levels(levels)
    s_all, t = _check_sketches(sketches, n_frames, lv)
    probs = np.asarray(q, dtype=np.float64).reshape(-1)
    if np.any((probs < 0) | (probs > 1)):
        raise ValueError(f"q must lie in [0, 1], got {probs.tolist()}")
    n_clips, n_levels, n_features = s_all.shape
    out = np.empty((len(probs), n_features))
    step = max(_MIN_BLOCK, _MAX_WORK // (n_clips * n_levels))
    for start in range(0, n_features, step):
        cols = slice(start, min(start + step, n_features))
        # (f, n_clips, n_levels): each feature's breakpoints contiguous, float32 as stored
        v = np.ascontiguousarray(s_all[:, :, cols], dtype=np.float32)  # (n_clips, n_levels, f)
        if not np.isfinite(v).all():
            raise ValueError("sketches hold non-finite values")
        if np.any(v[:, 1:] < v[:, :-1]):
            raise ValueError("sketch values must not decrease along the levels")
        out[:, cols] = _block_quantiles(v, t, lv, probs)
    return out


def merge_sketches(
    sketches: np.ndarray,
    n_frames: np.ndarray | Sequence[int],
    *,
    levels: np.ndarray | Sequence[float] = SKETCH_LEVELS,
) -> tuple[np.ndarray, int]:
    """Collapse many sketches into one sketch of their pooled frames.

    Useful to reduce a large set in stages (per shard, then globally). A collapsed sketch is an
    approximation of a sketch of the pooled frames; prefer passing all clip sketches to
    :func:`sketch_quantiles` when they are at hand.

    Parameters
    ----------
    sketches : ndarray of shape (n_clips, n_levels, n_features)
        Sketches of :func:`compute_sketch`.
    n_frames : array_like of shape (n_clips,)
        Frames behind each sketch.
    levels : array_like of shape (n_levels,), default SKETCH_LEVELS
        The levels of the input and output sketches.

    Returns
    -------
    sketch : ndarray of shape (n_levels, n_features)
        float32 sketch of the pooled frames.
    n_frames : int
        Total frame count, the weight of the merged sketch.
    """
    lv = _check_levels(levels)
    merged = sketch_quantiles(sketches, n_frames, lv, levels=lv)
    merged = np.maximum.accumulate(merged, axis=0)  # monotone despite round-off
    return merged.astype(np.float32), int(np.sum(n_frames))
