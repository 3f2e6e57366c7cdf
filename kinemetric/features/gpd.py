"""GPD, the Geometric Pose Descriptor: 1683 values per frame on the 15 canonical joints.

The layout follows METHOD.md sec 2 exactly: 29 lines (:data:`LINES`), 10 planes (:data:`PLANES`) and
eight feature families laid out at the offsets of :data:`BLOCK_OFFSETS`:

========  ======  =====  ==========================================================================
block     offset  count  value
========  ======  =====  ==========================================================================
``J_c``        0     45  joint coordinates in the per-frame body frame (sec 2.4)
``JJ_d``      45    105  joint-joint distances, pairs ``i < j`` in lexicographic order
``JJ_o``     150    315  joint-joint unit directions in the body frame, ``(x, y, z)`` per pair
``JL_d``     465    377  joint-line distances; a line's own two joints are left out
``LL_a``     842    406  line-line angles, pairs ``l < m`` of line indices
``JP_d``    1248    120  signed joint-plane distances; a plane's own three joints are left out
``LP_a``    1368    270  angle between a line and a plane normal; lines inside the plane left out
``PP_a``    1638     45  plane-plane angles (between normals), pairs ``k < m``
========  ======  =====  ==========================================================================

Every angle is ``atan2(|u x v|, u . v)`` in radians, with the cross product formed explicitly
(never through ``arccos`` nor through ``|u|^2 |v|^2 - (u . v)^2``, which loses all digits for
nearly parallel lines). Lengths are in metres, or in units of ``length_scale_m`` when given.

Everything is computed for all frames at once from index tables built at import, with arrays laid
out component-first (``(3, n_frames, k)``) so that every cross and dot product is a handful of
contiguous element-wise operations.

Examples
--------
>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> compute_gpd(rng.normal(size=(4, 15, 3))).shape
(4, 1683)
>>> BLOCK_OFFSETS["LL_a"]
(842, 406)
"""

from __future__ import annotations

from itertools import combinations

import numpy as np

__all__ = [
    "BLOCK_OFFSETS",
    "BLOCK_ORDER",
    "LINES",
    "N_GPD_FEATURES",
    "N_JOINTS",
    "PLANES",
    "PLANE_MIN_SINE",
    "ZERO_LENGTH",
    "block_slice",
    "compute_gpd",
    "estimate_body_size",
    "feature_names",
    "lines_in_plane",
]

#: Number of canonical joints the descriptor is defined on.
N_JOINTS = 15

#: The 29 lines ``(first joint, second joint)``, direction first -> second (METHOD.md sec 2.2):
#: 14 bones, 5 end sites to the joint two steps up, and the 10 pairs of end sites.
LINES: tuple[tuple[int, int], ...] = (
    # bones
    (0, 1), (1, 2), (1, 3), (3, 4), (4, 5), (1, 6), (6, 7), (7, 8),
    (0, 9), (9, 10), (10, 11), (0, 12), (12, 13), (13, 14),
    # end site -> two up
    (0, 2), (3, 5), (6, 8), (9, 11), (12, 14),
    # end site pairs
    (2, 5), (2, 8), (2, 11), (2, 14), (5, 8), (5, 11), (5, 14), (8, 11), (8, 14), (11, 14),
)  # fmt: skip

#: The 10 planes ``(a, b, c)``; the normal is ``unit((p_b - p_a) x (p_c - p_a))`` (sec 2.3).
PLANES: tuple[tuple[int, int, int], ...] = (
    (3, 4, 5), (6, 7, 8), (9, 10, 11), (12, 13, 14),
    (1, 3, 4), (1, 6, 7), (0, 9, 10), (0, 12, 13),
    (1, 9, 12), (0, 3, 6),
)  # fmt: skip

#: Order of the eight families in the vector.
BLOCK_ORDER: tuple[str, ...] = ("J_c", "JJ_d", "JJ_o", "JL_d", "LL_a", "JP_d", "LP_a", "PP_a")

#: A plane is degenerate in a frame when ``|e1 x e2| < PLANE_MIN_SINE * |e1| |e2|``.
PLANE_MIN_SINE = 0.05

#: Vectors shorter than this (metres, or units of ``length_scale_m``) count as zero length.
ZERO_LENGTH = 1e-9

# A heading axis whose horizontal part is below this fraction of its 3-D length is unusable.
_HEADING_MIN_FRACTION = 1e-6
# Canonical joint ids used by the body frame and the body size.
_ROOT, _NECK, _HEAD, _LSHO, _RSHO = 0, 1, 2, 3, 6
_LHIP, _LKNEE, _LANK, _RHIP, _RKNEE, _RANK = 9, 10, 11, 12, 13, 14


def lines_in_plane(plane: tuple[int, int, int]) -> tuple[int, ...]:
    """Return the indices into :data:`LINES` of the lines lying in ``plane`` (both joints in it).

    Parameters
    ----------
    plane : tuple of 3 int
        Joint ids ``(a, b, c)``.

    Returns
    -------
    tuple of int
        Line indices, ascending.
    """
    members = set(plane)
    return tuple(i for i, (a, b) in enumerate(LINES) if a in members and b in members)


def _build_tables() -> dict[str, np.ndarray]:
    pairs = np.array(list(combinations(range(N_JOINTS), 2)), dtype=np.intp)  # (105, 2)
    lines = np.array(LINES, dtype=np.intp)
    planes = np.array(PLANES, dtype=np.intp)
    jl = [(li, j) for li, (a, b) in enumerate(LINES) for j in range(N_JOINTS) if j not in (a, b)]
    ll = list(combinations(range(len(LINES)), 2))
    jp = [(k, j) for k, pl in enumerate(PLANES) for j in range(N_JOINTS) if j not in pl]
    lp = [
        (k, li)
        for k, pl in enumerate(PLANES)
        for li in range(len(LINES))
        if li not in lines_in_plane(pl)
    ]
    pp = list(combinations(range(len(PLANES)), 2))
    as_idx = lambda rows: np.array(rows, dtype=np.intp).reshape(-1, 2)  # noqa: E731
    jl_a, ll_a, jp_a, lp_a, pp_a = map(as_idx, (jl, ll, jp, lp, pp))
    return {
        "pair_i": pairs[:, 0],
        "pair_j": pairs[:, 1],
        "line_a": lines[:, 0],
        "line_b": lines[:, 1],
        "plane_a": planes[:, 0],
        "plane_b": planes[:, 1],
        "plane_c": planes[:, 2],
        "jl_line": jl_a[:, 0],
        "jl_joint": jl_a[:, 1],
        "jl_flat": jl_a[:, 0] * N_JOINTS + jl_a[:, 1],  # row in the (29 x 15) broadcast
        "ll_l": ll_a[:, 0],
        "ll_m": ll_a[:, 1],
        "jp_plane": jp_a[:, 0],
        "jp_joint": jp_a[:, 1],
        "jp_flat": jp_a[:, 0] * N_JOINTS + jp_a[:, 1],  # row in the (10 x 15) broadcast
        "lp_plane": lp_a[:, 0],
        "lp_line": lp_a[:, 1],
        "lp_flat": lp_a[:, 1] * len(PLANES) + lp_a[:, 0],  # row in the (29 x 10) broadcast
        "pp_k": pp_a[:, 0],
        "pp_m": pp_a[:, 1],
    }


_T = _build_tables()

_COUNTS = {
    "J_c": 3 * N_JOINTS,
    "JJ_d": len(_T["pair_i"]),
    "JJ_o": 3 * len(_T["pair_i"]),
    "JL_d": len(_T["jl_line"]),
    "LL_a": len(_T["ll_l"]),
    "JP_d": len(_T["jp_plane"]),
    "LP_a": len(_T["lp_plane"]),
    "PP_a": len(_T["pp_k"]),
}


def _offsets() -> dict[str, tuple[int, int]]:
    out, offset = {}, 0
    for name in BLOCK_ORDER:
        out[name] = (offset, _COUNTS[name])
        offset += _COUNTS[name]
    return out


#: ``name -> (offset, count)`` of each family, in :data:`BLOCK_ORDER`.
BLOCK_OFFSETS: dict[str, tuple[int, int]] = _offsets()

#: Length of the descriptor.
N_GPD_FEATURES = sum(count for _, count in BLOCK_OFFSETS.values())

if N_GPD_FEATURES != 1683:  # pragma: no cover - a wrong edit of LINES or PLANES
    raise ImportError(f"GPD layout gives {N_GPD_FEATURES} features, METHOD.md sec 2 requires 1683")

_SL = {name: slice(off, off + count) for name, (off, count) in BLOCK_OFFSETS.items()}


def block_slice(name: str) -> slice:
    """Return the slice of one family in the 1683-vector.

    Parameters
    ----------
    name : str
        One of :data:`BLOCK_ORDER`.

    Returns
    -------
    slice
        ``slice(offset, offset + count)``.
    """
    try:
        return _SL[name]
    except KeyError:
        raise ValueError(f"block={name!r} is not one of {', '.join(BLOCK_ORDER)}") from None


def feature_names() -> tuple[str, ...]:
    """Readable names of the 1683 features, e.g. ``"JL_d[l=(0,1),j=2]"``.

    Returns
    -------
    tuple of str
        One name per feature, in vector order.
    """
    t = _T
    names = [f"J_c[j={j},{ax}]" for j in range(N_JOINTS) for ax in "xyz"]
    pairs = list(zip(t["pair_i"].tolist(), t["pair_j"].tolist(), strict=True))
    names += [f"JJ_d[{i},{j}]" for i, j in pairs]
    names += [f"JJ_o[{i},{j},{ax}]" for i, j in pairs for ax in "xyz"]
    names += [
        f"JL_d[l={LINES[li]},j={j}]".replace(" ", "")
        for li, j in zip(t["jl_line"].tolist(), t["jl_joint"].tolist(), strict=True)
    ]
    names += [
        f"LL_a[{LINES[a]},{LINES[b]}]".replace(" ", "")
        for a, b in zip(t["ll_l"].tolist(), t["ll_m"].tolist(), strict=True)
    ]
    names += [
        f"JP_d[p={PLANES[k]},j={j}]".replace(" ", "")
        for k, j in zip(t["jp_plane"].tolist(), t["jp_joint"].tolist(), strict=True)
    ]
    names += [
        f"LP_a[p={PLANES[k]},l={LINES[li]}]".replace(" ", "")
        for k, li in zip(t["lp_plane"].tolist(), t["lp_line"].tolist(), strict=True)
    ]
    names += [
        f"PP_a[{PLANES[a]},{PLANES[b]}]".replace(" ", "")
        for a, b in zip(t["pp_k"].tolist(), t["pp_m"].tolist(), strict=True)
    ]
    return tuple(names)


def _check_positions(positions: np.ndarray) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (N_JOINTS, 3):
        raise ValueError(
            f"positions has shape {p.shape}, expected (n_frames, {N_JOINTS}, 3) canonical joints"
        )
    if not np.isfinite(p).all():
        bad = int(np.flatnonzero(~np.isfinite(p).all(axis=(1, 2)))[0])
        raise ValueError(f"positions are not finite (first bad frame {bad})")
    return p


def estimate_body_size(positions: np.ndarray) -> float:
    """Body size H of a clip (METHOD.md sec 3, body-size scaling).

    ``H`` is the median over frames of ``|root - neck| + |neck - head|`` plus the mean of the two
    leg chain lengths ``|hip - knee| + |knee - ankle|``.

    Parameters
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        Canonical joint positions in metres, Y-up; ``n_frames >= 1``.

    Returns
    -------
    float
        H in metres.

    Examples
    --------
    >>> import numpy as np
    >>> p = np.zeros((1, 15, 3))
    >>> p[0, 1, 1], p[0, 2, 1] = 0.5, 0.7          # neck, head above the root
    >>> p[0, [10, 13], 1], p[0, [11, 14], 1] = -0.4, -0.8
    >>> round(estimate_body_size(p), 6)             # 0.5 + 0.2 + 0.8
    1.5
    """
    p = _check_positions(positions)
    if p.shape[0] == 0:
        raise ValueError("positions has no frames; the body size needs at least one")

    def seg(a: int, b: int) -> np.ndarray:
        return np.linalg.norm(p[:, b] - p[:, a], axis=-1)  # (n_frames,)

    legs = seg(_LHIP, _LKNEE) + seg(_LKNEE, _LANK) + seg(_RHIP, _RKNEE) + seg(_RKNEE, _RANK)
    size = seg(_ROOT, _NECK) + seg(_NECK, _HEAD) + 0.5 * legs
    return float(np.median(size))


def _fill_index(valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per column, the index of the last valid frame at or before each frame.

    Leading invalid frames take the first valid one. Returns the index array (same shape as
    ``valid``) and a per-column flag telling whether any frame is valid.
    """
    n = valid.shape[0]
    frames = np.arange(n).reshape((n,) + (1,) * (valid.ndim - 1))
    idx = np.where(valid, frames, -1)
    np.maximum.accumulate(idx, axis=0, out=idx)
    first = np.argmax(valid, axis=0)  # first valid frame (0 when none)
    idx = np.where(idx < 0, first, idx)
    return idx, np.asarray(valid.any(axis=0))


#: Joint pairs (left, right) whose line gives the heading, in order of preference: the hips, then
#: the shoulders (METHOD.md sec 2.4).
_HIPS_FIRST = ((_LHIP, _RHIP), (_LSHO, _RSHO))
#: The chest's facing: the shoulders, then the hips.
_SHOULDERS_FIRST = ((_LSHO, _RSHO), (_LHIP, _RHIP))


def _heading(
    p: np.ndarray, pairs: tuple[tuple[int, int], ...] = _HIPS_FIRST
) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal body x axis per frame (METHOD.md sec 2.4).

    ``pairs`` gives the joint lines tried in order; a frame where none is usable takes the
    previous (else the next) usable frame's axis. Returns ``(ax, az)``, each of shape (n_frames,):
    the x and z components of the unit ``e_x``.
    """
    result: np.ndarray | None = None
    have: np.ndarray | None = None
    for left, right in pairs:
        d = p[:, left] - p[:, right]  # (n_frames, 3)
        horiz = np.hypot(d[:, 0], d[:, 2])
        width = np.linalg.norm(d, axis=-1)
        ok = (horiz >= _HEADING_MIN_FRACTION * width) & (horiz >= ZERO_LENGTH)
        safe = np.where(ok, horiz, 1.0)
        cand = np.stack([d[:, 0] / safe, d[:, 2] / safe], axis=-1)  # (n_frames, 2)
        if result is None or have is None:
            result, have = cand, ok
        else:
            result = np.where((~have & ok)[:, None], cand, result)
            have = have | ok
    assert result is not None and have is not None  # the loop ran at least once
    idx, any_valid = _fill_index(have)
    if not any_valid:  # no usable heading anywhere in the clip: keep the world x axis
        return np.ones(p.shape[0]), np.zeros(p.shape[0])
    result = result[idx]
    return result[:, 0], result[:, 1]


def _norm(v: np.ndarray) -> np.ndarray:
    """Euclidean norm over the leading component axis of a ``(3, ...)`` array."""
    return np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


def _unit(v: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``v / n`` with 0 where ``n < ZERO_LENGTH``; ``v`` is ``(3, ...)``, ``n`` its norm."""
    ok = n >= ZERO_LENGTH
    return v * np.where(ok, 1.0 / np.where(ok, n, 1.0), 0.0)[None]


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = u[0] * v[0]
    out += u[1] * v[1]
    out += u[2] * v[2]
    return out


def _cross_norm(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``|u x v|`` from the explicit cross product of ``(3, ...)`` arrays."""
    c = u[1] * v[2]
    c -= u[2] * v[1]
    acc = c * c
    np.multiply(u[2], v[0], out=c)
    c -= u[0] * v[2]
    acc += c * c
    np.multiply(u[0], v[1], out=c)
    c -= u[1] * v[0]
    acc += c * c
    return np.sqrt(acc, out=acc)


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.stack(
        [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
    )


def _angle(u: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    """``atan2(|u x v|, u . v)`` into ``out``; 0 when either vector is zero.

    Evaluated as ``atan(|u x v| / (u . v))``, plus pi where the dot product is negative: the
    cross norm is never negative, so this is atan2's own quadrant rule, and the quotient's rounding
    moves the angle by at most one ulp (``test_gpd.py`` pins it to ``np.arctan2``). Both are
    scalar libm loops here (no SIMD); for 26k angles ``np.arctan2`` took 1.20 ms against 0.44 ms
    for ``np.arctan`` on random directions, and 1.26 against 0.86 ms on a walk's line pairs (larger
    tangents), plus about 0.08 ms for the division and the fix-ups; ``np.arctan2`` was about a
    third of GPD's time. The fix-ups are plain arithmetic: a masked ``np.add(..., where=)`` took
    0.33 ms, as much as the arctangent saves.
    """
    dot = _dot(u, v)
    dot += 0.0  # -0.0 (a zero vector against negative components) would give -inf below
    tangent = _cross_norm(u, v)
    with np.errstate(divide="ignore", invalid="ignore"):  # u . v = 0: +inf, or nan for 0 / 0
        np.divide(tangent, dot, out=tangent)
    np.arctan(tangent, out=out)  # in (-pi/2, pi/2], nan where a vector is zero
    np.multiply(np.less(dot, 0.0), np.pi, out=dot)
    out += dot  # the obtuse angles: atan of a negative tangent, plus pi
    np.fmax(out, 0.0, out=out)  # nan (a zero vector) -> 0; every other angle is >= 0 already


def _plane_normals(P: np.ndarray) -> np.ndarray:
    """Compute unit plane normals with the degenerate-plane guard, shape (3, 10, n_frames)."""
    t = _T
    e1 = P[:, t["plane_b"]] - P[:, t["plane_a"]]  # (3, 10, n_frames)
    e2 = P[:, t["plane_c"]] - P[:, t["plane_a"]]
    c = _cross(e1, e2)
    cn, n1, n2 = _norm(c), _norm(e1), _norm(e2)
    valid = (cn >= PLANE_MIN_SINE * n1 * n2) & (n1 >= ZERO_LENGTH) & (n2 >= ZERO_LENGTH)
    normals = _unit(c, cn)
    if valid.all():
        return normals
    idx, any_valid = _fill_index(valid.T)  # (n_frames, 10), (10,)
    filled = normals[:, np.arange(len(PLANES))[:, None], idx.T]  # (3, 10, n_frames)
    filled *= any_valid[None, :, None]  # a plane never valid has normal 0
    return filled


# Frames per block of work: keeps the temporaries of a block in cache. Measured on the first host
# (Intel Xeon): 64 frames about 1.7x faster than one 600-frame block, blocks of 16 pay Python
# overhead. On today's (AMD EPYC, 512 KB L2 per core, 32 MB L3 shared), interleaved over 40
# rounds of a 600-frame GPD: 64 -> 27.0 ms, 96 -> 26.7, 128 -> 25.6, 160 -> 26.6, and 200 or more
# 35-50 ms (the block no longer fits); 128 is the best here and well short of that cliff.
_CHUNK = 128


def _fill_chunk(out: np.ndarray, P: np.ndarray, Q: np.ndarray, N: np.ndarray, inv: float) -> None:
    """Write the feature rows of one block of frames (all arrays are frames-last)."""
    t = _T
    # Joint pairs, in the body frame (distances are the same in any rigid frame).
    dq = Q[:, t["pair_j"]] - Q[:, t["pair_i"]]  # (3, 105, chunk)
    dist = _norm(dq)
    np.multiply(dist, inv, out=out[_SL["JJ_d"]])
    jj_o = out[_SL["JJ_o"]].reshape(-1, 3, dq.shape[-1], copy=False)  # (105, 3, chunk) view
    jj_o[:] = _unit(dq, dist).transpose(1, 0, 2)

    # Lines.
    d_line = P[:, t["line_b"]] - P[:, t["line_a"]]  # (3, 29, chunk)
    U = _unit(d_line, _norm(d_line))
    # Every joint against every line by broadcasting (29 x 15 = 435 pairs, no gathers), then the
    # 377 pairs without the line's own joints are picked from the distances. The distance is
    # |w x u| for the unit direction u, 18 element-wise passes where the orthogonal part
    # w - (w . u) u took 22 (measured 1.3 ms of 28 for a 600-frame GPD; the two agree to a few
    # 1e-16 m, the rounding of either, and |w|^2 - (w . u)^2 would lose digits near the line).
    w = P[:, None, :, :] - P[:, t["line_a"], None, :]  # (3, 29, 15, chunk)
    dist_jl = _cross_norm(w, U[:, :, None, :]).reshape(-1, w.shape[-1])  # (435, chunk)
    np.take(dist_jl, t["jl_flat"], axis=0, out=out[_SL["JL_d"]])
    if inv != 1.0:
        out[_SL["JL_d"]] *= inv
    _angle(U[:, t["ll_l"]], U[:, t["ll_m"]], out[_SL["LL_a"]])

    _fill_planes(out, P, U, N, inv)


def _fill_planes(out: np.ndarray, P: np.ndarray, U: np.ndarray, N: np.ndarray, inv: float) -> None:
    """Write the plane families (``JP_d``, ``LP_a``, ``PP_a``) of a block of frames.

    ``out`` is ``(1683, chunk)`` (only the plane rows are written), ``P`` the joints
    ``(3, 15, chunk)``, ``U`` the unit line directions ``(3, 29, chunk)``, ``N`` the plane normals
    ``(3, 10, chunk)`` (after the degenerate-plane guard), all frames-last.
    """
    t = _T
    rel = P[:, None, :, :] - P[:, t["plane_a"], None, :]  # (3, 10, 15, chunk), all pairs
    jp = _dot(rel, N[:, :, None, :]).reshape(-1, rel.shape[-1])  # (150, chunk)
    np.take(jp, t["jp_flat"], axis=0, out=out[_SL["JP_d"]])
    if inv != 1.0:
        out[_SL["JP_d"]] *= inv
    lp = np.empty((len(LINES), len(PLANES), U.shape[-1]))  # (29, 10, chunk), all pairs
    _angle(U[:, :, None, :], N[:, None, :, :], lp)
    np.take(lp.reshape(-1, U.shape[-1]), t["lp_flat"], axis=0, out=out[_SL["LP_a"]])
    _angle(N[:, t["pp_k"]], N[:, t["pp_m"]], out[_SL["PP_a"]])


def _plane_validity(P: np.ndarray) -> np.ndarray:
    """Whether each plane's normal passes the guard in each frame, ``(10, n_frames)`` bool."""
    t = _T
    e1 = P[:, t["plane_b"]] - P[:, t["plane_a"]]  # (3, 10, n_frames)
    e2 = P[:, t["plane_c"]] - P[:, t["plane_a"]]
    cn, n1, n2 = _norm(_cross(e1, e2)), _norm(e1), _norm(e2)
    return np.asarray((cn >= PLANE_MIN_SINE * n1 * n2) & (n1 >= ZERO_LENGTH) & (n2 >= ZERO_LENGTH))


def _line_units(P: np.ndarray) -> np.ndarray:
    """Compute the unit directions of the 29 lines, ``(3, 29, n_frames)`` (0 if zero-length)."""
    d_line = P[:, _T["line_b"]] - P[:, _T["line_a"]]
    return _unit(d_line, _norm(d_line))


def compute_gpd(positions: np.ndarray, *, length_scale_m: float = 1.0) -> np.ndarray:
    """Per-frame GPD of canonical joint positions (METHOD.md sec 2).

    Parameters
    ----------
    positions : ndarray of shape (n_frames, 15, 3)
        Canonical joint positions (``CANONICAL_JOINTS`` order) in metres, Y-up, right-handed.
    length_scale_m : float, default 1.0
        Every length value (``J_c``, ``JJ_d``, ``JL_d``, ``JP_d``) is divided by this; pass the
        body size H (:func:`estimate_body_size`) for body-size scaling. Guards and thresholds
        act on the unscaled lengths.

    Returns
    -------
    ndarray of shape (n_frames, n_features)
        float64, ``n_features = 1683``, laid out as :data:`BLOCK_OFFSETS`; always finite. The
        array is Fortran-ordered (each feature's time series is contiguous), which is the fast
        order for the temporal variance and the per-feature quantiles that follow.

    Raises
    ------
    ValueError
        If ``positions`` has the wrong shape or non-finite values, or ``length_scale_m`` is not a
        positive finite number.

    Notes
    -----
    Guards (METHOD.md sec 2.5): a plane whose joints are nearly collinear in a frame
    (``|e1 x e2| < 0.05 |e1| |e2|``) takes the last valid normal of that plane in the clip, leading
    invalid frames the first valid one, and a plane never valid has normal 0, so its ``JP_d``,
    ``LP_a`` and ``PP_a`` values are 0. A vector shorter than :data:`ZERO_LENGTH` has unit vector 0,
    and every angle with a zero vector is 0. The body frame's heading falls back from the hips to
    the shoulders, then to the previous frame's heading (leading frames: the first usable one;
    none in the clip: the world x axis).
    """
    p = _check_positions(positions)
    scale = float(length_scale_m)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"length_scale_m={length_scale_m!r} must be a positive finite number")
    n_frames = p.shape[0]
    out = np.empty((N_GPD_FEATURES, n_frames))  # feature-major; returned transposed
    if n_frames == 0:
        return out.T
    inv = 1.0 / scale
    P = np.ascontiguousarray(p.transpose(2, 1, 0))  # (3, 15, n_frames)

    # Body frame: q = R (p - o), rows of R = e_x, e_y, e_z with e_z = e_x x e_y = (-az, 0, ax).
    ax, az = _heading(p)
    dx = P[0] - P[0, :1]
    dz = P[2] - P[2, :1]
    Q = np.empty_like(P)  # (3, 15, n_frames)
    np.multiply(ax, dx, out=Q[0])
    Q[0] += az * dz
    Q[1] = P[1]
    np.multiply(ax, dz, out=Q[2])
    Q[2] -= az * dx
    np.multiply(
        Q.transpose(1, 0, 2), inv, out=out[_SL["J_c"]].reshape(N_JOINTS, 3, n_frames, copy=False)
    )

    N = _plane_normals(P)  # (3, 10, n_frames)
    for start in range(0, n_frames, _CHUNK):
        sl = slice(start, min(start + _CHUNK, n_frames))
        _fill_chunk(out[:, sl], P[:, :, sl], Q[:, :, sl], N[:, :, sl], inv)

    # Cannot happen for finite input; kept as the spec's last guard. A finite sum proves every
    # value finite in one pass (a nan or inf would carry into it); only an overflowing sum or a
    # bad value pays for the element-wise test and its 1 MB mask (0.39 against 0.51 ms for 600
    # frames, interleaved over 40 rounds).
    if not np.isfinite(out.sum()):
        out[~np.isfinite(out)] = 0.0
    return out.T
