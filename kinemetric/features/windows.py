"""Segment search: descriptors of time windows inside a long take.

A clip is one descriptor vector (:mod:`kinemetric.features.descriptor`). To find a motion inside a
long take, the take is cut into overlapping windows at a few time scales (:class:`WindowSpec`),
and each window gets the vector that
:func:`~kinemetric.features.descriptor.compute_descriptor` gives for the window's frames alone,
with the take's body size. The vectors are raw (unscaled) values of the same blocks, so a model's
``feature_scale`` and ``components`` apply to them unchanged, and a query clip's embedding is
compared with every window's.

**Windows** (:func:`window_frames`). A scale of ``s`` seconds is ``round(s * fps)`` frames; its
windows start every ``round(stride_frac * length)`` frames, and a last window is aligned to the
take's end when the stride does not land on it, so every frame is covered at every scale that
fits. A scale longer than the take gives no window; a take shorter than every scale gives one
window covering it. A window never leaves the frames it is computed on: the windows of one clip's
frames describe that clip only. :func:`scale_mask` picks the windows whose scale is near a query's
duration (a search compares a query with windows about as long as itself), and
:func:`non_max_suppression` keeps the best of overlapping hits of one take (greedy by distance,
temporal IoU, :func:`temporal_iou`).

**Computation** (:func:`compute_clip_and_windows`): the GPD of every frame once, in chunks of
``CHUNK_FRAMES`` (with the lookback of :mod:`kinemetric.features.stats`), and then O(1) work per
window and feature:

- ``vgpd`` and ``pose_mean``: per chunk, prefix sums of ``g - c`` and ``(g - c)^2`` about the
  chunk's own mean ``c``, read at the window boundaries only; a window's mean and variance are a
  difference of two of them, or, for a window that straddles two chunks, the two pieces merged by
  Chan's update. The sums restart at every chunk, so their round-off grows with the chunk
  (4096 frames), not with the take. The take's own statistics (the clip vector and its sketch)
  come from the same chunks.
- ``root_motion``, ``joint_speed``, ``order``: prefix sums over the take's per-frame values (the
  root's velocity in the body frame, the yaw rate, the height; every joint's speed and
  acceleration; the ``J_c`` coordinates), in extended precision. ``np.gradient`` of a window's own
  frames is the take's central difference everywhere but at the window's ends, where it is
  one-sided: those one or two edge frames are recomputed per window and put in place of the
  take's. Height range is a sparse-table range maximum. Windows shorter than 8 frames gather their
  frames and call the descriptor's own functions.

**Exactness.** Every block of a window equals ``compute_descriptor`` of the window's frames alone
to round-off (tests: within 1e-9 of the block's largest value, ``test_windows.py``; 3e-11 on real
takes). GPD gives a degenerate plane (nearly collinear joints: a straight leg or arm) the last valid
normal before the frame, and a clip's leading degenerate frames the first valid one after them
(none valid: normal 0); the take's per-frame GPD would give a window starting on a degenerate plane
the take's earlier normal instead. :func:`_plane_fix` corrects those windows' sums, before the
pass, from prefix sums over the frames of such leading runs of each frame's plane features
(``JP_d``, ``LP_a``, ``PP_a``) with the plane's next valid normal minus those with the take's
(computed once per frame, not per window); the pass adds the correction to the window's float64
mean and variance before it stores them, so a float32 output is rounded once (a plane never valid
in the window: its features are 0). On 20 dev clips chained
(1,883 frames, 793 windows) the left-leg plane is degenerate in 5.3 % of the frames and 27 windows
start so; without the fix their GPD blocks were off by up to 0.9 of the block's largest value. Not
handled the same way: a degenerate *hip heading* (hips and shoulders both vertical) at a window's
first frames, which takes the take's earlier heading; normal capture has none.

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
from numpy.typing import ArrayLike

from kinemetric.features.descriptor import (
    _J_C,
    _MIN_PATH,
    _SHOULDERS_FIRST,
    DEFAULT_DESCRIPTOR,
    ROOT_MOTION_FEATURES,
    Descriptor,
    _body_axes,
    _body_coordinates,
    _faded_direction,
    _joint_speed_of_body,
    _root_motion,
    get_descriptor,
)
from kinemetric.features.descriptor import _LANK as _LANK_JOINT
from kinemetric.features.descriptor import _RANK as _RANK_JOINT
from kinemetric.features.descriptor import _ROOT as _ROOT_JOINT
from kinemetric.features.gpd import (
    _T as _GPD_TABLES,
)
from kinemetric.features.gpd import (
    N_GPD_FEATURES,
    N_JOINTS,
    _angle,
    _dot,
    _line_units,
    _plane_normals,
    _plane_validity,
    block_slice,
    compute_gpd,
)
from kinemetric.features.sketch import compute_sketch
from kinemetric.features.stats import (
    CHUNK_FRAMES,
    LOOKBACK_FRAMES,
    PYRAMID_LEVELS,
    SKETCH_FRAMES,
    FrameStatistics,
    merge_moments,
    pyramid_edges,
)

__all__ = [
    "DEFAULT_MATCH",
    "DEFAULT_WINDOWS",
    "SCALES_S",
    "WindowSpec",
    "Windows",
    "compute_clip_and_windows",
    "compute_windows",
    "non_max_suppression",
    "range_vectors",
    "scale_mask",
    "temporal_iou",
    "window_frames",
]


#: The default scales: 1 to 16 s in steps of sqrt(2) (1, 1.41, 2, 2.83, 4, 5.66, 8, 11.31, 16).
#: Chosen on the dev takes with :data:`DEFAULT_MATCH` (docs/RESULTS.md, "Segment search"):
#: against 1, 2, 4, 8, 16 s, +0.024 +- 0.006 precision at 5 of distinct pieces, 1.7x the windows.
SCALES_S: tuple[float, ...] = tuple(round(2 ** (k / 2), 2) for k in range(9))


@dataclass(frozen=True)
class WindowSpec:
    """The time scales and stride of a take's windows.

    Parameters
    ----------
    scales_s : tuple of float, default SCALES_S
        Window lengths in seconds (each rounded to whole frames, at least 2).
    stride_frac : float, default 0.25
        Step between window starts, as a fraction of the window's length (rounded to whole frames,
        at least 1).
    """

    scales_s: tuple[float, ...] = SCALES_S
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

_SMALL_SIZES = {
    "root_motion": len(ROOT_MOTION_FEATURES),
    "joint_speed": 3 * N_JOINTS,
    "order": (_J_C.stop - _J_C.start) * sum(PYRAMID_LEVELS),
}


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
    *,
    dtype: type[np.floating] = np.float64,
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
    dtype : {np.float64, np.float32}, default np.float64
        Type of the returned vectors (computed in float64 either way).

    Returns
    -------
    Windows
        One row per window of :func:`window_frames`; row ``i`` equals
        ``compute_descriptor(descriptor, stats, positions[a:b], body_size, fps)`` with ``stats``
        the frame statistics of ``positions[a:b]`` alone, to round-off (module docstring,
        "Exactness").
    """
    return compute_clip_and_windows(
        positions, body_size, fps, descriptor, spec, with_sketch=False, dtype=dtype
    )[1]


def compute_clip_and_windows(
    positions: np.ndarray,
    body_size: float,
    fps: float,
    descriptor: str | Descriptor = DEFAULT_DESCRIPTOR,
    spec: WindowSpec = DEFAULT_WINDOWS,
    *,
    with_sketch: bool = True,
    dtype: type[np.floating] = np.float64,
    chunk_frames: int = CHUNK_FRAMES,
    sketch_frames: int = SKETCH_FRAMES,
) -> tuple[FrameStatistics, Windows]:
    """Compute the take's own frame statistics and its windows' vectors in one GPD pass.

    Parameters
    ----------
    positions, body_size, fps, descriptor, spec, dtype
        As for :func:`compute_windows`.
    with_sketch : bool, default True
        Compute the take's frame sketch (what storing a clip needs).
    chunk_frames : int, default CHUNK_FRAMES
        Frames of GPD held at a time (raised to the longest window when shorter).
    sketch_frames : int, default SKETCH_FRAMES
        Most frames behind the sketch of a longer take (evenly spaced, as
        :func:`~kinemetric.features.stats.frame_statistics`).

    Returns
    -------
    FrameStatistics
        What :func:`~kinemetric.features.stats.frame_statistics` gives for the whole take (to
        round-off; see the module docstring for the sketch of a take longer than
        ``chunk_frames``): ``compute_descriptor`` of it is the take's clip vector.
    Windows
        As :func:`compute_windows`.
    """
    desc = get_descriptor(descriptor)
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (N_JOINTS, 3):
        raise ValueError(f"positions has shape {p.shape}, expected (n_frames, {N_JOINTS}, 3)")
    if not (math.isfinite(body_size) and body_size > 0):
        raise ValueError(f"body_size={body_size!r} must be a positive finite number")
    n = p.shape[0]
    starts, stops, scales = window_frames(n, fps, spec)
    chunk = max(int(chunk_frames), int((stops - starts).max()))
    vectors = np.empty((starts.shape[0], desc.n_features), dtype=dtype)
    cols = desc.block_slices()
    # The pass computes the window means and variances even when the vector holds only one.
    means = (
        vectors[:, cols["pose_mean"]]
        if "pose_mean" in cols
        else np.empty((starts.shape[0], N_GPD_FEATURES))
    )
    variances = vectors[:, cols["vgpd"]] if "vgpd" in cols else None
    fix = _plane_fix(p, body_size, starts, stops, chunk)
    pass_ = _gpd_pass(
        p, body_size, starts, stops, chunk, with_sketch, sketch_frames, means, variances, fix
    )
    small = _small_blocks(desc, p, body_size, fps, starts, stops, pass_.j_c)
    for name, values in small.items():
        vectors[:, cols[name]] = values
    windows = Windows(starts / fps, stops / fps, scales, vectors)
    return pass_.clip, windows


def range_vectors(
    positions: np.ndarray,
    body_size: float,
    fps: float,
    starts: ArrayLike,
    stops: ArrayLike,
    descriptor: str | Descriptor = DEFAULT_DESCRIPTOR,
) -> np.ndarray:
    """Raw descriptor vectors of arbitrary frame ranges of one take, from one GPD pass.

    What :func:`compute_windows` does for the windows of a :class:`WindowSpec`, for any ranges
    ``[starts[i], stops[i])`` (a query-time refinement of a hit's boundaries,
    :mod:`kinemetric.features.refine`, asks for many overlapping ranges of a few seconds).

    Parameters
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        Canonical joints in metres, Y-up, at ``fps``.
    body_size : float
        Length scale in metres, as for :func:`compute_windows`.
    fps : float
        Frame rate of ``positions``.
    starts, stops : array_like of int, shape (n_ranges,)
        Frame ranges, ``0 <= start``, ``start + 2 <= stop <= n_frames``.
    descriptor : str or Descriptor, default DEFAULT_DESCRIPTOR
        Which descriptor.

    Returns
    -------
    ndarray of shape (n_ranges, n_features)
        float64; row ``i`` is ``compute_descriptor`` of ``positions[starts[i]:stops[i]]`` alone,
        to round-off (module docstring, "Exactness").
    """
    desc = get_descriptor(descriptor)
    take = np.asarray(positions, dtype=np.float64)
    a = np.asarray(starts, dtype=np.int64).reshape(-1)
    b = np.asarray(stops, dtype=np.int64).reshape(-1)
    if take.ndim != 3 or take.shape[1:] != (N_JOINTS, 3):
        raise ValueError(f"positions has shape {take.shape}, expected (n_frames, {N_JOINTS}, 3)")
    if a.shape != b.shape or a.size == 0:
        raise ValueError(f"starts and stops have shapes {a.shape}, {b.shape}: give equal, >= 1")
    if (a < 0).any() or (b - a < 2).any() or (b > take.shape[0]).any():
        raise ValueError(f"ranges must satisfy 0 <= start, start + 2 <= stop <= {take.shape[0]}")
    blocks = {
        "pose_mean": np.empty((a.shape[0], N_GPD_FEATURES)),
        "vgpd": np.empty((a.shape[0], N_GPD_FEATURES)),
    }
    longest = max(CHUNK_FRAMES, int((b - a).max()))
    fix = _plane_fix(take, body_size, a, b, longest)
    gpd = _gpd_pass(
        take,
        body_size,
        a,
        b,
        longest,
        False,
        SKETCH_FRAMES,
        blocks["pose_mean"],
        blocks["vgpd"],
        fix,
    )
    blocks.update(_small_blocks(desc, take, body_size, fps, a, b, gpd.j_c))
    return np.concatenate([blocks[block.name] for block in desc.blocks], axis=1)


@dataclass(frozen=True, eq=False)
class _Pass:
    """What one chunked GPD pass over a take keeps (:func:`_gpd_pass`)."""

    clip: FrameStatistics
    j_c: np.ndarray  # (n_frames, 45) the J_c columns of every frame


@dataclass(frozen=True, eq=False)
class _ChunkSums:
    """Prefix sums of one chunk's GPD about the chunk's mean, at the window boundaries in it."""

    pos: np.ndarray  # (n_pos,) absolute frames, ascending, the chunk's first and end included
    s1: np.ndarray  # (n_pos, 1683) sum over [chunk start, pos) of (g - centre)
    s2: np.ndarray  # (n_pos, 1683) ... of (g - centre)^2
    centre: np.ndarray  # (1683,) the chunk's mean

    def at(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.searchsorted(self.pos, frames)
        return self.s1[i], self.s2[i]


def _gpd_pass(
    p: np.ndarray,
    scale: float,
    starts: np.ndarray,
    stops: np.ndarray,
    chunk: int,
    with_sketch: bool,
    sketch_frames: int,
    out_mean: np.ndarray | None,
    out_var: np.ndarray | None,
    fix: _PlaneFix | None = None,
) -> _Pass:
    """GPD once per frame, in chunks, kept only as sums at the window boundaries.

    A window lies in one chunk or straddles two (no window is longer than a chunk): its sums are
    the difference of two prefix sums of its chunk, or the remainder of the first chunk and the
    start of the next merged by Chan's update. Prefix sums restart at each chunk about the chunk's
    own mean, so their round-off grows with the chunk's length, not the take's.
    """
    n = p.shape[0]
    n_win = starts.shape[0]
    segments = pyramid_edges(n)
    bounds = np.unique(
        np.concatenate(
            [starts, stops, np.ravel(segments), np.arange(0, n, chunk), np.array([n])]
        ).astype(np.int64)
    )
    if out_mean is None:
        out_mean = np.empty((n_win, N_GPD_FEATURES))
    if out_var is None:
        out_var = np.empty((n_win, N_GPD_FEATURES))
    j_c = np.empty((n, _J_C.stop - _J_C.start))
    chunk_of_end = (stops - 1) // chunk
    seg_sum = np.zeros((len(segments), N_GPD_FEATURES))
    clip_mean = np.zeros(N_GPD_FEATURES)
    clip_m2 = np.zeros(N_GPD_FEATURES)
    seen = 0
    sketch_rows: np.ndarray | None = None
    keep = np.zeros(0, dtype=np.intp)
    if with_sketch and n > chunk:
        spaced = np.floor(np.linspace(0, n - 1, min(n, sketch_frames)) + 0.5).astype(np.intp)
        keep = np.unique(spaced)
        sketch_rows = np.empty((keep.shape[0], N_GPD_FEATURES), order="F")
    sketch = None
    buffer = np.empty((2, _FRAMES, N_GPD_FEATURES))
    previous: _ChunkSums | None = None
    for k, start in enumerate(range(0, n, chunk)):
        stop = min(start + chunk, n)
        first = max(start - LOOKBACK_FRAMES, 0)
        gpd = compute_gpd(p[first:stop], length_scale_m=scale)[start - first :]
        m = stop - start
        j_c[start:stop] = gpd[:, _J_C]
        sample = None
        if with_sketch:
            if sketch_rows is None:  # the take is one chunk: exactly frame_statistics
                sketch = compute_sketch(gpd)
            else:
                sel = np.flatnonzero((keep >= start) & (keep < stop))
                sample = (keep[sel] - start, sel, sketch_rows)
        centre = gpd.mean(axis=0)
        cuts = bounds[(bounds >= start) & (bounds < stop)] - start  # starts with 0
        sums = _ChunkSums(
            np.append(cuts + start, stop), *_prefix_at(gpd, centre, cuts, buffer, sample), centre
        )
        del gpd
        # The whole take (Chan's update over chunks, as frame_statistics).
        total1, total2 = sums.s1[-1], sums.s2[-1]
        chunk_mean = centre + total1 / m
        chunk_m2 = total2 - total1 * total1 / m
        seen = merge_moments(clip_mean, clip_m2, seen, chunk_mean, chunk_m2, m)
        for i, (seg_lo, seg_hi) in enumerate(segments):
            lo, hi = max(seg_lo, start), min(seg_hi, stop)
            if lo < hi:
                ends, _ = sums.at(np.array([lo, hi]))
                seg_sum[i] += ends[1] - ends[0] + centre * (hi - lo)
        # The windows that end in this chunk.
        done = np.flatnonzero(chunk_of_end == k)
        inside = starts[done] >= start
        _finish_inside(sums, starts, stops, done[inside], out_mean, out_var, fix)
        if not inside.all():
            assert previous is not None  # a window that starts before this chunk
            _finish_across(previous, sums, starts, stops, done[~inside], out_mean, out_var, fix)
        previous = sums
    if sketch_rows is not None:
        sketch = compute_sketch(sketch_rows)
    sizes = np.array([b - a for a, b in segments], dtype=np.float64)
    variance = np.maximum(clip_m2, 0.0) / n if n >= 2 else np.zeros(N_GPD_FEATURES)
    clip = FrameStatistics(n, clip_mean, variance, seg_sum / sizes[:, None], sketch)
    return _Pass(clip, j_c)


# Windows finished at a time (their temporaries stay in cache: 128 x 1683 float64, 1.7 MB).
_ROWS = 128


def _finish_inside(
    sums: _ChunkSums,
    starts: np.ndarray,
    stops: np.ndarray,
    rows: np.ndarray,
    out_mean: np.ndarray,
    out_var: np.ndarray,
    fix: _PlaneFix | None,
) -> None:
    """Mean and variance of the windows ``rows``, which lie inside the chunk of ``sums``."""
    for lo in range(0, rows.shape[0], _ROWS):
        r = rows[lo : lo + _ROWS]
        ia = np.searchsorted(sums.pos, starts[r])
        ib = np.searchsorted(sums.pos, stops[r])
        w = (stops[r] - starts[r]).astype(np.float64)[:, None]
        s1 = sums.s1[ib]
        s1 -= sums.s1[ia]
        s2 = sums.s2[ib]
        s2 -= sums.s2[ia]
        s1 /= w  # the mean about the centre
        mean = s1 + sums.centre
        s1 *= s1
        s1 *= w  # (sum of g - c)^2 / w
        s2 -= s1
        np.maximum(s2, 0.0, out=s2)
        s2 /= w
        _store(out_mean, out_var, r, mean, s2, w, fix)


def _finish_across(
    previous: _ChunkSums,
    sums: _ChunkSums,
    starts: np.ndarray,
    stops: np.ndarray,
    rows: np.ndarray,
    out_mean: np.ndarray,
    out_var: np.ndarray,
    fix: _PlaneFix | None,
) -> None:
    """Mean and variance of windows that start in ``previous``'s chunk and end in ``sums``'."""
    edge = int(sums.pos[0])
    for lo in range(0, rows.shape[0], _ROWS):
        r = rows[lo : lo + _ROWS]
        a, b = starts[r], stops[r]
        ma = (edge - a).astype(np.float64)[:, None]
        mb = (b - edge).astype(np.float64)[:, None]
        ia = np.searchsorted(previous.pos, a)
        ib = np.searchsorted(sums.pos, b)
        sa1 = previous.s1[-1] - previous.s1[ia]
        sa2 = previous.s2[-1] - previous.s2[ia]
        sb1, sb2 = sums.s1[ib], sums.s2[ib]
        mean_a, mean_b = previous.centre + sa1 / ma, sums.centre + sb1 / mb
        m2 = (sa2 - sa1 * sa1 / ma) + (sb2 - sb1 * sb1 / mb)
        delta = mean_b - mean_a
        w = ma + mb
        m2 += delta * delta * (ma * mb / w)
        _store(out_mean, out_var, r, mean_a + delta * (mb / w), np.maximum(m2, 0.0) / w, w, fix)


def _store(
    out_mean: np.ndarray,
    out_var: np.ndarray,
    r: np.ndarray,
    mean: np.ndarray,
    var: np.ndarray,
    w: np.ndarray,
    fix: _PlaneFix | None,
) -> None:
    """Write windows ``r``'s float64 mean and variance, corrected first where ``fix`` says."""
    if fix is not None:
        at = fix.slot[r]
        here = np.flatnonzero(at >= 0)
        if here.size:
            fix.apply(mean, var, here, at[here], w[here])
    out_mean[r] = mean
    out_var[r] = var


# The GPD columns that depend on plane normals: JP_d, LP_a and PP_a, contiguous.
_PLANE_COLUMNS = slice(block_slice("JP_d").start, block_slice("PP_a").stop)
_N_PLANES = len(_GPD_TABLES["plane_a"])
_PP = slice(
    block_slice("PP_a").start - _PLANE_COLUMNS.start, _PLANE_COLUMNS.stop - _PLANE_COLUMNS.start
)
# Each JP_d and LP_a column's plane (relative to _PLANE_COLUMNS' start), grouped by plane.
_SINGLE_PLANE = np.concatenate([_GPD_TABLES["jp_plane"], _GPD_TABLES["lp_plane"]])
_SINGLE_ORDER = np.argsort(_SINGLE_PLANE, kind="stable")
_SINGLE_EDGES = np.searchsorted(_SINGLE_PLANE[_SINGLE_ORDER], np.arange(_N_PLANES + 1))
# Which plane columns are 0 when a plane has normal 0: its JP_d and LP_a, and every PP_a with it.
_PLANE_OF_COLUMN = np.zeros((_N_PLANES, _PLANE_COLUMNS.stop - _PLANE_COLUMNS.start), dtype=bool)
_PLANE_OF_COLUMN[_SINGLE_PLANE, np.arange(_SINGLE_PLANE.shape[0])] = True
_PLANE_OF_COLUMN[_GPD_TABLES["pp_k"], _PP.start + np.arange(_PP.stop - _PP.start)] = True
_PLANE_OF_COLUMN[_GPD_TABLES["pp_m"], _PP.start + np.arange(_PP.stop - _PP.start)] = True
_PLANE_OF_COLUMN = _PLANE_OF_COLUMN.astype(np.float64)  # (10, 435) 0 / 1, for a BLAS product


@dataclass(frozen=True, eq=False)
class _PlaneFix:
    """What windows starting on a degenerate plane change in their plane features' sums.

    ``d1`` and ``d2`` are, per such window and plane column (``_PLANE_COLUMNS``), the sums over
    the window's frames of ``new - old`` and ``new^2 - old^2``, where ``old`` is the take's value
    and ``new`` the window's own; ``zero`` marks the columns that are 0 throughout the window.
    """

    slot: np.ndarray  # (n_windows,) row in d1 / d2 / zero of each window, -1 for none
    d1: np.ndarray  # (n_fixed, 435)
    d2: np.ndarray  # (n_fixed, 435)
    zero: np.ndarray  # (n_fixed, 435) bool

    def apply(
        self, mean: np.ndarray, var: np.ndarray, here: np.ndarray, at: np.ndarray, w: np.ndarray
    ) -> None:
        """Correct rows ``here`` of a block's mean and variance (rows ``at`` of the sums)."""
        m = mean[here, _PLANE_COLUMNS]
        d1 = self.d1[at] / w
        d2 = self.d2[at] / w
        second = var[here, _PLANE_COLUMNS] + m * m  # the mean of the squares
        m += d1
        v = np.maximum(second + d2 - m * m, 0.0)
        zero = self.zero[at]
        m[zero] = 0.0
        v[zero] = 0.0
        mean[here, _PLANE_COLUMNS] = m
        var[here, _PLANE_COLUMNS] = v


def _plane_fix(
    p: np.ndarray, scale: float, starts: np.ndarray, stops: np.ndarray, chunk: int
) -> _PlaneFix | None:
    """Correct windows that start on a degenerate plane to the plane features of their own frames.

    GPD gives a degenerate plane the last valid normal before the frame; a clip's leading
    degenerate frames take the first valid one after them, or 0 when the clip has none. The pass
    uses the take's per-frame GPD, so a window starting on a degenerate plane ``k`` holds, for its
    frames before the plane's first valid frame ``f`` in the window, the take's earlier normal;
    alone, the window gives them ``N[f]``, which is the plane's next valid normal at each of those
    frames. So each frame's plane features with the next valid normals (``new``) and with the
    take's (``old``) are computed once, for the frames that some window's leading run covers, and
    a window's change is a difference of prefix sums of ``new - old`` over its run: for ``JP_d``
    and ``LP_a`` of plane ``k`` over ``[a, f_k)``; for ``PP_a`` of planes ``k`` and ``m`` over
    ``[a, min f)`` with both replaced and over ``[min f, max f)`` with the later one only. A plane
    never valid in the window has normal 0, so its features are 0 throughout (``zero``). Returns
    None when no window starts on a degenerate plane.
    """
    P = np.ascontiguousarray(p.transpose(2, 1, 0))  # (3, 15, n)
    valid = _plane_validity(P)  # (10, n)
    bad_start = ~valid[:, starts]  # (10, n_windows)
    rows = np.flatnonzero(bad_start.any(axis=0))
    if rows.size == 0:
        return None
    n = p.shape[0]
    a, b = starts[rows], stops[rows]
    # Next valid frame at or after each frame, per plane (n where none).
    nxt = np.where(valid, np.arange(n), n)
    nxt = np.minimum.accumulate(nxt[:, ::-1], axis=1)[:, ::-1]  # (10, n)
    first = np.where(bad_start[:, rows], nxt[:, a], a)  # (10, n_fixed) a where valid at a
    never = first >= b  # the plane is not valid anywhere in the window
    end = np.where(never, a, first)  # each plane's leading run is [a, end)
    zero = (never.T.astype(np.float64) @ _PLANE_OF_COLUMN) > 0  # (n_fixed, 435)
    # The frames some leading run covers: [a, max end).
    reach = end.max(axis=0)
    cover = np.bincount(a, minlength=n + 1) - np.bincount(reach, minlength=n + 1)
    idx = np.flatnonzero(np.cumsum(cover[:n]) > 0)
    n_cols = _PLANE_COLUMNS.stop - _PLANE_COLUMNS.start
    d1 = np.zeros((rows.shape[0], n_cols))
    d2 = np.zeros((rows.shape[0], n_cols))
    slot = np.full(starts.shape[0], -1, dtype=np.intp)
    slot[rows] = np.arange(rows.shape[0])
    if idx.size:
        c1, c2 = _plane_prefix(P, scale, chunk, valid, nxt, idx)
        ja = np.searchsorted(idx, a)  # (n_fixed,)
        je = np.searchsorted(idx, end)  # (10, n_fixed): the run's frames are idx[ja:je]
        singles = _SINGLE_ORDER
        for k in np.flatnonzero((je > ja).any(axis=1)).tolist():
            lo, hi = _SINGLE_EDGES[k], _SINGLE_EDGES[k + 1]
            cols = singles[lo:hi]
            d1[:, cols] = (c1[lo:hi, je[k]] - c1[lo:hi, ja]).T
            d2[:, cols] = (c2[lo:hi, je[k]] - c2[lo:hi, ja]).T
        jk, jm = je[_GPD_TABLES["pp_k"]].T, je[_GPD_TABLES["pp_m"]].T  # (n_fixed, 45)
        j_lo, j_hi = np.minimum(jk, jm), np.maximum(jk, jm)
        n_pp = _PP.stop - _PP.start
        both = _SINGLE_PLANE.shape[0] + np.arange(n_pp)  # rows of c1 / c2: both replaced
        later = np.where(jk > jm, both + n_pp, both + 2 * n_pp)  # k only, m only
        for out, c in ((d1, c1), (d2, c2)):
            out[:, _PP] = c[both, j_lo] - c[both, ja[:, None]] + c[later, j_hi] - c[later, j_lo]
    return _PlaneFix(slot, d1, d2, zero)


def _plane_prefix(
    P: np.ndarray,
    scale: float,
    chunk: int,
    valid: np.ndarray,
    nxt: np.ndarray,
    idx: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Prefix sums over the frames ``idx`` of the plane features' changes (see :func:`_plane_fix`).

    Returns two ``(525, idx.size + 1)`` arrays, of ``new - old`` and ``new^2 - old^2``: column
    ``j`` sums frames ``idx[:j]``. Rows: the ``JP_d`` and ``LP_a`` columns grouped by plane
    (``_SINGLE_ORDER``), then ``PP_a`` with both planes' normals replaced, with the first plane's
    only, with the second's only. A plane's own columns change only in its degenerate frames, so
    they are computed there only, as GPD computes them (``_dot``, ``_angle``).
    """
    n = P.shape[2]
    n_planes = valid.shape[0]
    # The take's normals after the guard, chunk by chunk with the lookback, exactly as the pass
    # computed its GPD: (3, 10, n).
    normals = np.empty((3, n_planes, n))
    for start in range(0, n, chunk):
        stop = min(start + chunk, n)
        lead = max(start - LOOKBACK_FRAMES, 0)
        normals[:, :, start:stop] = _plane_normals(P[:, :, lead:stop])[:, :, start - lead :]
    inv = 1.0 / scale
    t = _GPD_TABLES
    pp_k, pp_m = t["pp_k"], t["pp_m"]
    n_pp = pp_k.shape[0]
    c1 = np.zeros((_SINGLE_PLANE.shape[0] + 3 * n_pp, idx.size + 1))
    c2 = np.zeros_like(c1)
    units = _line_units(P[:, :, idx])  # (3, 29, k)
    ahead = nxt[:, idx]  # (10, k) each plane's next valid frame (the frame itself when valid)
    plane = np.arange(n_planes)[:, None]
    n_old = normals[:, :, idx]
    n_new = np.where(ahead < n, normals[:, plane, np.minimum(ahead, n - 1)], 0.0)
    for k in np.flatnonzero((~valid[:, idx]).any(axis=1)).tolist():
        at = np.flatnonzero(~valid[k, idx])  # rows of idx where plane k is degenerate
        f = idx[at]
        rel = P[:, t["jp_joint"][t["jp_plane"] == k]][:, :, f] - P[:, t["plane_a"][k]][:, None, f]
        u = units[:, t["lp_line"][t["lp_plane"] == k]][:, :, at]  # (3, 27, m)
        lo, hi = _SINGLE_EDGES[k], _SINGLE_EDGES[k + 1]
        values = []
        for normal in (n_old[:, k][:, None, at], n_new[:, k][:, None, at]):
            jp = _dot(rel, normal)
            jp *= inv
            lp = np.empty(u.shape[1:])
            _angle(u, normal, lp)
            values.append(np.concatenate([jp, lp]))  # (39, m): JP_d then LP_a, as grouped
        was, now = values
        c1[lo:hi, 1 + at] = now - was
        c2[lo:hi, 1 + at] = now * now - was * was
    angles = np.empty((4, n_pp, idx.size))
    for i, (u, v) in enumerate(((n_old, n_old), (n_new, n_new), (n_new, n_old), (n_old, n_new))):
        _angle(u[:, pp_k], v[:, pp_m], angles[i])
    base = _SINGLE_PLANE.shape[0]
    for i in range(3):  # both replaced, the first plane's only, the second's only
        cols = slice(base + i * n_pp, base + (i + 1) * n_pp)
        c1[cols, 1:] = angles[1 + i] - angles[0]
        c2[cols, 1:] = angles[1 + i] * angles[1 + i] - angles[0] * angles[0]
    np.cumsum(c1, axis=1, out=c1)
    np.cumsum(c2, axis=1, out=c2)
    return c1, c2


# Frames centred, squared and summed at a time, frame-major (two 256 x 1683 float64 blocks, 6.9
# MB), copied from the feature-major GPD 64 features at a time.
_FRAMES = 256
_COLUMNS = 64


def _prefix_at(
    g: np.ndarray,
    centre: np.ndarray,
    cuts: np.ndarray,
    buffer: np.ndarray,
    sample: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Prefix sums of ``g - centre`` and its square at the frame offsets ``cuts`` and the end.

    ``g`` is one chunk's GPD, ``(m, 1683)`` with each feature's frames contiguous (as
    ``compute_gpd`` returns it), ``cuts`` ascending offsets starting with 0, ``buffer`` a
    ``(2, _FRAMES, 1683)`` scratch array. Returns two ``(len(cuts) + 1, 1683)`` arrays: row ``i``
    sums frames ``[0, cuts[i])`` (row 0 is zero, the last row the whole chunk). ``sample``,
    ``(frames, rows, out)``, copies the raw values of the chunk's ``frames`` into ``out[rows]``
    (the sketch's frames of a long take).

    The running sums go frame by frame over ``_FRAMES`` frames at a time, copied frame-major
    (``_COLUMNS`` features at a time, so that neither side's strides thrash the cache), each
    frame's row added to the previous one's in one vectorised add: the same additions in the same
    order as ``np.cumsum`` over each feature (so the same values), whose scalar loop along a
    feature took 1.6x as long (82 against 50 ms for a 4096-frame chunk), and a few times faster
    than summing the few-frame segments between cuts (``np.add.reduceat``).
    """
    m, n_features = g.shape
    if sample is not None:  # 32 features at a time: 4x faster than one gather of all
        frames, at, out = sample
        for c in range(0, n_features, 32):
            out[at, c : c + 32] = g[frames, c : c + 32]
    ends = np.append(cuts[1:], m)  # row i + 1 sums the frames before ends[i]
    t1 = np.zeros((cuts.shape[0] + 1, n_features))
    t2 = np.zeros((cuts.shape[0] + 1, n_features))
    g_t = g.T  # (1683, m), C-ordered
    carry1, carry2 = np.zeros(n_features), np.zeros(n_features)  # sums of the frames before
    for lo in range(0, m, _FRAMES):
        hi = min(lo + _FRAMES, m)
        x, x2 = buffer[0, : hi - lo], buffer[1, : hi - lo]
        for c in range(0, n_features, _COLUMNS):
            c_hi = min(c + _COLUMNS, n_features)
            np.subtract(g_t[c:c_hi, lo:hi].T, centre[c:c_hi], out=x[:, c:c_hi])
        np.multiply(x, x, out=x2)
        x[0] += carry1
        x2[0] += carry2
        for i in range(1, hi - lo):
            x[i] += x[i - 1]
            x2[i] += x2[i - 1]
        sel = np.flatnonzero((ends > lo) & (ends <= hi))
        t1[1 + sel] = x[ends[sel] - 1 - lo]
        t2[1 + sel] = x2[ends[sel] - 1 - lo]
        carry1[:], carry2[:] = x[-1], x2[-1]
    return t1, t2


# Windows of one scale handled at a time by the gathered small blocks (bounds their frames).
_WINDOW_BATCH = 256
# Windows shorter than this take the gathered path for the small blocks (their edge frames
# overlap); longer ones the prefix sums.
_MIN_PREFIX_FRAMES = 8


def _small_blocks(
    desc: Descriptor,
    p: np.ndarray,
    scale: float,
    fps: float,
    starts: np.ndarray,
    stops: np.ndarray,
    j_c: np.ndarray,
) -> dict[str, np.ndarray]:
    """Compute the ``root_motion``, ``joint_speed`` and ``order`` values of every window.

    Windows of at least ``_MIN_PREFIX_FRAMES`` frames use prefix sums over the take's per-frame
    values (:func:`_small_blocks_prefix`); shorter ones gather their frames and call the clip
    descriptor's own functions (:func:`_small_blocks_gathered`).
    """
    names = {b.name for b in desc.blocks} & set(_SMALL_SIZES)
    out = {name: np.empty((starts.shape[0], _SMALL_SIZES[name])) for name in names}
    if not names:
        return out
    take = _TakeFrames.of(p, scale, fps, j_c)
    short = (stops - starts) < _MIN_PREFIX_FRAMES
    for rows, fn in ((np.flatnonzero(short), _small_blocks_gathered),
                     (np.flatnonzero(~short), _small_blocks_prefix)):  # fmt: skip
        if rows.size:
            part = fn(names, take, starts[rows], stops[rows])
            for name in names:
                out[name][rows] = part[name]
    return out


@dataclass(frozen=True, eq=False)
class _TakeFrames:
    """Per-frame values of a take that the small blocks read (hip-line and chest axes, ...)."""

    p: np.ndarray  # (n, 15, 3) float64 joints
    scale: float
    fps: float
    axes: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # hip line, each (n,)
    chest: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # shoulder line
    body: np.ndarray  # (n, 15, 3) body-frame joints relative to the root
    j_c: np.ndarray  # (n, 45) GPD J_c

    @classmethod
    def of(cls, p: np.ndarray, scale: float, fps: float, j_c: np.ndarray) -> _TakeFrames:
        axes = _body_axes(p)
        return cls(
            p, scale, fps, axes, _body_axes(p, _SHOULDERS_FIRST), _body_coordinates(p, axes), j_c
        )


def _small_blocks_gathered(
    names: set[str], take: _TakeFrames, starts: np.ndarray, stops: np.ndarray
) -> dict[str, np.ndarray]:
    """Compute the small blocks of each window from its gathered frames (the clip functions)."""
    out = {name: np.empty((starts.shape[0], _SMALL_SIZES[name])) for name in names}
    lengths = stops - starts
    for w in np.unique(lengths).tolist():
        rows_all = np.flatnonzero(lengths == w)
        cuts = pyramid_edges(w)
        for at in range(0, rows_all.shape[0], _WINDOW_BATCH):
            rows = rows_all[at : at + _WINDOW_BATCH]
            idx = starts[rows, None] + np.arange(w)  # (batch, w) frames
            if "root_motion" in names:
                out["root_motion"][rows] = _root_motion(
                    take.p[idx], take.scale, take.fps, _gather(take.axes, idx),
                    _gather(take.chest, idx),
                )  # fmt: skip
            if "joint_speed" in names:
                out["joint_speed"][rows] = _joint_speed_of_body(
                    take.body[idx], take.scale, take.fps
                )
            if "order" in names:
                jc = take.j_c[idx]  # (batch, w, 45)
                seg = np.stack([jc[:, a:b].mean(axis=1) for a, b in cuts], axis=1)
                out["order"][rows] = (seg - jc.mean(axis=1)[:, None, :]).reshape(len(rows), -1)
    return out


def _gather(
    axes: tuple[np.ndarray, ...], idx: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    ax, az, fx, fz = (a[idx] for a in axes)
    return ax, az, fx, fz


class _Prefix:
    """Prefix sums of per-frame values and their squares, about the take's mean, extended precision.

    ``np.longdouble`` (80-bit on x86-64) keeps the round-off of a difference of two prefix sums
    about ``1e-19 * n_frames`` of the take's spread, far below the window's own values.
    """

    def __init__(self, x: np.ndarray, dtype: type[np.floating] = np.longdouble) -> None:
        x = np.asarray(x, dtype=np.float64).reshape(x.shape[0], -1)
        self.centre = x.mean(axis=0)
        d = (x - self.centre).astype(dtype)
        zero = np.zeros((1, x.shape[1]), dtype=dtype)
        self.s1 = np.concatenate([zero, np.cumsum(d, axis=0)])
        self.s2 = np.concatenate([zero, np.cumsum(d * d, axis=0)])

    def window(
        self, a: np.ndarray, b: np.ndarray, first: np.ndarray, last: np.ndarray, w: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean and population variance over ``[a, b)`` with frames ``a`` and ``b - 1`` replaced.

        ``first``, ``last`` (n_windows, k) are the window's own values at its first and last
        frames (its one-sided differences); the frames between are the take's.
        """
        c = self.centre
        f = (first - c).astype(np.longdouble)
        g = (last - c).astype(np.longdouble)
        t1 = self.s1[b - 1] - self.s1[a + 1] + f + g
        t2 = self.s2[b - 1] - self.s2[a + 1] + f * f + g * g
        wl = w.astype(np.longdouble)[:, None]
        m = t1 / wl
        var = np.maximum(t2 / wl - m * m, 0.0)
        return (c + m).astype(np.float64), var.astype(np.float64)

    def plain(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and population variance over ``[a, b)`` of the take's own values."""
        t1 = self.s1[b] - self.s1[a]
        t2 = self.s2[b] - self.s2[a]
        wl = (b - a).astype(self.s1.dtype)[:, None]
        m = t1 / wl
        var = np.maximum(t2 / wl - m * m, 0.0)
        return (self.centre + m).astype(np.float64), var.astype(np.float64)

    def mean(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Mean over ``[a, b)`` of the take's own values."""
        m = (self.s1[b] - self.s1[a]) / (b - a).astype(self.s1.dtype)[:, None]
        return (self.centre + m).astype(np.float64)


def _range_max(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``max(x[a:b])`` for every window, from a sparse table (exact)."""
    table = [x]
    longest = int((b - a).max())
    while 2 ** len(table) <= longest:
        prev, half = table[-1], 2 ** (len(table) - 1)
        table.append(np.maximum(prev[:-half], prev[half:]))
    level = np.floor(np.log2(b - a)).astype(np.intp)
    out = np.empty(a.shape[0])
    for k in np.unique(level).tolist():
        sel = level == k
        out[sel] = np.maximum(table[k][a[sel]], table[k][b[sel] - 2**k])
    return out


def _small_blocks_prefix(
    names: set[str], take: _TakeFrames, a: np.ndarray, b: np.ndarray
) -> dict[str, np.ndarray]:
    """Compute the small blocks of windows of >= ``_MIN_PREFIX_FRAMES`` frames, O(1) per window.

    Every mean and spread is a prefix-sum difference over the take's per-frame values (central
    differences, as the window's own ``np.gradient`` gives them between its second and its
    second-to-last frame), with the window's own one-sided differences put in at its edges: the
    result is the window's own value to round-off.
    """
    out: dict[str, np.ndarray] = {}
    w = b - a
    fps, scale = take.fps, take.scale
    if "root_motion" in names:
        out["root_motion"] = _root_motion_prefix(take, a, b)
    if "joint_speed" in names:
        k = fps / scale
        body = take.body
        vel = np.gradient(body, axis=0) * k  # (n, 15, 3), central inside the take
        speed = np.linalg.norm(vel, axis=-1)  # (n, 15)
        acc = np.linalg.norm(np.gradient(vel, axis=0) * fps, axis=-1)
        v_first = (body[a + 1] - body[a]) * k  # the window's own one-sided differences
        v_last = (body[b - 1] - body[b - 2]) * k
        s_mean, s_var = _Prefix(speed).window(
            a, b, np.linalg.norm(v_first, axis=-1), np.linalg.norm(v_last, axis=-1), w
        )
        # Acceleration: the take's inside [a + 2, b - 2), the window's own at its two first and
        # two last frames (where its one-sided edge velocity enters).
        acc_p = _Prefix(acc)
        edges = (
            np.linalg.norm(vel[a + 1] - v_first, axis=-1) * fps
            + np.linalg.norm((vel[a + 2] - v_first) / 2, axis=-1) * fps
            + np.linalg.norm((v_last - vel[b - 3]) / 2, axis=-1) * fps
            + np.linalg.norm(v_last - vel[b - 2], axis=-1) * fps
        )
        inner = acc_p.s1[b - 2] - acc_p.s1[a + 2]  # about the centre
        acc_mean = (
            (inner + (edges - 4 * acc_p.centre).astype(np.longdouble))
            / w.astype(np.longdouble)[:, None]
        ).astype(np.float64) + acc_p.centre
        out["joint_speed"] = np.concatenate([s_mean, np.sqrt(s_var), acc_mean], axis=1)
    if "order" in names:
        # Means only (no spread): float64 sums about the take's mean lose ~1e-16 * n_frames of
        # the coordinates' spread, far below a window's segment means.
        jc = _Prefix(take.j_c, np.float64)
        mean = jc.mean(a, b)
        parts = []
        for lo_frac, hi_frac in _PYRAMID_FRACTIONS:
            lo, hi = _pyramid_cut(w, lo_frac), _pyramid_cut(w, hi_frac)
            parts.append(jc.mean(a + lo, a + np.maximum(hi, lo + 1)) - mean)
        out["order"] = np.stack(parts, axis=1).reshape(a.shape[0], -1)
    return out


# Each pyramid segment as (level count, index): its cuts are pyramid_edges' for any length.
_PYRAMID_FRACTIONS = tuple(
    ((count, i), (count, i + 1)) for count in PYRAMID_LEVELS for i in range(count)
)


def _pyramid_cut(w: np.ndarray, frac: tuple[int, int]) -> np.ndarray:
    """:func:`pyramid_edges`' cut ``index / count`` of windows of ``w`` frames (w >= count)."""
    count, index = frac
    return np.floor(w * (index / count) + 0.5).astype(np.int64)


def _root_motion_prefix(take: _TakeFrames, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``root_motion`` of every window from prefix sums (see :func:`_small_blocks_prefix`)."""
    p, fps, scale = take.p, take.fps, take.scale
    k = fps / scale
    w = (b - a).astype(np.float64)
    ax, az, fx, fz = take.axes
    cax, caz, cfx, cfz = take.chest
    root = p[:, _ROOT_JOINT]
    yaw = np.unwrap(np.arctan2(az, ax))

    def series(v: np.ndarray, yaw_rate: np.ndarray, t: np.ndarray | slice) -> np.ndarray:
        forward = v[:, 0] * fx[t] + v[:, 2] * fz[t]
        lateral = v[:, 0] * ax[t] + v[:, 2] * az[t]
        return np.stack(
            [
                forward,
                lateral,
                v[:, 1],
                yaw_rate,
                np.hypot(forward, lateral),
                np.abs(yaw_rate),
                v[:, 0] * cfx[t] + v[:, 2] * cfz[t],
                v[:, 0] * cax[t] + v[:, 2] * caz[t],
            ],
            axis=1,
        )  # (frames, 8): forward, lateral, vertical, yaw rate, speed, |yaw rate|, chest f / l

    take_series = series(np.gradient(root, axis=0) * k, np.gradient(yaw) * fps, slice(None))
    first = series((root[a + 1] - root[a]) * k, (yaw[a + 1] - yaw[a]) * fps, a)
    last = series((root[b - 1] - root[b - 2]) * k, (yaw[b - 1] - yaw[b - 2]) * fps, b - 1)
    mean, var = _Prefix(take_series).window(a, b, first, last, b - a)
    std = np.sqrt(var)
    feet = np.minimum(p[:, _LANK_JOINT, 1], p[:, _RANK_JOINT, 1])
    height = (root[:, 1] - feet) / scale
    h_mean, h_var = _Prefix(height[:, None]).plain(a, b)
    h_range = _range_max(height, a, b) + _range_max(-height, a, b)
    duration = w / fps
    d = root[b - 1] - root[a]
    net_forward = (d[:, 0] * fx[a] + d[:, 2] * fz[a]) / scale / duration
    net_lateral = (d[:, 0] * ax[a] + d[:, 2] * az[a]) / scale / duration
    cos_t, sin_t = _faded_direction(mean[:, 6], mean[:, 7])
    path = mean[:, 4] * w / fps
    turn = yaw[b - 1] - yaw[a]
    return np.stack(
        [
            mean[:, 0],
            mean[:, 1],
            mean[:, 2],
            mean[:, 3],
            h_mean[:, 0],
            std[:, 0],
            std[:, 1],
            std[:, 2],
            std[:, 3],
            np.sqrt(h_var[:, 0]),
            net_forward,
            net_lateral,
            turn / duration,
            mean[:, 4],
            mean[:, 5],
            h_range,
            cos_t,
            sin_t,
            turn / np.maximum(path, _MIN_PATH),
        ],
        axis=1,
    )


#: The ``max_ratio`` of :func:`scale_mask` a search uses by default (docs/RESULTS.md): with
#: :data:`SCALES_S` a query meets the one or two scales within 1.25x of its duration.
DEFAULT_MATCH = 1.25


def scale_mask(scale_s: np.ndarray, query_s: float, max_ratio: float = DEFAULT_MATCH) -> np.ndarray:
    """Which windows have a scale close to a query's duration.

    A query clip of ``query_s`` seconds is best matched by windows about as long: a window much
    shorter covers a part of the motion, a longer one adds what comes before and after.

    Parameters
    ----------
    scale_s : ndarray of shape (n_windows,)
        Each window's scale (:attr:`Windows.scale_s`).
    query_s : float
        The query's duration in seconds, ``> 0``.
    max_ratio : float, default DEFAULT_MATCH
        Keep windows whose scale is within this factor of ``query_s`` either way (``>= 1``).
        When none is, the windows of the scale nearest to ``query_s`` (in ratio) are kept.

    Returns
    -------
    ndarray of shape (n_windows,)
        bool mask, never all False for a non-empty ``scale_s``.

    Examples
    --------
    >>> scale_mask(np.array([1.0, 2.0, 4.0, 8.0]), 3.0, max_ratio=1.5).tolist()
    [False, True, True, False]
    >>> scale_mask(np.array([1.0, 1.0, 2.0]), 10.0).tolist()
    [False, False, True]
    """
    if not (math.isfinite(query_s) and query_s > 0):
        raise ValueError(f"query_s={query_s!r} must be a positive number of seconds")
    if not (math.isfinite(max_ratio) and max_ratio >= 1):
        raise ValueError(f"max_ratio={max_ratio!r} must be >= 1")
    scales = np.asarray(scale_s, dtype=np.float64)
    ratio = np.abs(np.log(scales / query_s))
    mask = ratio <= math.log(max_ratio) + 1e-12
    if scales.size and not mask.any():
        mask = ratio <= ratio.min() + 1e-12
    return mask


def temporal_iou(
    a_start: ArrayLike, a_end: ArrayLike, b_start: ArrayLike, b_end: ArrayLike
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


# Hits sorted first by non_max_suppression (more when fewer than k survive).
_NMS_FIRST = 64


def _greedy(
    order: np.ndarray, clip: np.ndarray, s0: np.ndarray, s1: np.ndarray, k: int, iou: float
) -> list[int]:
    """Greedy suppression over hits already sorted best first; at most ``k`` kept."""
    kept: list[int] = []
    by_clip: dict[object, list[int]] = {}
    for i in order.tolist():
        key = clip[i].item()
        same = by_clip.get(key)
        if same and (temporal_iou(s0[i], s1[i], s0[same], s1[same]) > iou).any():
            continue
        kept.append(i)
        by_clip.setdefault(key, []).append(i)
        if len(kept) >= k:
            break
    return kept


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
    nan = np.isnan(d)
    has_nan = bool(nan.any())
    if k == 0 or (has_nan and nan.all()):
        return np.zeros(0, dtype=np.int64)
    key = np.where(nan, np.inf, d) if has_nan else d
    # Greedy NMS only ever reads the best hits in order, so sort a growing prefix of them: the
    # m best (every hit tied with the m-th included, so ties still go by index) until k are kept
    # or every hit was seen. A search over a million windows sorts a few hundred.
    m = min(n, max(_NMS_FIRST, 8 * int(k)))
    while True:
        cand = np.flatnonzero(key <= np.partition(key, m - 1)[m - 1]) if m < n else np.arange(n)
        if has_nan:
            cand = cand[~nan[cand]]
        order = cand[np.lexsort((cand, d[cand]))]
        kept = _greedy(order, clip, s0, s1, int(k), iou)
        if len(kept) >= k or m >= n:
            break
        m = min(n, 4 * m)
    return np.array(kept[:k], dtype=np.int64)
