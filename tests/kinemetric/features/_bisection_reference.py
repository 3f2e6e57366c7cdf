"""The merge of sketches as it was before the exact sweep (a vectorised bisection), kept as the
reference the new merge is pinned to (tests/kinemetric/features/test_sketch.py)."""

from __future__ import annotations

from typing import Any

import numpy as np

from kinemetric.features.sketch import SKETCH_LEVELS

_MAX_WORK = 1 << 20
_BISECTION_STEPS = 30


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


def bisection_quantiles(
    sketches: Any, n_frames: Any, q: Any, *, levels: Any = SKETCH_LEVELS
) -> Any:
    """``sketch_quantiles`` as it was: 30 bisection steps on G, then one interpolation."""
    lv = np.asarray(levels, dtype=np.float64)
    s_all = np.asarray(sketches)
    t = np.asarray(n_frames, dtype=np.float64).reshape(-1)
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
