"""Retrieval metrics of METHOD.md sec 10.2: R-precision (the paper's TopN), mAP, 1-NN, P-R curves.

Every query ranks the whole database by increasing distance, ties broken by database index. For a
query of class ``c``, ``N_q`` is the number of class-``c`` clips in the database; a query with
``N_q = 0`` has no answer to find and is skipped (its per-query values are NaN and it counts in no
mean). The functions below work on the boolean relevance matrix in rank order, all queries at once.

Examples
--------
>>> import numpy as np
>>> relevant = np.array([[True, False, True, False]])  # hits at ranks 1 and 3, N_q = 2
>>> r_precision(relevant)
array([0.5])
>>> average_precision(relevant).round(4)  # (1/1 + 2/3) / 2
array([0.8333])
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.distance import cdist

__all__ = [
    "N_PR_POINTS",
    "RECALL_LEVELS",
    "RetrievalScores",
    "average_precision",
    "breakdown",
    "evaluate_retrieval",
    "evaluate_within_groups",
    "interpolated_pr",
    "labeled_groups",
    "nearest_neighbor_hits",
    "r_precision",
    "rank_database",
    "relevance_matrix",
    "summarize",
]

N_PR_POINTS = 11
RECALL_LEVELS: NDArray[np.float64] = np.linspace(0.0, 1.0, N_PR_POINTS)  # 0, 0.1, ..., 1
LABELED_GROUP = "labeled"
UNLABELED_ONLY_GROUP = "unlabeled_only"


@dataclass(frozen=True, eq=False)
class RetrievalScores:
    """Scores of one set of queries against one database.

    Attributes
    ----------
    r_precision, map, nn1 : float
        Means over the scored queries (those with ``N_q > 0``) of R-precision, average precision and
        1-NN accuracy; NaN when no query is scored.
    pr_curve : ndarray of shape (11,)
        Mean over the scored queries of the 11-point interpolated precision at recall
        0, 0.1, ..., 1.
    query_r_precision, query_average_precision, query_nn1 : ndarray of shape (n_queries,)
        Per-query values, NaN where the query was skipped.
    query_pr : ndarray of shape (n_queries, 11)
        Per-query interpolated precision, NaN rows where the query was skipped.
    n_relevant : ndarray of shape (n_queries,)
        ``N_q``: how many database clips share the query's class.
    """

    r_precision: float
    map: float
    nn1: float
    pr_curve: NDArray[np.float64]
    query_r_precision: NDArray[np.float64]
    query_average_precision: NDArray[np.float64]
    query_nn1: NDArray[np.float64]
    query_pr: NDArray[np.float64]
    n_relevant: NDArray[np.int64]

    @property
    def scored(self) -> NDArray[np.bool_]:
        """Mask of shape (n_queries,): the queries with ``N_q > 0``, which the means count."""
        return self.n_relevant > 0

    @property
    def n_queries(self) -> int:
        """Number of queries given, scored or not."""
        return int(self.n_relevant.shape[0])

    @property
    def n_scored(self) -> int:
        """Number of queries the means count."""
        return int(np.count_nonzero(self.scored))

    def restrict(self, mask: ArrayLike) -> RetrievalScores:
        """Return the scores of the queries selected by ``mask`` alone.

        Parameters
        ----------
        mask : array-like of bool, shape (n_queries,), or of int indices
            Which queries to keep.

        Returns
        -------
        RetrievalScores
            Means recomputed over the kept, scored queries.
        """
        keep = np.asarray(mask)
        if keep.dtype == bool and keep.shape != (self.n_queries,):
            raise ValueError(f"mask has shape {keep.shape}, expected ({self.n_queries},)")
        return _from_per_query(
            self.query_r_precision[keep],
            self.query_average_precision[keep],
            self.query_nn1[keep],
            self.query_pr[keep],
            self.n_relevant[keep],
        )

    def summary(self) -> dict[str, object]:
        """Return the means as plain Python numbers, for JSON.

        Returns
        -------
        dict
            ``r_precision``, ``map``, ``nn1``, ``pr_curve`` (list of 11 floats), ``n_queries`` and
            ``n_scored``.
        """
        return {
            "r_precision": float(self.r_precision),
            "map": float(self.map),
            "nn1": float(self.nn1),
            "pr_curve": [float(v) for v in self.pr_curve],
            "n_queries": self.n_queries,
            "n_scored": self.n_scored,
        }


def rank_database(
    Q: ArrayLike | None = None,
    D: ArrayLike | None = None,
    *,
    distances: ArrayLike | None = None,
) -> NDArray[np.intp]:
    """Rank the database for every query by increasing Euclidean distance, ties by DB index.

    Parameters
    ----------
    Q : array-like of shape (n_queries, n_dims), optional
        Embedded query vectors.
    D : array-like of shape (n_db, n_dims), optional
        Embedded database vectors, in the same space as ``Q``.
    distances : array-like of shape (n_queries, n_db), optional
        Precomputed distances (for methods whose distance depends on the query); when given, ``Q``
        and ``D`` are not used.

    Returns
    -------
    ndarray of shape (n_queries, n_db)
        Row ``i`` lists database indices from nearest to farthest for query ``i``.

    Examples
    --------
    >>> rank_database([[0.0]], [[2.0], [1.0], [-1.0]])
    array([[1, 2, 0]])
    """
    dist = _distances(Q, D, distances)
    return np.argsort(dist, axis=1, kind="stable")  # stable sort: equal distances keep DB order


def relevance_matrix(
    ranking: ArrayLike, q_labels: ArrayLike, d_labels: ArrayLike
) -> NDArray[np.bool_]:
    """Mark which ranked database clips share the query's class.

    Parameters
    ----------
    ranking : array-like of int, shape (n_queries, n_db)
        Database indices in rank order, as :func:`rank_database` returns.
    q_labels : array-like, shape (n_queries,)
        Class of each query.
    d_labels : array-like, shape (n_db,)
        Class of each database clip.

    Returns
    -------
    ndarray of bool, shape (n_queries, n_db)
        ``rel[i, k]`` is true when the clip at rank ``k + 1`` of query ``i`` is relevant.
    """
    ranking = np.asarray(ranking)
    q_labels = np.asarray(q_labels)
    d_labels = np.asarray(d_labels)
    if ranking.ndim != 2 or ranking.shape[0] != q_labels.shape[0]:
        raise ValueError(f"ranking has shape {ranking.shape}, expected ({q_labels.shape[0]}, n_db)")
    return d_labels[ranking] == q_labels[:, None]


def r_precision(relevant: ArrayLike) -> NDArray[np.float64]:
    """R-precision per query: the fraction of relevant clips among the first ``N_q`` ranks.

    Parameters
    ----------
    relevant : array-like of bool, shape (n_queries, n_db)
        Relevance in rank order over the whole database.

    Returns
    -------
    ndarray of shape (n_queries,)
        ``(1/N_q) sum_{k <= N_q} rel_k``; NaN where ``N_q = 0``.
    """
    rel, n_rel = _relevance(relevant)
    hits = np.cumsum(rel, axis=1)  # (n_queries, n_db)
    at_r = np.take_along_axis(hits, np.maximum(n_rel - 1, 0)[:, None], axis=1)[:, 0]
    return _safe_divide(at_r, n_rel)


def average_precision(relevant: ArrayLike) -> NDArray[np.float64]:
    """Average precision per query over the full ranking.

    Parameters
    ----------
    relevant : array-like of bool, shape (n_queries, n_db)
        Relevance in rank order over the whole database.

    Returns
    -------
    ndarray of shape (n_queries,)
        ``(1/N_q) sum_k P(k) rel_k`` with ``P(k)`` the precision at rank ``k``; NaN where
        ``N_q = 0``.
    """
    rel, n_rel = _relevance(relevant)
    ranks = np.arange(1, rel.shape[1] + 1)
    precision = np.cumsum(rel, axis=1) / ranks  # (n_queries, n_db)
    return _safe_divide(np.sum(precision * rel, axis=1), n_rel)


def nearest_neighbor_hits(relevant: ArrayLike) -> NDArray[np.float64]:
    """1-NN accuracy per query: 1.0 when the nearest database clip shares the query's class.

    Parameters
    ----------
    relevant : array-like of bool, shape (n_queries, n_db)
        Relevance in rank order over the whole database.

    Returns
    -------
    ndarray of shape (n_queries,)
        1.0 or 0.0; NaN where ``N_q = 0``.
    """
    rel, n_rel = _relevance(relevant)
    first = rel[:, 0].astype(np.float64) if rel.shape[1] else np.zeros(rel.shape[0])
    return np.where(n_rel > 0, first, np.nan)


def interpolated_pr(relevant: ArrayLike, n_points: int = N_PR_POINTS) -> NDArray[np.float64]:
    """Interpolated precision per query at evenly spaced recall levels.

    ``P_int(rho) = max_{k: R(k) >= rho} P(k)`` with ``P(k)`` and ``R(k)`` the precision and
    recall of the first ``k`` ranks, at ``rho = 0, 1/(n_points - 1), ..., 1``. The comparison
    ``R(k) >= rho`` is made in integers (``(n_points - 1) * hits_k >= i * N_q``), so no level is
    missed by round-off.

    Parameters
    ----------
    relevant : array-like of bool, shape (n_queries, n_db)
        Relevance in rank order over the whole database.
    n_points : int, default=11
        Number of recall levels.

    Returns
    -------
    ndarray of shape (n_queries, n_points)
        Non-increasing along each row; NaN rows where ``N_q = 0``.
    """
    if n_points < 2:
        raise ValueError(f"n_points={n_points} must be at least 2")
    rel, n_rel = _relevance(relevant)
    n_queries, n_db = rel.shape
    out = np.full((n_queries, n_points), np.nan)
    scored = n_rel > 0
    if n_db == 0 or not np.any(scored):
        return out
    rel, n_rel = rel[scored], n_rel[scored]
    precision = np.cumsum(rel, axis=1) / np.arange(1, n_db + 1)  # (n_scored, n_db)
    best_from = np.maximum.accumulate(precision[:, ::-1], axis=1)[:, ::-1]  # max over ranks >= k
    # Rank positions of the hits in order: hit_pos[i, h - 1] is where the h-th relevant clip sits.
    hit_pos = np.argsort(~rel, axis=1, kind="stable")  # (n_scored, n_db)
    steps = n_points - 1
    level = np.arange(n_points)
    needed = -(
        (-level[None, :] * n_rel[:, None]) // steps
    )  # ceil(i N_q / steps), (n_scored, n_pts)
    first_rank = np.where(
        needed > 0, np.take_along_axis(hit_pos, np.maximum(needed - 1, 0), axis=1), 0
    )
    out[scored] = np.take_along_axis(best_from, first_rank, axis=1)
    return out


def evaluate_retrieval(
    Q: ArrayLike | None,
    q_labels: ArrayLike,
    D: ArrayLike | None,
    d_labels: ArrayLike,
    *,
    distances: ArrayLike | None = None,
) -> RetrievalScores:
    """Score queries against a database under the Euclidean distance of their embeddings.

    Parameters
    ----------
    Q : array-like of shape (n_queries, n_dims) or None
        Embedded queries (``y = W'x``); may be None when ``distances`` is given.
    q_labels : array-like, shape (n_queries,)
        Class of each query.
    D : array-like of shape (n_db, n_dims) or None
        Embedded database clips; may be None when ``distances`` is given.
    d_labels : array-like, shape (n_db,)
        Class of each database clip.
    distances : array-like of shape (n_queries, n_db), optional
        Precomputed query-to-database distances, used instead of the Euclidean distance of ``Q``
        and ``D`` (for methods with a query-dependent distance).

    Returns
    -------
    RetrievalScores
        Means and per-query values; queries with no relevant database clip are skipped.

    Examples
    --------
    >>> s = evaluate_retrieval([[0.0], [5.0]], ["a", "b"], [[0.1], [5.1], [0.2]], ["a", "b", "a"])
    >>> float(s.r_precision), float(s.map), float(s.nn1)
    (1.0, 1.0, 1.0)
    """
    q_labels = np.asarray(q_labels)
    d_labels = np.asarray(d_labels)
    dist = _distances(Q, D, distances)
    if dist.shape != (q_labels.shape[0], d_labels.shape[0]):
        raise ValueError(
            f"distances have shape {dist.shape}, but there are {q_labels.shape[0]} query labels "
            f"and {d_labels.shape[0]} database labels"
        )
    ranking = np.argsort(dist, axis=1, kind="stable")
    rel = relevance_matrix(ranking, q_labels, d_labels)
    return _from_per_query(
        r_precision(rel),
        average_precision(rel),
        nearest_neighbor_hits(rel),
        interpolated_pr(rel),
        rel.sum(axis=1),
    )


def evaluate_within_groups(
    Q: ArrayLike | None,
    q_labels: ArrayLike,
    q_groups: ArrayLike,
    D: ArrayLike | None,
    d_labels: ArrayLike,
    d_groups: ArrayLike,
    *,
    distances: ArrayLike | None = None,
) -> RetrievalScores:
    """Score every query against the part of the database in its own group only.

    With ``groups`` the source of each clip this is the within-source figure of METHOD.md sec 10.3:
    the skeleton or studio cannot help, only the motion can. Split the result by source with
    ``breakdown(scores, q_groups)``.

    Parameters
    ----------
    Q, D : array-like of shape (n_queries, n_dims) and (n_db, n_dims), or None
        Embedded queries and database clips (None when ``distances`` is given).
    q_labels, d_labels : array-like
        Classes of the queries (n_queries,) and database clips (n_db,).
    q_groups, d_groups : array-like
        Group (for example source) of the queries (n_queries,) and database clips (n_db,).
    distances : array-like of shape (n_queries, n_db), optional
        Precomputed distances; each query uses its group's columns.

    Returns
    -------
    RetrievalScores
        Per-query values in the order of the queries; ``N_q`` counts relevant clips of the query's
        group only.
    """
    q_labels, d_labels = np.asarray(q_labels), np.asarray(d_labels)
    q_groups, d_groups = np.asarray(q_groups), np.asarray(d_groups)
    dist = _distances(Q, D, distances)
    n_q = q_labels.shape[0]
    rp, ap, nn1 = (np.full(n_q, np.nan) for _ in range(3))
    pr = np.full((n_q, N_PR_POINTS), np.nan)
    n_rel = np.zeros(n_q, dtype=np.int64)
    for group in _sorted_unique(q_groups):
        qi = np.flatnonzero(q_groups == group)
        di = np.flatnonzero(d_groups == group)
        part = evaluate_retrieval(
            None, q_labels[qi], None, d_labels[di], distances=dist[np.ix_(qi, di)]
        )
        rp[qi], ap[qi], nn1[qi] = (
            part.query_r_precision,
            part.query_average_precision,
            part.query_nn1,
        )
        pr[qi], n_rel[qi] = part.query_pr, part.n_relevant
    return _from_per_query(rp, ap, nn1, pr, n_rel)


def breakdown(scores: RetrievalScores, keys: ArrayLike) -> dict[Hashable, RetrievalScores]:
    """Split scores by a key per query (class, source, labeled group...).

    Parameters
    ----------
    scores : RetrievalScores
        Scores of all queries.
    keys : array-like, shape (n_queries,)
        The group of each query.

    Returns
    -------
    dict
        Key -> scores of the queries with that key, keys in sorted order.
    """
    keys = np.asarray(keys)
    if keys.shape != (scores.n_queries,):
        raise ValueError(f"keys have shape {keys.shape}, expected ({scores.n_queries},)")
    return {_plain(k): scores.restrict(keys == k) for k in _sorted_unique(keys)}


def labeled_groups(q_labels: ArrayLike, labeled_classes: Iterable[Hashable]) -> NDArray[np.str_]:
    """Name each query's group: ``"labeled"`` or ``"unlabeled_only"``.

    Parameters
    ----------
    q_labels : array-like, shape (n_queries,)
        Class of each query.
    labeled_classes : iterable
        The classes some of whose training clips were labeled.

    Returns
    -------
    ndarray of str, shape (n_queries,)
        ``"labeled"`` where the query's class is in ``labeled_classes``, else ``"unlabeled_only"``.
    """
    q_labels = np.asarray(q_labels)
    mask = np.isin(q_labels, np.asarray(list(labeled_classes), dtype=q_labels.dtype))
    return np.where(mask, LABELED_GROUP, UNLABELED_ONLY_GROUP)


def summarize(groups: Mapping[Hashable, RetrievalScores]) -> dict[str, dict[str, object]]:
    """Return :meth:`RetrievalScores.summary` for every group, keys as strings (for JSON).

    Parameters
    ----------
    groups : mapping
        Group -> scores.

    Returns
    -------
    dict
        ``str(group)`` -> summary.
    """
    return {str(k): v.summary() for k, v in groups.items()}


def _distances(Q, D, distances) -> NDArray[np.float64]:
    if distances is not None:
        dist = np.asarray(distances, dtype=np.float64)
        if dist.ndim != 2:
            raise ValueError(f"distances must be 2-D (n_queries, n_db), got shape {dist.shape}")
    else:
        if Q is None or D is None:
            raise ValueError("give Q and D, or distances")
        Q = np.atleast_2d(np.asarray(Q, dtype=np.float64))
        D = np.atleast_2d(np.asarray(D, dtype=np.float64))
        if D.shape[0] == 0:
            return np.zeros((Q.shape[0], 0))
        if Q.shape[1] != D.shape[1]:
            raise ValueError(f"Q has {Q.shape[1]} dimensions but D has {D.shape[1]}")
        # Squared distances rank like distances; cdist works pair by pair, so identical database
        # rows get bit-identical distances and the tie rule (DB index) applies exactly.
        dist = cdist(Q, D, "sqeuclidean")
    if np.isnan(dist).any():
        raise ValueError("distances contain NaN; rankings would be arbitrary")
    return dist


def _relevance(relevant) -> tuple[NDArray[np.bool_], NDArray[np.int64]]:
    rel = np.asarray(relevant, dtype=bool)
    if rel.ndim != 2:
        raise ValueError(f"relevant must be 2-D (n_queries, n_db), got shape {rel.shape}")
    return rel, rel.sum(axis=1)


def _safe_divide(num, den) -> NDArray[np.float64]:
    num = np.asarray(num, dtype=np.float64)
    out = np.full(num.shape, np.nan)
    ok = den > 0
    out[ok] = num[ok] / den[ok]
    return out


def _from_per_query(rp, ap, nn1, pr, n_rel) -> RetrievalScores:
    scored = n_rel > 0
    if np.any(scored):
        means = [float(np.mean(v[scored])) for v in (rp, ap, nn1)]
        curve = pr[scored].mean(axis=0)
    else:
        means = [float("nan")] * 3
        curve = np.full(pr.shape[1] if pr.ndim == 2 else N_PR_POINTS, np.nan)
    return RetrievalScores(
        r_precision=means[0],
        map=means[1],
        nn1=means[2],
        pr_curve=curve,
        query_r_precision=rp,
        query_average_precision=ap,
        query_nn1=nn1,
        query_pr=pr,
        n_relevant=np.asarray(n_rel, dtype=np.int64),
    )


def _sorted_unique(values: NDArray) -> list:
    return sorted(set(values.tolist()), key=lambda v: (str(type(v)), v))


def _plain(value):
    return value.item() if isinstance(value, np.generic) else value
