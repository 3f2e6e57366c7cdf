"""In-memory exact k-NN search over clip embeddings.

The service keeps one immutable :class:`ExactIndex` per (model version, metric). An index is built
once from ``(ids, vectors, labels)`` and never mutated afterwards, so a request that holds a
reference to it computes its whole answer under one consistent state, whatever a concurrent refresh
does. :class:`VectorIndex` is the small interface the rest of the service relies on, so a different
implementation (an approximate index, a GPU one) can replace the exact search without touching the
routes.

Ranking rule (API.md, METHOD.md sec 9): increasing Euclidean distance, ties broken by increasing id.

Which vectors a snapshot holds: those of the active model's descriptor (a model is never applied
to the vectors of another descriptor); without a model, those of the catalog's Euclidean
descriptor (``catalog_state.descriptor``, or the configured one while unset). Ready clips without
a vector of that descriptor (a reindex has not reached them, or failed on them) are left out of
search and counted in :attr:`IndexSnapshot.n_missing`.
"""

from __future__ import annotations

import functools
import logging
import threading
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from service.core.db.base import utcnow
from service.core.db.enums import ClipStatus
from service.core.db.queue import begin_write
from service.core.db.repositories import CatalogRepository, ClipRepository, ModelRepository
from service.core.window_index import (
    RawWindows,
    WindowIndex,
    WindowIndexTooLarge,
    WindowLoader,
    build_window_index,
)

if TYPE_CHECKING:
    from service.core.blobstore import BlobStore
from service.core.filters import ClipFilter, ClipMetadata, filter_mask

__all__ = [
    "FLOAT32_MAX",
    "ExactIndex",
    "IndexSnapshot",
    "LoadedModel",
    "ModelLoader",
    "SearchIndex",
    "VectorIndex",
    "finite_rows",
    "row_problem",
]

log = logging.getLogger(__name__)


FLOAT32_MAX = float(np.finfo(np.float32).max)
"""Largest float32 (about 3.4e38): the index stores and multiplies vectors in float32."""
_MAX_SQ_NORM = FLOAT32_MAX / 4
"""Largest squared norm of an indexed vector. Two vectors within it have ``|x - q|^2 <=
2 |x|^2 + 2 |q|^2 <= FLOAT32_MAX / 2``: every term of the ranking stays finite in float32."""
_CHECK_ROWS = 4096  # rows checked at a time: the temporaries stay small whatever the library size
_UNIT_ROUNDOFF = 2.0**-24  # float32
_MASK_CACHE = 64  # filters whose matching rows an index remembers
_MASK_CACHE_BYTES = 16 << 20  # ... holding at most 16 MiB of rows (2M rows; broad filters evict)
_BATCH_ROWS = 32  # queries per matrix-matrix product of search_many (bounds the temporary)
_SAMPLE_STEP = 16  # every 16th candidate bounds the k-th smallest (_kth_smallest)
_SAMPLE_MIN_RATIO = 16  # ... when the sample holds at least 16 k values


def finite_rows(vectors: np.ndarray) -> np.ndarray:
    """Tell which rows the float32 index can hold.

    A row is kept when every value is finite, within float32 range, and its squared norm is at
    most ``FLOAT32_MAX / 4`` (so the distances of any two kept rows are finite in float32). A
    real clip's vectors are many orders of magnitude inside these bounds; a row outside them
    comes from an absurd coordinate in its file (one root position of ``1e25`` gives a VGPD of
    ``1e43``), and would make every distance of every search ``inf`` or ``nan``.

    Parameters
    ----------
    vectors : ndarray of shape (n_clips, dim) or (dim,)
        Raw, scaled or embedded vectors, any float dtype.

    Returns
    -------
    ndarray of shape (n_clips,)
        bool, True for a row the index can hold (a 1-D input is one row).
    """
    x = np.asarray(vectors)
    if x.ndim == 1:
        x = x[None, :]
    ok = np.ones(x.shape[0], dtype=bool)
    with np.errstate(over="ignore", invalid="ignore"):
        for start in range(0, x.shape[0], _CHECK_ROWS):
            block = np.asarray(x[start : start + _CHECK_ROWS], dtype=np.float64)
            sq = np.einsum("ij,ij->i", block, block)  # inf or nan when a value is
            ok[start : start + block.shape[0]] = np.isfinite(sq) & (sq <= _MAX_SQ_NORM)
    return ok


def row_problem(vector: np.ndarray) -> str | None:
    """Say why one vector cannot be indexed (see :func:`finite_rows`), or ``None`` when it can.

    Parameters
    ----------
    vector : ndarray of shape (dim,)
        The vector.

    Returns
    -------
    str or None
        For example ``"feature 7 is nan"`` or ``"feature 12 is 4.76e+43, beyond float32
        (3.4e+38)"``.
    """
    x = np.asarray(vector, dtype=np.float64).reshape(-1)
    if bool(finite_rows(x)[0]):
        return None
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        return f"feature {int(bad[0])} is {x[bad[0]]} ({bad.size} value(s) not finite)"
    big = np.flatnonzero(np.abs(x) > FLOAT32_MAX)
    if big.size:
        return (
            f"feature {int(big[0])} is {x[big[0]]:.3g}, beyond float32 ({FLOAT32_MAX:.2g}; "
            f"{big.size} value(s) out of range)"
        )
    peak = int(np.argmax(np.abs(x)))
    return (
        f"its norm is {float(np.sqrt(np.sum(x * x))):.3g} (feature {peak} is {x[peak]:.3g}), "
        f"too large for float32 distances (at most {np.sqrt(_MAX_SQ_NORM):.2g})"
    )


@runtime_checkable
class VectorIndex(Protocol):
    """What the search routes need from a k-NN index."""

    @property
    def size(self) -> int:
        """Number of vectors in the index."""
        ...

    @property
    def dim(self) -> int:
        """Dimension of the vectors."""
        ...

    def build(
        self, ids: Sequence[str], vectors: np.ndarray, labels: Sequence[str | None]
    ) -> VectorIndex:
        """Load ``vectors`` (n_clips, dim) under ``ids`` with their ``labels``; return ``self``."""
        ...

    def search(
        self,
        query: np.ndarray,
        k: int,
        label: str | None = None,
        exclude: Collection[str] | None = None,
        *,
        where: ClipFilter | None = None,
        offset: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Return the ids and distances of the ``k`` nearest vectors to ``query``."""
        ...


class ExactIndex:
    """Exact float32 Euclidean k-NN with precomputed squared norms.

    Distances are ranked with ``|x|^2 - 2 x.q + |q|^2`` (one matrix-vector product over the
    index), the ``k`` best found with :func:`numpy.argpartition` and only those sorted. Every
    vector tied with the k-th distance is kept before sorting, so ties are broken by id exactly,
    and the distances returned are recomputed directly as ``|x - q|`` in float64 for the few
    results, so they do not carry the cancellation error of the expanded form.

    Rows are stored sorted by id: position order is id order, which makes "ties by id" a
    property of the position. The matrix is kept column-major, ``(dim, n_clips)``: the
    matrix-vector product then streams each coordinate once over contiguous memory, which
    measured about 1.5x faster than the row-major product at N = 100k, d = 50.
    """

    def __init__(self) -> None:
        self._ids: np.ndarray = np.empty(0, dtype=np.str_)
        self._pos: dict[str, int] = {}
        self._columns = np.empty((0, 0), dtype=np.float32)  # (dim, n_clips)
        self._sq_norms = np.empty(0, dtype=np.float32)
        self._labels: tuple[str | None, ...] = ()
        self._label_rows: dict[str | None, np.ndarray] = {}
        self._meta = ClipMetadata.build(labels=[])
        self._max_sq_norm = 0.0
        self._mask_cache: dict[ClipFilter, np.ndarray] = {}
        self._mask_lock = threading.Lock()

    @property
    def size(self) -> int:
        """Number of vectors in the index."""
        return int(self._ids.shape[0])

    @property
    def dim(self) -> int:
        """Dimension of the vectors (0 for an empty index)."""
        return int(self._columns.shape[0])

    @property
    def ids(self) -> np.ndarray:
        """The ids in index order (increasing), str array of shape (n_clips,)."""
        return self._ids

    def build(
        self,
        ids: Sequence[str],
        vectors: np.ndarray,
        labels: Sequence[str | None],
        meta: ClipMetadata | None = None,
    ) -> ExactIndex:
        """Load the vectors; replaces whatever the index held.

        Parameters
        ----------
        ids : sequence of str
            Unique public clip ids (``c_…``), one per row of ``vectors``.
        vectors : ndarray of shape (n_clips, dim)
            Embedded clips; copied to C-contiguous float32.
        labels : sequence of str or None
            The label of each clip (``None`` when unlabeled), used by the ``label`` filter.
        meta : ClipMetadata, optional
            The metadata of each clip, aligned with ``ids`` (its labels are ``labels``'), used by
            ``where`` filters; without it only the label conditions can match.

        Returns
        -------
        ExactIndex
            ``self``, for chaining.

        Raises
        ------
        ValueError
            When the lengths disagree, ``vectors`` is not 2-D or not finite, or ids repeat.
        """
        ids_arr = np.asarray(list(ids), dtype=np.str_).reshape(-1)
        vecs = np.asarray(vectors)
        if vecs.ndim != 2:
            raise ValueError(f"vectors must be 2-D (n_clips, dim), got shape {vecs.shape}")
        n_meta = ids_arr.shape[0] if meta is None else meta.size
        if (
            vecs.shape[0] != ids_arr.shape[0]
            or len(labels) != ids_arr.shape[0]
            or n_meta != ids_arr.shape[0]
        ):
            raise ValueError(
                f"ids ({ids_arr.shape[0]}), vectors ({vecs.shape[0]}), labels "
                f"({len(labels)}) and metadata ({n_meta}) must have the same length"
            )
        order = np.argsort(ids_arr, kind="stable")
        ids_sorted = ids_arr[order]
        if ids_sorted.size > 1 and bool(np.any(ids_sorted[1:] == ids_sorted[:-1])):
            raise ValueError("ids must be unique")
        vecs32 = np.ascontiguousarray(vecs[order], dtype=np.float32)
        if not np.all(np.isfinite(vecs32)):
            raise ValueError("vectors must be finite")
        labels_sorted = tuple(labels[i] for i in order)
        by_label: dict[str | None, list[int]] = {}
        for row, lab in enumerate(labels_sorted):
            by_label.setdefault(lab, []).append(row)
        self._ids = ids_sorted
        self._pos = {str(clip_id): row for row, clip_id in enumerate(ids_sorted.tolist())}
        self._columns = np.ascontiguousarray(vecs32.T)  # (dim, n_clips)
        self._sq_norms = np.einsum("ij,ij->i", vecs32, vecs32)  # (n_clips,)
        self._labels = labels_sorted
        self._label_rows = {lab: np.asarray(r, dtype=np.int64) for lab, r in by_label.items()}
        self._meta = ClipMetadata.build(labels=labels_sorted) if meta is None else meta.take(order)
        self._max_sq_norm = float(self._sq_norms.max()) if self._sq_norms.size else 0.0
        self._mask_cache = {}
        return self

    @property
    def meta(self) -> ClipMetadata:
        """The clips' metadata in index order (what ``where`` filters test)."""
        return self._meta

    def matching_rows(self, where: ClipFilter) -> np.ndarray:
        """Return the rows (increasing int64 positions) of the clips that meet ``where``.

        The answer of the last ``_MASK_CACHE`` distinct filters is remembered, within
        ``_MASK_CACHE_BYTES`` of rows: a client paging through a filtered ranking, or repeating a
        filter, tests the metadata once.
        """
        with self._mask_lock:
            rows = self._mask_cache.get(where)
        if rows is not None:
            return rows
        rows = np.flatnonzero(filter_mask(self._meta, where)).astype(np.int64)
        rows.flags.writeable = False
        with self._mask_lock:
            self._mask_cache[where] = rows
            held = sum(r.nbytes for r in self._mask_cache.values())
            while len(self._mask_cache) > 1 and (
                len(self._mask_cache) > _MASK_CACHE or held > _MASK_CACHE_BYTES
            ):
                oldest = self._mask_cache.pop(next(iter(self._mask_cache)))
                held -= oldest.nbytes
        return rows

    def _rows(self, label: str | None, where: ClipFilter | None) -> np.ndarray | None:
        """Candidate rows of a search: ``None`` for all, else increasing positions."""
        if where is None or where.is_empty:
            if label is None:
                return None
            return self._label_rows.get(label, np.empty(0, dtype=np.int64))
        return self.matching_rows(where.with_label(label))

    def _slack(self, q: np.ndarray) -> float:
        """Bound of the float32 error of ``|x|^2 - 2 x.q`` over the rows, for query ``q``.

        Higham's bound of a float32 dot product of length d is ``gamma_d |x| |q|`` with
        ``gamma_d = d u / (1 - d u)``; the squared norm, the scaling and the sum add three
        roundings. Every row within twice this of the k-th computed value is re-ranked on its
        exact distance, so the answer does not depend on how the products were computed (one
        matrix-vector product, or a matrix-matrix product for a batch).
        """
        n = self.dim + 3
        gamma = n * _UNIT_ROUNDOFF / (1 - n * _UNIT_ROUNDOFF)
        q64 = q.astype(np.float64)
        q_norm = float(np.sqrt(q64 @ q64))
        x_norm = float(np.sqrt(self._max_sq_norm))
        return gamma * (x_norm * x_norm + 2.0 * x_norm * q_norm)

    def matrix(self) -> np.ndarray:
        """Return every stored vector, row ``i`` for ``ids[i]`` (a read-only view).

        Returns
        -------
        ndarray of shape (n_clips, dim)
            float32; a transposed view of the column-major store, so no copy is made.
        """
        view = self._columns.T
        view.flags.writeable = False
        return view

    def position(self, clip_id: str) -> int | None:
        """Row of ``clip_id`` in the index, or ``None`` when it is not indexed."""
        return self._pos.get(clip_id)

    def vector(self, clip_id: str) -> np.ndarray | None:
        """Return the stored vector of ``clip_id`` (a read-only view), or ``None``."""
        pos = self.position(clip_id)
        if pos is None:
            return None
        vector = self._columns[:, pos].copy()
        vector.flags.writeable = False
        return vector

    def label_of(self, clip_id: str) -> str | None:
        """Return the label held for ``clip_id`` (``None`` when unlabeled or absent)."""
        pos = self.position(clip_id)
        return None if pos is None else self._labels[pos]

    def search(
        self,
        query: np.ndarray,
        k: int,
        label: str | None = None,
        exclude: Collection[str] | None = None,
        *,
        where: ClipFilter | None = None,
        offset: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Find the ``k`` nearest indexed vectors to ``query``.

        Parameters
        ----------
        query : ndarray of shape (dim,)
            The embedded query.
        k : int
            How many results at most (``k >= 1``).
        label : str, optional
            Only consider clips with this label.
        exclude : collection of str, optional
            Clip ids never returned (the query clip itself for ``exclude_self``).
        where : ClipFilter, optional
            Only consider clips meeting it (ANDed with ``label``); distances are computed over
            the matching clips only, so the answer is the exact ``k`` best among them.
        offset : int, default=0
            Skip the ``offset`` nearest first: the answer is ranks ``offset .. offset + k - 1``
            of the same ranking (page 2 of size k is ``offset=k``).

        Returns
        -------
        ids : ndarray of shape (n_results,)
            Public clip ids (str), nearest first, ties by increasing id;
            ``n_results = min(k, candidates - offset)`` (0 when ``offset`` passes the end).
        distances : ndarray of shape (n_results,)
            Euclidean distances, float64, non-decreasing.

        Raises
        ------
        ValueError
            When ``k < 1``, ``offset < 0`` or the query has the wrong dimension.
        """
        q = self._check(query, k, offset)
        rows = self._rows(label, where)
        cols = self._columns if rows is None else self._columns[:, rows]
        if cols.shape[1] == 0:
            return self._ids[:0].copy(), np.empty(0, dtype=np.float64)
        xq = q @ cols  # (n_candidates,) x.q, one pass over the column-major matrix
        xq *= np.float32(-2.0)  # in place: this product is the search's own
        return self._select(xq, q, cols, rows, k, offset, exclude)

    def search_many(
        self,
        queries: np.ndarray,
        k: Sequence[int],
        *,
        label: str | None = None,
        where: ClipFilter | None = None,
        excludes: Sequence[Collection[str] | None] | None = None,
        offsets: Sequence[int] | None = None,
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """Answer several queries under one filter with matrix-matrix products.

        Each answer equals ``search(queries[i], k[i], label, excludes[i], where=where,
        offset=offsets[i])`` exactly: the candidates within the float32 error bound of the cut
        are re-ranked on their float64 distances either way.

        Parameters
        ----------
        queries : ndarray of shape (n_queries, dim)
            The embedded queries.
        k : sequence of int
            Results wanted per query.
        label, where
            As for :meth:`search`, the same for every query.
        excludes : sequence of collections of str, optional
            Ids never returned, per query.
        offsets : sequence of int, optional
            Ranks skipped, per query (default 0).

        Returns
        -------
        list of (ids, distances)
            One pair per query, as :meth:`search` returns it.

        Raises
        ------
        ValueError
            As :meth:`search`, or when the per-query sequences have another length.
        """
        qs = np.asarray(queries, dtype=np.float32)
        if qs.ndim != 2:
            raise ValueError(f"queries must be 2-D (n_queries, dim), got shape {qs.shape}")
        m = qs.shape[0]
        excl = list(excludes) if excludes is not None else [None] * m
        offs = list(offsets) if offsets is not None else [0] * m
        if len(k) != m or len(excl) != m or len(offs) != m:
            raise ValueError(
                f"{m} queries but {len(k)} k, {len(excl)} excludes and {len(offs)} offsets"
            )
        for i in range(m):
            self._check(qs[i], int(k[i]), int(offs[i]))
        rows = self._rows(label, where)
        cols = self._columns if rows is None else self._columns[:, rows]
        out: list[tuple[np.ndarray, np.ndarray]] = []
        if cols.shape[1] == 0:
            return [(self._ids[:0].copy(), np.empty(0, dtype=np.float64)) for _ in range(m)]
        for start in range(0, m, _BATCH_ROWS):
            block = qs[start : start + _BATCH_ROWS]
            d2_block = block @ cols  # (n_block, n_candidates), one pass over the matrix
            d2_block *= np.float32(-2.0)
            for j in range(block.shape[0]):
                i = start + j
                out.append(
                    self._select(
                        d2_block[j], block[j], cols, rows, int(k[i]), int(offs[i]), excl[i]
                    )
                )
        return out

    def _check(self, query: np.ndarray, k: int, offset: int) -> np.ndarray:
        if k < 1:
            raise ValueError(f"k must be at least 1, got k={k}")
        if offset < 0:
            raise ValueError(f"offset must be at least 0, got offset={offset}")
        q = np.asarray(query, dtype=np.float32).reshape(-1)
        if self.size and q.shape[0] != self.dim:
            raise ValueError(f"query has dimension {q.shape[0]}, the index holds {self.dim}")
        return q

    def _select(
        self,
        minus_2xq: np.ndarray,
        q: np.ndarray,
        cols: np.ndarray,
        rows: np.ndarray | None,
        k: int,
        offset: int,
        exclude: Collection[str] | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rank one query's candidates from ``minus_2xq`` = -2 x.q (n_candidates,), in place."""
        d2 = minus_2xq
        d2 += self._sq_norms if rows is None else self._sq_norms[rows]  # |x|^2 - 2 x.q
        n_excluded = 0
        if exclude:
            ex = np.asarray(
                sorted({p for p in (self.position(str(c)) for c in exclude) if p is not None}),
                dtype=np.int64,
            )
            if rows is not None and ex.size:  # rows are increasing: find ex among them
                at = np.searchsorted(rows, ex)
                inside = at < rows.shape[0]
                inside[inside] = rows[at[inside]] == ex[inside]
                ex = at[inside]
            d2[ex] = np.inf
            n_excluded = int(ex.size)
        wanted = offset + k
        kk = min(wanted, d2.shape[0] - n_excluded)
        if kk <= offset:
            return self._ids[:0].copy(), np.empty(0, dtype=np.float64)
        if kk < d2.shape[0]:
            kth = _kth_smallest(d2, kk)
            # every vector tied with the k-th or within the float32 error bound of it
            cand = np.flatnonzero(d2 <= kth + 2.0 * self._slack(q))
        else:
            cand = np.flatnonzero(np.isfinite(d2))
        diff = cols[:, cand].T.astype(np.float64) - q.astype(np.float64)
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))  # exact distances of the candidates
        order = np.lexsort((cand, dist))[offset:kk]  # by distance, then row (= id order)
        best = cand[order]
        global_rows = best if rows is None else rows[best]
        return self._ids[global_rows].copy(), dist[order]


def _kth_smallest(values: np.ndarray, kk: int) -> float:
    """Return the ``kk``-th smallest of ``values`` (n,), exactly, without partitioning them all.

    The ``kk``-th smallest of every ``_SAMPLE_STEP``-th value bounds the answer from above
    (``kk`` values are at most it), so only the values up to that bound are partitioned: about
    ``kk * _SAMPLE_STEP`` of them instead of n (a fifth of the cost at N = 100k, k = 10).
    """
    sample = values[::_SAMPLE_STEP]
    if sample.shape[0] >= _SAMPLE_MIN_RATIO * kk:
        bound = float(np.partition(sample, kk - 1)[kk - 1])
        if np.isfinite(bound):
            near = values[values <= bound]  # at least kk values, the kk smallest among them
            return float(np.partition(near, kk - 1)[kk - 1])
    return float(np.partition(values, kk - 1)[kk - 1])


@dataclass(frozen=True, eq=False)
class LoadedModel:
    """The arrays of one trained metric.

    Parameters
    ----------
    version : int
        Model version.
    descriptor : str
        Key of the descriptor it was trained on (``"vgpd@1"``): it embeds only vectors of it.
    components : ndarray of shape (n_components, n_features)
        W transposed: ``y = (vector * feature_scale) @ components.T``.
    feature_scale : ndarray of shape (n_features,)
        Per-feature scale of the raw descriptor vector (METHOD.md sec 3).
    """

    version: int
    descriptor: str
    components: np.ndarray
    feature_scale: np.ndarray


class IndexSnapshot:
    """Everything one search answer needs, frozen at one catalog version.

    A snapshot is never modified after it is published (the Euclidean index is built on first
    use, once, under the snapshot's own lock, from features that do not change), so a request
    that took a reference answers wholly under the model version it names.

    Parameters
    ----------
    catalog_version : int
        The catalog counter the snapshot reflects.
    descriptor : str
        Key of the descriptor of every vector in the snapshot (the model's, when there is one).
    model : LoadedModel or None
        The active model, or None (then search is Euclidean with ``feature_scale`` fitted on the
        ready clips).
    feature_scale : ndarray of shape (n_features,)
        The scale of both metrics: the model's, or the fitted one.
    learned : ExactIndex or None
        Clips embedded by the model (``None`` without a model).
    euclidean : ExactIndex or None
        Clips as ``vector * feature_scale``, when already built.
    names, labels : dict of str to str
        Name and label of each indexed clip (by public id).
    load_vectors : callable, optional
        ``load_vectors(public_ids) -> ndarray (n, n_features)``, raw vectors of ``descriptor``,
        used to build the Euclidean index lazily.
    scale_clips : int, default=0
        Without a model: how many ready clips there were when ``feature_scale`` was fitted
        (0 with a model).
    n_missing : int, default=0
        Ready clips left out because they have no vector of ``descriptor``.
    load_windows : WindowLoader, optional
        Reads the indexed clips' stored windows of ``descriptor`` (segment search); without it
        the snapshot has no window index.
    window_seed : mapping of str to WindowIndex, optional
        Window indexes of the previous snapshot by metric, under the same embedding: clips whose
        windows did not change reuse their embedded rows.
    max_euclidean_window_bytes : int, optional
        Most bytes of the Euclidean window index (``KINEMETRIC_MAX_EUCLIDEAN_WINDOW_BYTES``): over
        it, :meth:`windows` raises :class:`~service.core.window_index.WindowIndexTooLarge` for
        ``euclidean`` instead of building it. None: no bound.
    meta : ClipMetadata, optional
        Metadata of the indexed clips aligned with ``names`` (in its order), what ``where``
        filters test; without it only label conditions can match.
    read_vectors : callable, optional
        ``read_vectors(public_ids) -> {public_id: ndarray (n_features,)}``, the raw vectors of
        ``descriptor`` of the clips that still have one (the explanation of a few hits,
        :meth:`raw_vectors`); without it :meth:`raw_vectors` uses ``load_vectors``.
    """

    def __init__(
        self,
        *,
        catalog_version: int,
        descriptor: str,
        model: LoadedModel | None,
        feature_scale: np.ndarray,
        learned: ExactIndex | None,
        euclidean: ExactIndex | None,
        names: dict[str, str],
        labels: dict[str, str | None],
        load_vectors: Callable[[Sequence[str]], np.ndarray] | None = None,
        scale_clips: int = 0,
        n_missing: int = 0,
        load_windows: WindowLoader | None = None,
        window_seed: dict[str, WindowIndex] | None = None,
        meta: ClipMetadata | None = None,
        read_vectors: Callable[[Sequence[str]], dict[str, np.ndarray]] | None = None,
        max_euclidean_window_bytes: int | None = None,
    ) -> None:
        if model is not None and model.descriptor != descriptor:
            raise ValueError(
                f"model {model.version} was trained on {model.descriptor}, not on the "
                f"snapshot's {descriptor}: a model is never applied to another descriptor"
            )
        self.catalog_version = catalog_version
        self.descriptor = descriptor
        self.scale_clips = int(scale_clips)
        self.n_missing = int(n_missing)
        self.model = model
        self.feature_scale = np.asarray(feature_scale, dtype=np.float64)
        self.learned = learned
        self._euclidean = euclidean
        self.names = names
        self.labels = labels
        self.meta = (
            meta
            if meta is not None
            else ClipMetadata.build(labels=[labels[i] for i in names], names=list(names.values()))
        )
        if self.meta.size != len(names):
            raise ValueError(f"meta describes {self.meta.size} clips, names {len(names)}")
        self._load_vectors = load_vectors
        self._read_vectors = read_vectors
        self._lock = threading.Lock()
        self._load_windows = load_windows
        self._window_seed = dict(window_seed or {})
        self._windows: dict[str, WindowIndex] = {}
        # One lock per metric: building one metric's window index does not hold up the other's.
        self._windows_locks = {"learned": threading.Lock(), "euclidean": threading.Lock()}
        self._max_euclidean_window_bytes = max_euclidean_window_bytes
        self._windows_refused: dict[str, WindowIndexTooLarge] = {}

    @property
    def model_version(self) -> int | None:
        """Version of the model the snapshot uses, ``None`` without one."""
        return None if self.model is None else self.model.version

    @property
    def size(self) -> int:
        """Number of ready clips indexed."""
        return len(self.names)

    def __contains__(self, clip_id: object) -> bool:
        return clip_id in self.names

    def euclidean(self) -> ExactIndex:
        """Return the Euclidean index (``vector * feature_scale``), built on first use."""
        if self._euclidean is not None:
            return self._euclidean
        with self._lock:
            if self._euclidean is None:
                ids = list(self.names)
                if self._load_vectors is None:
                    raise RuntimeError("snapshot has no Euclidean index and no way to build it")
                raw = self._load_vectors(ids) if ids else np.empty((0, self.feature_scale.shape[0]))
                with np.errstate(over="ignore", invalid="ignore"):  # screened next
                    vectors = raw * self.feature_scale  # (n_clips, n_features)
                ok = finite_rows(vectors)
                meta = self.meta
                if not ok.all():  # screened at the rebuild already: only a safety net
                    log.warning(
                        "%d clip(s) left out of the Euclidean index: scaled %s vector not finite",
                        int((~ok).sum()),
                        self.descriptor,
                    )
                    ids = [i for i, good in zip(ids, ok, strict=True) if good]
                    vectors = vectors[ok]
                    meta = meta.take(np.flatnonzero(ok))
                self._euclidean = ExactIndex().build(
                    ids, vectors, [self.labels[i] for i in ids], meta
                )
            return self._euclidean

    def raw_vectors(self, public_ids: Sequence[str]) -> dict[str, np.ndarray]:
        """Read the raw vectors of :attr:`descriptor` of a few clips (the hits to explain).

        The index holds embedded vectors only (float32, ``n_components`` wide); a raw vector is
        ``n_features`` float64 values, so the few that an explanation needs are read from the
        database, one query, rather than kept for every clip (docs/BENCHMARKS.md, "Explain").

        Parameters
        ----------
        public_ids : sequence of str
            Clip ids.

        Returns
        -------
        dict of str to ndarray of shape (n_features,)
            float64, by public id; a clip whose vector is gone (collected since the snapshot
            was built) is left out.
        """
        ids = list(dict.fromkeys(public_ids))
        if not ids:
            return {}
        if self._read_vectors is not None:
            return self._read_vectors(ids)
        if self._load_vectors is None:
            raise RuntimeError("snapshot has no way to read raw vectors")
        try:
            block = self._load_vectors(ids)
        except KeyError:  # one is gone: read them one by one
            found = {}
            for clip_id in ids:
                try:
                    found[clip_id] = self._load_vectors([clip_id])[0]
                except KeyError:
                    continue
            return found
        return {clip_id: np.asarray(block[i], dtype=np.float64) for i, clip_id in enumerate(ids)}

    def embed(self, vector: np.ndarray, metric: str) -> np.ndarray:
        """Embed raw vectors of the snapshot's descriptor under ``metric``.

        Parameters
        ----------
        vector : ndarray of shape (n_features,) or (n_clips, n_features)
            Raw vectors of :attr:`descriptor`.
        metric : {"learned", "euclidean"}
            ``learned`` needs a model; callers fall back to ``euclidean`` without one.

        Returns
        -------
        ndarray of shape (dim,) or (n_clips, dim)
            float32 vectors comparable with the index of that metric.

        Raises
        ------
        ValueError
            When the vectors do not have the descriptor's length (another descriptor's).
        """
        raw = np.asarray(vector, dtype=np.float64)
        if raw.shape[-1] != self.feature_scale.shape[0]:
            raise ValueError(
                f"vectors of {raw.shape[-1]} features cannot be embedded by a snapshot of "
                f"{self.descriptor} ({self.feature_scale.shape[0]} features)"
            )
        x = raw * self.feature_scale
        if metric == "learned":
            if self.model is None:
                raise ValueError("no model: the learned metric is not available")
            x = x @ self.model.components.T
        return x.astype(np.float32)

    def windows(self, metric: str) -> WindowIndex:
        """Return the window index of ``metric`` (segment search), built on first use.

        The windows are embedded as the clips are (:meth:`embed`), so the snapshot's model
        version names every distance of a segment answer too.

        Raises
        ------
        ValueError
            For ``learned`` without a model.
        RuntimeError
            When the snapshot was built without a window loader.
        WindowIndexTooLarge
            For ``euclidean`` when its windows exceed ``max_euclidean_window_bytes`` (the
            snapshot remembers it: the windows are not read again until the catalog changes).
        """
        if metric == "learned" and self.model is None:
            raise ValueError("no model: the learned metric is not available")
        built = self._windows.get(metric)
        if built is not None:
            return built
        lock = self._windows_locks.get(metric)
        if lock is None:
            raise ValueError(f"metric={metric!r} must be 'learned' or 'euclidean'")
        with lock:
            built = self._windows.get(metric)
            refused = self._windows_refused.get(metric)
            if refused is not None:
                raise refused.again()
            if built is None:
                if self._load_windows is None:
                    raise RuntimeError("snapshot has no window index and no way to build it")
                started = time.perf_counter()
                bound = self._max_euclidean_window_bytes if metric == "euclidean" else None
                try:
                    built = build_window_index(
                        list(self.names),
                        self._load_windows,
                        lambda raw: self.embed(raw, metric),
                        seed=self._window_seed.get(metric),
                        max_bytes=bound,
                        dim=int(self.feature_scale.shape[0]),
                        setting="KINEMETRIC_MAX_EUCLIDEAN_WINDOW_BYTES",
                    )
                except WindowIndexTooLarge as exc:
                    log.warning("window index (%s) refused: %s", metric, exc)
                    self._windows_refused[metric] = exc.again()  # kept without a traceback
                    raise
                self._windows[metric] = built
                self._window_seed.pop(metric, None)  # kept while building: a successor reuses it
                log.info(
                    "window index (%s) at catalog version %d: %d windows of %d clips, %.1f MB, "
                    "built in %.3f s",
                    metric,
                    self.catalog_version,
                    built.size,
                    len(built.clip_ids),
                    built.nbytes / 1e6,
                    time.perf_counter() - started,
                )
            return built

    def built_windows(self) -> dict[str, WindowIndex]:
        """Return the window indexes built so far, by metric (to seed the next snapshot)."""
        return dict(self._windows)

    def unused_window_seed(self) -> dict[str, WindowIndex]:
        """Return the seeds this snapshot was given and has not built from, by metric."""
        return dict(self._window_seed)  # no lock: a build in progress holds it for seconds

    def index_for(self, metric: str) -> ExactIndex:
        """Return the index of ``metric`` (``learned`` needs a model)."""
        if metric == "learned":
            if self.learned is None:
                raise ValueError("no model: the learned metric is not available")
            return self.learned
        return self.euclidean()


ModelLoader = Callable[[Any], LoadedModel]
"""``load(model_row) -> LoadedModel``: reads the arrays of an active :class:`Model` row."""

WARM_MIN_WINDOWS = 50_000
"""A new snapshot builds in the background the window indexes its predecessor had built, when
they held at least this many windows (about an hour of takes, 3 s of building under a model):
the first segment search after a model change, or after the first clip's ingest, does not wait
for them. Smaller ones are built by that search, as before."""

_SCALE_SAMPLE_CLIPS = 512
"""Ready clips whose sketches fit the no-model scale; a larger library uses an even sample."""
_SCALE_REFIT_GROWTH = 1.25
"""The no-model scale is refitted once the ready set has grown or shrunk by this factor."""


def _fit_scale_on_ready(session: Session, descriptor: str, clip_ids: Sequence[int]) -> np.ndarray:
    """Fit the ``global_robust`` scale of ``descriptor`` on the ready clips (no model yet).

    Up to ``_SCALE_SAMPLE_CLIPS`` clips are used as they are; a larger library uses that many
    clips evenly spaced in id order (upload order), so the cost of a fit stays bounded (about
    2.5 s for 512 clips on one core) whatever the size of the library. The no-model scale only
    sets the Euclidean metric shown before the first training: a sample of 512 clips' percentiles
    is close to that of all, and the first model refits the scale on its training clips anyway.
    The clips' sketches and their vectors of ``descriptor`` go to
    :func:`kinemetric.features.descriptor.fit_descriptor_scale`.
    """
    from kinemetric.features.descriptor import fit_descriptor_scale, get_descriptor

    spec = get_descriptor(descriptor)
    ids = np.asarray(clip_ids, dtype=np.int64)
    if len(ids) == 0:
        return np.zeros(spec.n_features, dtype=np.float64)
    if len(ids) > _SCALE_SAMPLE_CLIPS:
        ids = ids[np.unique(np.linspace(0, len(ids) - 1, _SCALE_SAMPLE_CLIPS).round().astype(int))]
    vectors, sketches, counts = [], [], []
    rows = ClipRepository(session).vectors_and_sketches(descriptor, [int(i) for i in ids])
    for vector, sketch, n_frames in rows:
        if not np.isfinite(sketch).all():  # one inf would zero the scale of its features
            continue
        vectors.append(vector)
        sketches.append(sketch)
        counts.append(n_frames)
    if not sketches:
        return np.zeros(spec.n_features, dtype=np.float64)
    scale = fit_descriptor_scale(
        spec, np.stack(vectors), np.stack(sketches), np.asarray(counts), norm="global_robust"
    )
    return np.asarray(scale, dtype=np.float64)


def _reusable_scale(
    previous: IndexSnapshot | None, n_clips: int, descriptor: str
) -> np.ndarray | None:
    """Return the previous no-model scale while the ready set is about the same size."""
    if previous is None or previous.model is not None or previous.scale_clips == 0:
        return None
    if previous.descriptor != descriptor:
        return None
    ratio = n_clips / previous.scale_clips
    if 1 / _SCALE_REFIT_GROWTH <= ratio <= _SCALE_REFIT_GROWTH:
        return previous.feature_scale
    return None


class SearchIndex:
    """The replica's current :class:`IndexSnapshot`, kept in step with the database.

    Every call of :meth:`current` reads the catalog version (one indexed single-row query) and,
    when it differs from the snapshot's, builds a new snapshot and swaps it in atomically; so
    replicas agree, and a deleted or relabeled clip leaves results at once. A rebuild reuses the
    embedded vectors of clips already indexed under the same model and reads the features of
    the new clips only.

    Parameters
    ----------
    session_factory : sessionmaker
        Opens sessions on the service database.
    load_model : callable
        Reads the arrays of an active model row (see :data:`ModelLoader`).
    descriptor : str, default="vgpd@1"
        The configured descriptor (``Settings.descriptor``): the no-model Euclidean search uses
        it while the catalog has not pinned one.
    blobs : BlobStore, optional
        Where the window vectors are (segment search); without it no snapshot has windows.
    max_euclidean_window_bytes : int, optional
        Bound of every snapshot's Euclidean window index
        (``Settings.max_euclidean_window_bytes``); None: no bound.
    """

    def __init__(
        self,
        session_factory: sessionmaker[Session],
        load_model: ModelLoader,
        descriptor: str = "vgpd@1",
        *,
        blobs: BlobStore | None = None,
        max_euclidean_window_bytes: int | None = None,
    ) -> None:
        self._blobs = blobs
        self._max_euclidean_window_bytes = max_euclidean_window_bytes
        self._session_factory = session_factory
        self._load_model = load_model
        self._descriptor = descriptor
        self._snapshot: IndexSnapshot | None = None
        self._lock = threading.Lock()
        self._model_cache: LoadedModel | None = None
        self._excluded: set[int] = set()
        self.warming: threading.Thread | None = None  # the last window warm-up started (tests)

    def peek(self) -> IndexSnapshot | None:
        """Return the snapshot in use without checking the database (``None`` at first)."""
        return self._snapshot

    def install(self, snapshot: IndexSnapshot) -> None:
        """Publish ``snapshot`` as the current one (benchmarks, tests)."""
        with self._lock:
            self._snapshot = snapshot

    def current(self) -> IndexSnapshot:
        """Return a snapshot at the database's current catalog version, rebuilding if needed."""
        with self._session_factory() as session:
            version = CatalogRepository(session).version()
        snap = self._snapshot
        if snap is not None and snap.catalog_version == version:
            return snap
        with self._lock:
            snap = self._snapshot
            if snap is not None and snap.catalog_version >= version:
                return snap
            previous = snap
            snap = self._rebuild(previous)
            self._snapshot = snap
        self._warm_windows(previous, snap)
        return snap

    def _warm_windows(self, previous: IndexSnapshot | None, snapshot: IndexSnapshot) -> None:
        """Build ``snapshot``'s window indexes in the background when ``previous`` had large ones.

        Segment search builds a snapshot's window index on first use
        (:meth:`IndexSnapshot.windows`); under a new model that is every window embedded again,
        seconds per indexed hour. A daemon thread builds those the last snapshot had built
        (:data:`WARM_MIN_WINDOWS` windows or more), unless a newer snapshot replaces this one
        first; a search arriving meanwhile waits on the same lock instead of building twice.
        Failures are the search's to report (logged).
        """
        if previous is None:
            return
        has_model = snapshot.model is not None
        wanted = [
            metric
            for metric, built in previous.built_windows().items()
            if built.size >= WARM_MIN_WINDOWS and (metric != "learned" or has_model)
        ]
        if not wanted:
            return

        def warm() -> None:
            for metric in wanted:
                if self._snapshot is not snapshot:
                    return  # superseded: the next snapshot warms its own
                try:
                    snapshot.windows(metric)
                except Exception as exc:  # noqa: BLE001 - the next search reports it
                    log.warning("window index (%s) not warmed: %s", metric, exc)

        self.warming = threading.Thread(target=warm, name="window-index-warm", daemon=True)
        self.warming.start()

    def _model_for(self, row: Any) -> LoadedModel:
        cached = self._model_cache
        if cached is not None and cached.version == row.version:
            return cached
        loaded = self._load_model(row)
        if loaded.descriptor != row.descriptor:
            raise ValueError(
                f"the file of model {row.version} holds a model of {loaded.descriptor}, its row "
                f"says {row.descriptor}: refusing to apply it"
            )
        self._model_cache = loaded
        return loaded

    def _loader(self, descriptor: str) -> Callable[[Sequence[str]], np.ndarray]:
        factory = self._session_factory

        def load(public_ids: Sequence[str]) -> np.ndarray:
            with factory() as session:
                found = ClipRepository(session).vectors_by_public_id(descriptor, public_ids)
            return np.stack([found[p] for p in public_ids])

        return load

    def _window_loader(self, descriptor: str) -> WindowLoader | None:
        """Read the stored windows of ``descriptor`` of clips (None without a blob store)."""
        from service.core.windows import WINDOWS_KEY

        blobs, factory = self._blobs, self._session_factory
        if blobs is None:
            return None

        def load(public_ids: Sequence[str]) -> dict[str, RawWindows]:
            with factory() as session:
                repo = ClipRepository(session)
                ids = repo.internal_ids(public_ids)
                sets = repo.window_sets(descriptor, list(ids.values()))
            out: dict[str, RawWindows] = {}
            for pid, cid in ids.items():
                found = sets.get(cid)
                if found is None or found.sha256 is None or found.windows != WINDOWS_KEY:
                    continue  # none yet, or of another layout: a reindex computes them

                read = functools.partial(
                    _read_windows, blobs, found.sha256, found.n_windows, found.n_features
                )
                out[pid] = RawWindows(found.sha256, found.start_s, found.end_s, found.scale_s, read)
            return out

        return load

    def _window_seed(
        self, previous: IndexSnapshot | None, descriptor: str, model: LoadedModel | None
    ) -> dict[str, WindowIndex]:
        """Return the previous snapshot's window indexes when the embedding did not change."""
        if previous is None or previous.descriptor != descriptor:
            return {}
        if previous.model_version != (None if model is None else model.version):
            return {}
        # What it built, else the seed it had not used yet (a snapshot replaced before its
        # first segment search, or while its warm-up was building): reuse is not lost.
        return {**previous.unused_window_seed(), **previous.built_windows()}

    def _reader(self, descriptor: str) -> Callable[[Sequence[str]], dict[str, np.ndarray]]:
        factory = self._session_factory

        def read(public_ids: Sequence[str]) -> dict[str, np.ndarray]:
            with factory() as session:
                return ClipRepository(session).vectors_by_public_id(descriptor, public_ids)

        return read

    @property
    def excluded_clips(self) -> int:
        """Distinct clips this replica has left out of its index because of their vectors."""
        return len(self._excluded)

    def _euclidean_descriptor(self, catalog: CatalogRepository) -> str:
        """Return the descriptor of the no-model search: the catalog's, else the configured one."""
        from kinemetric.features.descriptor import get_descriptor

        pinned = catalog.descriptor()
        if pinned is None:
            return self._descriptor
        try:
            get_descriptor(pinned)
        except ValueError:
            log.error(
                "the catalog's Euclidean descriptor %s is not one this library computes; "
                "searching with %s instead (run POST /v1/admin/reindex)",
                pinned,
                self._descriptor,
            )
            return self._descriptor
        return pinned

    def _rebuild(self, previous: IndexSnapshot | None) -> IndexSnapshot:
        started = time.perf_counter()
        left_out: list[_LeftOut] = []
        with self._session_factory() as session, session.begin():
            if session.get_bind().dialect.name == "postgresql":
                session.connection(execution_options={"isolation_level": "REPEATABLE READ"})
            catalog = CatalogRepository(session)
            version = catalog.version()  # read first: data is at least this new
            active = ModelRepository(session).active()
            if active is None:
                snapshot = self._euclidean_snapshot(
                    session, version, self._euclidean_descriptor(catalog), previous, left_out
                )
            else:
                snapshot = self._model_snapshot(session, version, active, previous, left_out)
        if left_out:
            self._settle_left_out(snapshot, left_out)
        log.info(
            "search index at catalog version %d: %d clips of %s (%d ready clips without one), "
            "model %s, built in %.3f s",
            snapshot.catalog_version,
            snapshot.size,
            snapshot.descriptor,
            snapshot.n_missing,
            snapshot.model_version,
            time.perf_counter() - started,
        )
        return snapshot

    def _euclidean_snapshot(
        self,
        session: Session,
        version: int,
        descriptor: str,
        previous: IndexSnapshot | None,
        left_out: list[_LeftOut],
    ) -> IndexSnapshot:
        from kinemetric.features.descriptor import get_descriptor

        n_features = get_descriptor(descriptor).n_features
        rows = ClipRepository(session).searchable_rows(descriptor, n_features)
        n_missing = ClipRepository(session).count_ready() - len(rows)
        raw = ClipRepository(session).vectors_by_id(descriptor, [r[0] for r in rows])
        block = (
            np.stack([raw[r[0]] for r in rows]) if rows else np.empty((0, n_features))
        )  # (n_clips, n_features)
        ok = _screen(rows, block, f"its stored {descriptor} vector", descriptor, raw, left_out)
        rows, block = [r for r, good in zip(rows, ok, strict=True) if good], block[ok]
        # Refitting the scale on every newly ready clip made each search of a library being
        # ingested pay a full sketch merge (minutes past a few hundred clips).
        scale = _reusable_scale(previous, len(rows), descriptor)
        scale_clips = previous.scale_clips if scale is not None else len(rows)  # type: ignore[union-attr]
        if scale is None:
            scale = _fit_scale_on_ready(session, descriptor, [r[0] for r in rows])
        with np.errstate(over="ignore", invalid="ignore"):  # screened next
            vectors = block * scale
        ok = _screen(
            rows,
            vectors,
            f"its {descriptor} vector scaled for the Euclidean metric",
            descriptor,
            raw,
            left_out,
        )
        rows, vectors = [r for r, good in zip(rows, ok, strict=True) if good], vectors[ok]
        ids, names, labels = _catalog_of(rows)
        meta = _metadata_of(session, rows)
        return IndexSnapshot(
            catalog_version=version,
            descriptor=descriptor,
            model=None,
            feature_scale=scale,
            learned=None,
            euclidean=ExactIndex().build(ids, vectors, [labels[i] for i in ids], meta),
            names=names,
            labels=labels,
            load_vectors=self._loader(descriptor),
            scale_clips=scale_clips,
            n_missing=n_missing,
            load_windows=self._window_loader(descriptor),
            max_euclidean_window_bytes=self._max_euclidean_window_bytes,
            window_seed=(
                self._window_seed(previous, descriptor, None)
                if previous is not None and np.array_equal(previous.feature_scale, scale)
                else None
            ),
            meta=meta,
            read_vectors=self._reader(descriptor),
        )

    def _model_snapshot(
        self,
        session: Session,
        version: int,
        active: Any,
        previous: IndexSnapshot | None,
        left_out: list[_LeftOut],
    ) -> IndexSnapshot:
        model = self._model_for(active)
        descriptor = model.descriptor
        rows = ClipRepository(session).searchable_rows(descriptor, int(model.components.shape[1]))
        n_missing = ClipRepository(session).count_ready() - len(rows)
        reuse = (
            previous is not None
            and previous.model is not None
            and previous.model.version == model.version
            and previous.learned is not None
        )
        dim = model.components.shape[0]
        vectors = np.empty((len(rows), dim), dtype=np.float32)
        missing: list[int] = []
        for row_no, (_cid, pid, _name, _label) in enumerate(rows):
            old = previous.learned.vector(pid) if reuse else None  # type: ignore[union-attr]
            if old is None:
                missing.append(row_no)
            else:
                vectors[row_no] = old
        keep = np.ones(len(rows), dtype=bool)
        if missing:
            raw = ClipRepository(session).vectors_by_id(descriptor, [rows[m][0] for m in missing])
            todo = np.asarray(missing, dtype=np.intp)
            block = np.stack([raw[rows[m][0]] for m in missing])
            stages = (
                (f"its stored {descriptor} vector", lambda b: b),
                (
                    f"its {descriptor} vector scaled by model {model.version}",
                    lambda b: b * model.feature_scale,
                ),
                (
                    f"its embedding under model {model.version}",
                    lambda b: b @ model.components.T,
                ),
            )
            for what, step in stages:
                with np.errstate(over="ignore", invalid="ignore"):  # screened next
                    block = step(block)
                ok = _screen([rows[m] for m in todo], block, what, descriptor, raw, left_out)
                keep[todo[~ok]] = False
                todo, block = todo[ok], block[ok]
            vectors[todo] = block
        rows = [r for r, good in zip(rows, keep, strict=True) if good]
        ids, names, labels = _catalog_of(rows)
        meta = _metadata_of(session, rows)
        return IndexSnapshot(
            catalog_version=version,
            descriptor=descriptor,
            model=model,
            feature_scale=model.feature_scale,
            learned=ExactIndex().build(ids, vectors[keep], [labels[i] for i in ids], meta),
            euclidean=None,
            names=names,
            labels=labels,
            load_vectors=self._loader(descriptor),
            n_missing=n_missing,
            load_windows=self._window_loader(descriptor),
            max_euclidean_window_bytes=self._max_euclidean_window_bytes,
            window_seed=self._window_seed(previous, descriptor, model),
            meta=meta,
            read_vectors=self._reader(descriptor),
        )

    def _settle_left_out(self, snapshot: IndexSnapshot, left_out: Sequence[_LeftOut]) -> None:
        """Mark the clips left out of ``snapshot`` ``failed``, in a short transaction of its own.

        A clip is failed only while it is still ready with the very vector that was judged (a
        clip re-ingested or reindexed meanwhile keeps its new state), and the catalog is bumped
        so every replica drops it. When that bump is the only change since the snapshot's
        version, the snapshot already shows the new catalog and is relabelled rather than
        rebuilt. A failure to write is logged: the snapshot serves anyway, without the clips.
        """
        self._excluded.update(item.clip_id for item in left_out)
        for item in left_out:
            log.warning(
                "clip %s (%s) left out of search: %s", item.public_id, item.name, item.reason
            )
        try:
            with self._session_factory() as session, begin_write(session):
                repo = ClipRepository(session)
                failed = 0
                for item in left_out:
                    clip = repo.get(item.clip_id)
                    stored = repo.get_vector_row(item.clip_id, item.descriptor)
                    if (
                        clip is None
                        or clip.status != ClipStatus.READY
                        or stored is None
                        or bytes(stored.vector) != item.vector
                    ):
                        continue
                    repo.mark_failed(clip, f"{item.name}: {item.reason}", now=utcnow())
                    failed += 1
                if failed:
                    new_version = CatalogRepository(session).bump(now=utcnow())
                    if new_version == snapshot.catalog_version + 1:
                        snapshot.catalog_version = new_version
        except Exception:  # the database may be read-only or down: search still answers
            log.exception("could not mark %d clip(s) left out of search failed", len(left_out))


def _read_windows(blobs: BlobStore, sha256: str, n_windows: int, n_features: int) -> np.ndarray:
    """Read one clip's window vectors from the blob store, float32 (n_windows, n_features)."""
    from service.core.windows import decode_vectors

    return decode_vectors(blobs.read_bytes(sha256), n_windows=n_windows, n_features=n_features)


@dataclass(frozen=True)
class _LeftOut:
    """A ready clip whose vector the index cannot hold, and why."""

    clip_id: int
    public_id: str
    name: str
    descriptor: str  # the key of the vector that was judged
    vector: bytes  # its stored bytes
    reason: str


def _catalog_of(
    rows: Sequence[tuple[int, str, str, str | None]],
) -> tuple[list[str], dict[str, str], dict[str, str | None]]:
    """Public ids, names and labels of the indexed rows."""
    return [r[1] for r in rows], {r[1]: r[2] for r in rows}, {r[1]: r[3] for r in rows}


def _metadata_of(
    session: Session, rows: Sequence[tuple[int, str, str, str | None]]
) -> ClipMetadata:
    """Metadata of the indexed rows, in their order (one query over the ready clips)."""
    found = ClipRepository(session).search_metadata()
    values = [found.get(r[0]) for r in rows]  # a row is ready: it is there, unless raced
    return ClipMetadata.build(
        labels=[r[3] for r in rows],
        names=[r[2] for r in rows],
        formats=[None if v is None else v[0] for v in values],
        fps=[None if v is None else v[1] for v in values],
        duration_s=[None if v is None else v[2] for v in values],
        source_joints=[None if v is None else v[3] for v in values],
        created_at=[None if v is None else v[4] for v in values],
    )


def _screen(
    rows: Sequence[tuple[int, str, str, str | None]],
    vectors: np.ndarray,
    what: str,
    descriptor: str,
    raw: dict[int, np.ndarray],
    left_out: list[_LeftOut],
) -> np.ndarray:
    """Check ``vectors`` (n_rows, dim) with :func:`finite_rows`; record the rows that fail.

    ``raw`` holds the stored ``descriptor`` vectors by internal clip id (what was judged).
    Returns the bool mask of the rows kept, shape (n_rows,).
    """
    ok = finite_rows(vectors)
    for i in np.flatnonzero(~ok):
        cid, pid, name, _label = rows[int(i)]
        reason = (
            f"left out of search: {what} cannot be indexed ({row_problem(vectors[i])}); the "
            "file most likely holds an absurd coordinate: correct it and upload it again"
        )
        stored = np.ascontiguousarray(raw[cid], dtype="<f8").tobytes()
        left_out.append(_LeftOut(cid, pid, name, descriptor, stored, reason))
    return ok
