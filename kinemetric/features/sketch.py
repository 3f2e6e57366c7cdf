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
with ``G(x) >= p (N - 1) + 1``, ``N = sum_c T_c``, numpy's convention for the pooled frames; it is
found by a vectorised bisection over all features at once. For one clip the merge returns the
clip's own (interpolated) quantiles; a feature that is the same constant in every clip merges to
that constant exactly.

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

# Work arrays of the bisection hold at most this many elements (about 8 MB of float64).
_MAX_WORK = 1 << 20
# Bisection steps: the bracket shrinks to 2**-30 of the feature's range (float32 sketch values
# carry 24 bits), then one linear-interpolation step lands on the merged count function.
_BISECTION_STEPS = 30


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
    if not np.isfinite(s).all():
        raise ValueError("sketches hold non-finite values")
    return s, t


class _Counter:
    """Evaluates the merged count ``G(x)`` of frames at or below ``x`` for a block of features.

    ``s32`` is (n_clips, n_levels, f) float32 (the stored sketch values, compared exactly), ``t``
    (n_clips,) frame counts and ``q`` (n_levels,) the levels. ``__call__(x)`` takes ``x`` of shape
    (n_q, f) and returns ``G(x)`` of the same shape.
    """

    def __init__(self, s32: np.ndarray, t: np.ndarray, q: np.ndarray) -> None:
        n_clips, n_levels, f = s32.shape
        self.s32, self.q, self.n_levels = s32, q, n_levels
        self.flat = s32.astype(np.float64).ravel()
        # flat index of (clip, level 0, feature); level k adds k * f
        self.base = (np.arange(n_clips)[:, None] * n_levels * f + np.arange(f)[None, :])[None]
        self.f = f
        self.tc = t[None, :, None]  # (1, n_clips, 1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        # s <= x for float32 s and float64 x  <=>  s <= the largest float32 not above x
        x32 = x.astype(np.float32)
        x32 = np.where(x32.astype(np.float64) > x, np.nextafter(x32, np.float32(-np.inf)), x32)
        le = self.s32[None] <= x32[:, None, None, :]  # (n_q, n_clips, n_levels, f)
        below = le.view(np.int8).sum(axis=2, dtype=np.int16)  # (n_q, n_clips, f)
        k = np.clip(below - 1, 0, self.n_levels - 2)
        idx = self.base + k * self.f
        v0 = np.take(self.flat, idx)
        v1 = np.take(self.flat, idx + self.f)
        width = v1 - v0
        ok = width > 0
        frac = np.where(ok, (x[:, None] - v0) / np.where(ok, width, 1.0), 0.0)
        q0 = self.q[k]
        level = q0 + np.clip(frac, 0.0, 1.0) * (self.q[k + 1] - q0)
        counts = np.where(
            below == 0,
            0.0,
            np.where(below == self.n_levels, self.tc, 1.0 + (self.tc - 1.0) * level),
        )
        return counts.sum(axis=1)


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
        Sketches of :func:`compute_sketch`.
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
    target = probs[:, None] * (t.sum() - 1.0) + 1.0  # (n_q, 1) frames at or below the answer
    out = np.empty((len(probs), n_features))
    step = max(1, _MAX_WORK // (n_clips * n_levels * max(1, len(probs))))
    for start in range(0, n_features, step):
        cols = slice(start, min(start + step, n_features))
        s = np.ascontiguousarray(s_all[:, :, cols], dtype=np.float32)  # (n_clips, n_levels, f)
        count = _Counter(s, t, lv)
        lo = np.broadcast_to(s[:, 0].min(axis=0).astype(np.float64), (len(probs), s.shape[2]))
        lo = lo.copy()
        hi = np.broadcast_to(s[:, -1].max(axis=0).astype(np.float64), lo.shape).copy()
        g_lo = count(lo)
        g_hi = np.full(lo.shape, t.sum())
        done = g_lo >= target  # the minimum already holds enough frames
        ans = lo.copy()
        for _ in range(_BISECTION_STEPS):
            if np.all(done | (hi - lo <= 0)):
                break
            mid = 0.5 * (lo + hi)
            g_mid = count(mid)
            up = g_mid >= target
            hi, g_hi = np.where(up, mid, hi), np.where(up, g_mid, g_hi)
            lo, g_lo = np.where(up, lo, mid), np.where(up, g_lo, g_mid)
        # G is linear inside the final bracket unless a knot (a jump) lies in it: interpolate,
        # and where the interpolated point falls short of the target (a jump), take the upper end,
        # which is still the exact maximum when the answer is the largest value.
        span = g_hi - g_lo
        frac = np.where(span > 0, (target - g_lo) / np.where(span > 0, span, 1.0), 1.0)
        interp = lo + np.clip(frac, 0.0, 1.0) * (hi - lo)
        short = count(interp) < target - 1e-9 * t.sum()
        out[:, cols] = np.where(done, ans, np.where(short, hi, interp))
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
