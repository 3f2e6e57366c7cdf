"""In-memory exact k-NN over the embedded time windows of the indexed clips (segment search).

A :class:`WindowIndex` belongs to one :class:`~service.core.index.IndexSnapshot` and one metric:
it holds every stored window of the snapshot's clips, embedded exactly as the clips are (the
model's ``feature_scale`` and ``W`` for ``learned``, the scale alone for ``euclidean``), so a
query clip's embedding and a window's are comparable. Each row knows its clip and its time range;
:meth:`WindowIndex.search` ranks the windows exactly and applies the library's greedy
non-maximum suppression (:func:`kinemetric.features.windows.non_max_suppression`) so that one
take does not fill the answer with overlapping windows of one moment.

The index is built lazily, on the first segment search of a snapshot and metric, from the
clips' window blobs; a snapshot that follows one with the same model (or, without a model, the
same scale) reuses the embedded windows of every clip whose blob did not change.

**Memory.** An index holds ``4 * dim + ROW_OVERHEAD_BYTES`` bytes per window
(:func:`window_index_bytes`): about 0.3 kB under a 64-component model, but 14.7 kB under the
Euclidean metric, which keeps the descriptor's raw width (3,655 values of ``motion@1``: 684 MB per
indexed hour of takes). :func:`build_window_index` refuses, before reading any blob, to build an
index over ``max_bytes`` (:class:`WindowIndexTooLarge`); the search index gives the Euclidean one
the bound ``KINEMETRIC_MAX_EUCLIDEAN_WINDOW_BYTES``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "ROW_OVERHEAD_BYTES",
    "RawWindows",
    "WindowHits",
    "WindowIndex",
    "WindowIndexTooLarge",
    "WindowLoader",
    "build_window_index",
    "window_index_bytes",
]

log = logging.getLogger(__name__)

_EMBED_ROWS = 1024  # windows embedded at a time: the float64 temporaries stay small
_FIRST_CANDIDATES = 64  # windows ranked exactly before the suppression, at least

#: Bytes of a window index per window besides its ``dim`` float32 values: the squared norm
#: (float32), start, end and scale (float64), clip row (int32) and scale index (int64).
ROW_OVERHEAD_BYTES = 4 + 3 * 8 + 4 + 8


def window_index_bytes(n_windows: int, dim: int) -> int:
    """Return the bytes a :class:`WindowIndex` of ``n_windows`` windows of ``dim`` values holds.

    Parameters
    ----------
    n_windows : int
        Windows indexed.
    dim : int
        Dimension of each embedded window.

    Returns
    -------
    int
        ``n_windows * (4 * dim + ROW_OVERHEAD_BYTES)``, what :attr:`WindowIndex.nbytes` reports
        (less the per-clip offsets).
    """
    return int(n_windows) * (4 * int(dim) + ROW_OVERHEAD_BYTES)


class WindowIndexTooLarge(Exception):
    """A window index would hold more bytes than its bound allows.

    Attributes
    ----------
    n_windows, dim : int
        The windows it would index and their dimension.
    nbytes, limit : int
        The bytes it would hold and the bound.
    setting : str
        The setting of the bound, for the message.
    """

    def __init__(self, *, n_windows: int, dim: int, nbytes: int, limit: int, setting: str) -> None:
        self.n_windows, self.dim, self.nbytes, self.limit = n_windows, dim, nbytes, limit
        self.setting = setting
        super().__init__(
            f"a window index of {n_windows:,} windows of {dim:,} values would hold "
            f"{nbytes / 1e6:,.0f} MB, over the limit of {limit / 1e6:,.0f} MB ({setting})"
        )

    def again(self) -> WindowIndexTooLarge:
        """Return a fresh copy to raise (raising one instance again grows its traceback)."""
        return WindowIndexTooLarge(
            n_windows=self.n_windows, dim=self.dim, nbytes=self.nbytes, limit=self.limit,
            setting=self.setting,
        )  # fmt: skip


@dataclass(frozen=True, eq=False)
class RawWindows:
    """One clip's stored windows of the snapshot's descriptor, as recorded in the database.

    Attributes
    ----------
    sha256 : str
        The blob of the vectors (a later snapshot reuses an embedding while it is unchanged).
    start_s, end_s, scale_s : ndarray of shape (n_windows,)
        float64 seconds: each window's range and the nominal length of its scale.
    read : callable
        ``read() -> ndarray (n_windows, n_features)``, the float32 raw vectors from the blob
        store; raises ``OSError`` or ``ValueError`` for a missing or damaged blob.
    """

    sha256: str
    start_s: np.ndarray
    end_s: np.ndarray
    scale_s: np.ndarray
    read: Callable[[], np.ndarray]


WindowLoader = Callable[[Sequence[str]], Mapping[str, RawWindows]]
"""``load(public_ids) -> {public_id: RawWindows}``; a clip without windows is absent."""


@dataclass(frozen=True, eq=False)
class WindowHits:
    """The answer of :meth:`WindowIndex.search`, nearest first.

    Attributes
    ----------
    clip_ids : list of str
        Public id of each hit's clip.
    start_s, end_s : ndarray of shape (n_hits,)
        float64 time range of each hit, seconds.
    distances : ndarray of shape (n_hits,)
        float64 exact Euclidean distances, non-decreasing.
    """

    clip_ids: list[str]
    start_s: np.ndarray
    end_s: np.ndarray
    distances: np.ndarray


class WindowIndex:
    """Exact float32 Euclidean k-NN over embedded windows, with window -> (clip, start, end).

    Rows are grouped by clip, clips in the order given (the snapshot's, increasing public id),
    windows of a clip by start then end: position order is the tie order. The matrix is kept
    column-major, ``(dim, n_windows)``, as :class:`~service.core.index.ExactIndex` does.

    Parameters
    ----------
    clip_ids : sequence of str
        Public ids of the clips that have windows, one per block.
    shas : sequence of str
        The blob of each clip's windows.
    offsets : ndarray of shape (n_clips + 1,)
        Rows ``offsets[i]:offsets[i + 1]`` are the windows of ``clip_ids[i]``.
    start_s, end_s : ndarray of shape (n_windows,)
        float64 time range of each window.
    vectors : ndarray of shape (n_windows, dim)
        Embedded windows; stored float32.
    scale_s : ndarray of shape (n_windows,), optional
        The nominal length of each window's scale (``end_s - start_s`` when not given).
    """

    def __init__(
        self,
        clip_ids: Sequence[str],
        shas: Sequence[str],
        offsets: np.ndarray,
        start_s: np.ndarray,
        end_s: np.ndarray,
        vectors: np.ndarray,
        scale_s: np.ndarray | None = None,
    ) -> None:
        vecs = np.asarray(vectors, dtype=np.float32)
        if vecs.ndim != 2 or vecs.shape[0] != start_s.shape[0] != end_s.shape[0]:
            raise ValueError(f"window vectors of shape {vecs.shape} do not match the times")
        self.clip_ids = list(clip_ids)
        self.shas = list(shas)
        self.offsets = np.asarray(offsets, dtype=np.int64)
        self.start_s = np.asarray(start_s, dtype=np.float64)
        self.end_s = np.asarray(end_s, dtype=np.float64)
        scales = self.end_s - self.start_s if scale_s is None else scale_s
        self.scale_s = np.asarray(scales, dtype=np.float64)
        self._scales, self._scale_of = np.unique(self.scale_s, return_inverse=True)
        counts = np.diff(self.offsets)
        self.clip_rows = np.repeat(np.arange(len(self.clip_ids), dtype=np.int32), counts)
        self._columns = np.ascontiguousarray(vecs.T)  # (dim, n_windows)
        self._sq_norms = np.einsum("ij,ij->i", vecs, vecs)  # (n_windows,)
        self._pos = {cid: i for i, cid in enumerate(self.clip_ids)}

    @property
    def size(self) -> int:
        """Number of windows indexed."""
        return int(self.start_s.shape[0])

    @property
    def dim(self) -> int:
        """Dimension of the embedded windows."""
        return int(self._columns.shape[0])

    @property
    def nbytes(self) -> int:
        """Bytes held by the index's arrays (the matrix, norms, times and clip rows)."""
        arrays: list[np.ndarray] = [self._columns, self._sq_norms, self.start_s, self.end_s]
        arrays += [self.scale_s, self.clip_rows, self._scale_of]
        return int(sum(a.nbytes for a in arrays) + self.offsets.nbytes)

    def block(
        self, clip_id: str
    ) -> tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """Return ``(sha256, start_s, end_s, vectors (n, dim), scale_s)`` of a clip, or None."""
        i = self._pos.get(clip_id)
        if i is None:
            return None
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        vectors = self._columns[:, a:b].T
        return self.shas[i], self.start_s[a:b], self.end_s[a:b], vectors, self.scale_s[a:b]

    def search(
        self,
        query: np.ndarray,
        k: int,
        *,
        allowed_clips: np.ndarray | None = None,
        exclude: tuple[str, float, float] | None = None,
        iou: float = 0.5,
        query_s: float | None = None,
        match: float | None = None,
    ) -> WindowHits:
        """Find the ``k`` nearest windows to ``query`` after non-maximum suppression.

        Parameters
        ----------
        query : ndarray of shape (dim,)
            The embedded query.
        k : int
            Most hits, ``>= 1``.
        allowed_clips : ndarray of shape (n_clips,), optional
            bool per clip block (the ``label`` filter); None allows every clip.
        exclude : tuple of (str, float, float), optional
            ``(clip_id, start_s, end_s)``: windows of that clip overlapping that range are never
            returned (``exclude_self``).
        iou : float, default 0.5
            Suppression threshold: a window whose temporal IoU with a better hit of the same
            clip exceeds it is dropped.
        query_s : float, optional
            The query's duration in seconds: only windows whose scale is within ``match`` of it
            either way are ranked (:func:`kinemetric.features.windows.scale_mask`; the nearest
            scale when none is, among the windows ``allowed_clips`` and ``exclude`` leave).
            None ranks every window.
        match : float, optional
            The ratio of ``scale_mask`` (its default, ``DEFAULT_MATCH``, when None).

        Returns
        -------
        WindowHits
            At most ``k`` hits, nearest first (ties by row: clip id, then start).
        """
        from kinemetric.features.windows import DEFAULT_MATCH, non_max_suppression, scale_mask

        if k < 1:
            raise ValueError(f"k must be at least 1, got k={k}")
        q = np.asarray(query, dtype=np.float32).reshape(-1)
        if self.size and q.shape[0] != self.dim:
            raise ValueError(f"query has dimension {q.shape[0]}, the index holds {self.dim}")
        if self.size == 0:
            return _no_hits()
        d2 = q @ self._columns  # (n_windows,) x.q
        d2 *= -2.0
        d2 += self._sq_norms  # |x|^2 - 2 x.q, ranked; |q|^2 is common
        if allowed_clips is not None:
            d2[~np.asarray(allowed_clips, dtype=bool)[self.clip_rows]] = np.inf
        if exclude is not None:
            i = self._pos.get(exclude[0])
            if i is not None:
                a, b = int(self.offsets[i]), int(self.offsets[i + 1])
                overlap = (self.end_s[a:b] > exclude[1]) & (self.start_s[a:b] < exclude[2])
                d2[a:b][overlap] = np.inf
        if query_s is not None and self._scales.size:
            # The scales of the windows the filters left: the nearest one is chosen among them
            # (a label or exclude_self may leave none of the scale nearest to the query).
            present = np.zeros(self._scales.shape[0], dtype=bool)
            present[self._scale_of[np.isfinite(d2)]] = True
            near = np.zeros_like(present)
            ratio = DEFAULT_MATCH if match is None else match
            near[present] = scale_mask(self._scales[present], float(query_s), ratio)
            d2[~near[self._scale_of]] = np.inf  # windows much shorter or longer than the query
        n_valid = int(np.isfinite(d2).sum())
        if n_valid == 0:
            return _no_hits()
        m = min(n_valid, max(_FIRST_CANDIDATES, 16 * k))
        while True:
            # Greedy suppression keeps a hit only for better hits, so running it on the m best
            # windows gives the answer of all windows once it keeps k (or m is all of them).
            if m < d2.shape[0]:
                part = np.argpartition(d2, m - 1)[:m]
                kth = d2[part].max()
                cand = np.flatnonzero(d2 <= kth)  # every window tied with the m-th, row order
            else:
                cand = np.flatnonzero(np.isfinite(d2))
            diff = self._columns[:, cand].T.astype(np.float64) - q.astype(np.float64)
            dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))  # exact, float64
            order = np.lexsort((cand, dist))
            cand, dist = cand[order], dist[order]
            kept = non_max_suppression(
                self.clip_rows[cand], self.start_s[cand], self.end_s[cand], dist, k, iou=iou
            )
            if kept.shape[0] >= k or m >= n_valid:
                break
            m = min(n_valid, m * 4)
        rows = cand[kept]
        return WindowHits(
            clip_ids=[self.clip_ids[int(c)] for c in self.clip_rows[rows]],
            start_s=self.start_s[rows].copy(),
            end_s=self.end_s[rows].copy(),
            distances=dist[kept].copy(),
        )


def _no_hits() -> WindowHits:
    empty = np.empty(0, dtype=np.float64)
    return WindowHits(clip_ids=[], start_s=empty, end_s=empty.copy(), distances=empty.copy())


def build_window_index(
    clip_ids: Sequence[str],
    load: WindowLoader,
    embed: Callable[[np.ndarray], np.ndarray],
    *,
    seed: WindowIndex | None = None,
    max_bytes: int | None = None,
    dim: int | None = None,
    setting: str = "max_bytes",
) -> WindowIndex:
    """Build the window index of a snapshot's clips under one metric.

    Parameters
    ----------
    clip_ids : sequence of str
        The snapshot's indexed clips, in its order.
    load : WindowLoader
        Reads the stored windows of clips (those not reused from ``seed``).
    embed : callable
        ``embed(raw (n, n_features) float32) -> (n, dim)``: the snapshot's embedding of the
        metric; rows that come out not finite are left out (logged).
    seed : WindowIndex, optional
        An index under the same embedding (the previous snapshot's): clips whose blob did not
        change reuse its rows.
    max_bytes : int, optional
        Most bytes the index may hold (:func:`window_index_bytes` of every stored window at
        ``dim``), checked from the windows' rows before any blob is read; None: no bound.
    dim : int, optional
        Dimension of the embedding (needed with ``max_bytes``).
    setting : str, default "max_bytes"
        What the bound is called in the error.

    Returns
    -------
    WindowIndex
        Every finite window of every clip that has windows.

    Raises
    ------
    WindowIndexTooLarge
        When the windows at ``dim`` exceed ``max_bytes``.
    """
    from service.core.index import finite_rows

    stored = load(list(clip_ids))
    if max_bytes is not None:
        if dim is None:
            raise ValueError("max_bytes needs the embedding's dim")
        n_windows = sum(int(ref.start_s.shape[0]) for ref in stored.values())
        need = window_index_bytes(n_windows, dim)
        if need > max_bytes:
            raise WindowIndexTooLarge(
                n_windows=n_windows, dim=dim, nbytes=need, limit=max_bytes, setting=setting
            )
    ids: list[str] = []
    shas: list[str] = []
    starts: list[np.ndarray] = []
    ends: list[np.ndarray] = []
    scales: list[np.ndarray] = []
    blocks: list[np.ndarray] = []
    dropped = n_reused = 0
    for cid in clip_ids:
        ref = stored.get(cid)
        if ref is None:
            continue
        old = seed.block(cid) if seed is not None else None
        if old is not None and old[0] == ref.sha256:
            _, s0, s1, emb, sc = old
            n_reused += 1
        else:
            try:
                raw = ref.read()
            except (OSError, ValueError) as exc:
                log.error("clip %s left out of segment search: its windows: %s", cid, exc)
                continue
            s0, s1, sc = ref.start_s, ref.end_s, ref.scale_s
            emb = _embed_rows(raw, embed)
            ok = finite_rows(emb) if emb.shape[0] else np.ones(0, dtype=bool)
            if not ok.all():
                dropped += int((~ok).sum())
                s0, s1, sc, emb = s0[ok], s1[ok], sc[ok], emb[ok]
        if emb.shape[0] == 0:
            continue
        ids.append(cid)
        shas.append(ref.sha256)
        starts.append(np.asarray(s0, dtype=np.float64))
        ends.append(np.asarray(s1, dtype=np.float64))
        scales.append(np.asarray(sc, dtype=np.float64))
        blocks.append(np.asarray(emb, dtype=np.float32))
    if dropped:
        log.warning("%d window(s) left out of the window index: embedding not finite", dropped)
    counts = [b.shape[0] for b in blocks]
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    if blocks:
        vectors = np.concatenate(blocks)
        return WindowIndex(
            ids,
            shas,
            offsets,
            np.concatenate(starts),
            np.concatenate(ends),
            vectors,
            np.concatenate(scales),
        )
    dim = seed.dim if seed is not None else 0
    empty = np.empty(0, dtype=np.float64)
    return WindowIndex([], [], offsets, empty, empty.copy(), np.empty((0, dim), dtype=np.float32))


def _embed_rows(raw: np.ndarray, embed: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Embed ``raw`` (n, n_features) by chunks of rows; return float32 (n, dim)."""
    parts = []
    with np.errstate(over="ignore", invalid="ignore"):  # screened by the caller
        for start in range(0, raw.shape[0], _EMBED_ROWS):
            parts.append(np.asarray(embed(raw[start : start + _EMBED_ROWS]), dtype=np.float32))
    if not parts:
        return np.empty((0, 0), dtype=np.float32)
    return np.concatenate(parts)
