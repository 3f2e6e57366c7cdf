"""Help a person label a library: suggested labels with calibrated confidences, and a queue.

Everything here works on embedded clips (rows of ``Z``, Euclidean after the learned metric's
``transform``) and integer class codes, ``-1`` for an unlabeled clip (METHOD.md, "Label
suggestions").

- :func:`suggest_labels`: for each unlabeled clip, the class of a distance-weighted vote of its
  ``k`` nearest labeled clips, and a raw score: the distance margin between the nearest labeled
  clip of that class and of any other (:func:`propagate_labels`, label spreading, is the
  alternative measured against it);
- :class:`Calibration` / :func:`fit_calibration`: Platt scaling from raw score to the probability
  that the suggestion is right, fitted on dev-set seeds whose hidden labels are known
  (:data:`LEARNED_CALIBRATION`, :data:`EUCLIDEAN_CALIBRATION`; held-out folds of a library's own
  labels do not work under a learned metric, which was fitted on them: METHOD.md, "Label
  suggestions");
- :func:`labeling_priority`: which unlabeled clips a label would help most: uncertain (low
  calibrated confidence), in dense regions (many unlabeled neighbours would follow), of poorly
  covered classes, spread out within one batch.

Examples
--------
>>> Z = np.array([[0.0], [0.1], [0.2], [5.0], [5.1], [5.2]])
>>> codes = np.array([0, 0, -1, 1, 1, -1])
>>> s = suggest_labels(Z, codes, k=2)
>>> s.index.tolist(), s.code.tolist()
([2, 5], [0, 1])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "DEFAULT_K",
    "EUCLIDEAN_CALIBRATION",
    "LEARNED_CALIBRATION",
    "Calibration",
    "Suggestions",
    "fit_calibration",
    "knn",
    "labeling_priority",
    "propagate_labels",
    "suggest_labels",
]

DEFAULT_K = 5
"""Neighbours that vote (RESULTS.md, "Label suggestions": k = 1, 3, 5 tie, 10 loses)."""
_BLOCK_ROWS = 1024  # query rows per distance block: a block is 1024 x n_clips float32
_VOTE_ROWS = 256  # rows per block of the vote: 256 x n_labeled float32 stays in cache
_DENSITY_SAMPLE = 2000  # unlabeled clips the density is measured against, at most
_EPS = 1e-12
_SCORE_FLOOR = 1e-6  # raw scores are clipped to [floor, 1 - floor] before the logit


def knn(
    Q: ArrayLike, D: ArrayLike, k: int, *, exclude_self: bool = False
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """Find the ``k`` nearest rows of ``D`` to every row of ``Q`` (Euclidean, exact).

    Parameters
    ----------
    Q : array-like of shape (n_queries, n_components)
        Embedded query clips.
    D : array-like of shape (n_clips, n_components)
        Embedded database clips.
    k : int
        Neighbours per query; clipped to the database size.
    exclude_self : bool, default=False
        ``Q`` is ``D`` (same rows in the same order): a row is not its own neighbour.

    Returns
    -------
    index : ndarray of int, shape (n_queries, k)
        Rows of ``D``, nearest first (ties by row).
    distance : ndarray of shape (n_queries, k)
        Their Euclidean distances, in the units of the embedding.
    """
    Q = np.asarray(Q, dtype=np.float32)
    D = np.asarray(D, dtype=np.float32)
    n_db = D.shape[0] - (1 if exclude_self else 0)
    k = int(min(k, max(n_db, 0)))
    out_i = np.zeros((Q.shape[0], k), dtype=np.intp)
    out_d = np.zeros((Q.shape[0], k), dtype=np.float64)
    if k == 0 or Q.shape[0] == 0:
        return out_i, out_d
    d_sq = np.einsum("ij,ij->i", D, D)  # (n_clips,)
    for start in range(0, Q.shape[0], _BLOCK_ROWS):
        q = Q[start : start + _BLOCK_ROWS]
        dist = d_sq[None, :] - 2.0 * (q @ D.T) + np.einsum("ij,ij->i", q, q)[:, None]
        np.maximum(dist, 0.0, out=dist)  # (n_block, n_clips), squared
        if exclude_self:
            rows = np.arange(q.shape[0])
            dist[rows, start + rows] = np.inf
        part = np.argpartition(dist, k - 1, axis=1)[:, :k] if k < dist.shape[1] else None
        if part is None:
            part = np.tile(np.arange(dist.shape[1]), (q.shape[0], 1))
        part_d = np.take_along_axis(dist, part, axis=1)
        order = np.lexsort((part, part_d), axis=1)  # by distance, then by row
        out_i[start : start + q.shape[0]] = np.take_along_axis(part, order, axis=1)
        out_d[start : start + q.shape[0]] = np.sqrt(np.take_along_axis(part_d, order, axis=1))
    return out_i, out_d


@dataclass(frozen=True, eq=False)
class Suggestions:
    """Suggested classes of unlabeled clips.

    Attributes
    ----------
    index : ndarray of int, shape (n_unlabeled,)
        Rows of ``Z`` the suggestions are for (the clips with code ``-1``), increasing.
    code : ndarray of int, shape (n_unlabeled,)
        Suggested class code of each.
    score : ndarray of shape (n_unlabeled,)
        Raw score in [0, 1]: ``d_other / (d_same + d_other)``, ``d_same`` the distance to the
        nearest labeled clip of the suggested class and ``d_other`` to the nearest labeled clip
        of any other class (0.5: as close to another class; 1: nothing else near). Its Platt
        map (:class:`Calibration`) is the confidence.
    """

    index: NDArray[np.intp]
    code: NDArray[np.int64]
    score: NDArray[np.float64]


def _distances(q: NDArray[np.float32], D: NDArray[np.float32], d_sq: NDArray) -> NDArray:
    """Euclidean distances of a block of rows to ``D``, float32 (n_block, n_db)."""
    d = _sq_distances(q, D, d_sq)
    return np.sqrt(d, out=d)


def suggest_labels(
    Z: ArrayLike, codes: ArrayLike, *, k: int = DEFAULT_K, n_classes: int | None = None
) -> Suggestions:
    """Suggest a class for every unlabeled clip by a weighted vote of its labeled neighbours.

    Each labeled clip within the ``k``-th smallest distance (ties included) votes for its class
    with weight ``exp(-(d / m)^2 / 2)``, ``m`` the ``k``-th distance (so the weights do not
    depend on the scale of the embedding). The suggestion is the class with the most weight
    (ties: the lower code). The raw score is a distance margin (see :class:`Suggestions`): on
    the dev set it orders suggestions by rightness much better than the vote share, which is 1
    for most clips (RESULTS.md, "Label suggestions"). One pass over the unlabeled x labeled
    distances, in blocks: no sort, one partition per row.

    Parameters
    ----------
    Z : array-like of shape (n_clips, n_components)
        Embedded clips.
    codes : array-like of int, shape (n_clips,)
        Class code of each labeled clip, ``-1`` for an unlabeled one.
    k : int, default=5
        Labeled neighbours that vote.
    n_classes : int, optional
        Number of classes (default: the largest code + 1).

    Returns
    -------
    Suggestions
        Empty arrays when nothing is labeled or nothing is unlabeled.

    Raises
    ------
    ValueError
        For ``k < 1`` or mismatched lengths.
    """
    Z = np.asarray(Z)
    codes = np.asarray(codes, dtype=np.int64)
    if k < 1:
        raise ValueError(f"k={k} must be at least 1")
    if Z.ndim != 2 or Z.shape[0] != codes.shape[0]:
        raise ValueError(f"Z has shape {Z.shape} but codes has {codes.shape[0]} entries")
    n_classes = int(codes.max() + 1 if codes.size else 0) if n_classes is None else n_classes
    unlabeled = np.flatnonzero(codes < 0)
    labeled = np.flatnonzero(codes >= 0)
    if labeled.size == 0 or unlabeled.size == 0:
        return Suggestions(unlabeled[:0], codes[:0], np.zeros(0))
    labeled = labeled[np.argsort(codes[labeled], kind="stable")]  # columns grouped by class
    lab_codes = codes[labeled]
    present, starts = np.unique(lab_codes, return_index=True)  # classes with a label
    lab_class = np.searchsorted(present, lab_codes)  # (n_labeled,) position in `present`
    L = np.ascontiguousarray(Z[labeled], dtype=np.float32)
    l_sq = np.einsum("ij,ij->i", L, L)  # (n_labeled,)
    k = min(k, labeled.size)
    code = np.zeros(unlabeled.size, dtype=np.int64)
    score = np.zeros(unlabeled.size)
    for start in range(0, unlabeled.size, _VOTE_ROWS):
        q = np.ascontiguousarray(Z[unlabeled[start : start + _VOTE_ROWS]], dtype=np.float32)
        d2 = _sq_distances(q, L, l_sq)  # (n_block, n_labeled), squared
        kth = np.partition(d2, k - 1, axis=1)[:, k - 1 : k]  # (n_block, 1)
        rows, cols = np.nonzero(d2 <= kth)  # the k nearest of each row, ties included
        w = np.exp(-0.5 * d2[rows, cols] / (kth[rows, 0] + _EPS))  # exp(-(d / d_k)^2 / 2)
        votes = np.bincount(
            rows * present.size + lab_class[cols], weights=w, minlength=q.shape[0] * present.size
        ).reshape(q.shape[0], present.size)
        win = np.argmax(votes, axis=1)
        cmin = np.sqrt(np.minimum.reduceat(d2, starts, axis=1).astype(np.float64))  # per class
        block = slice(start, start + q.shape[0])
        code[block] = present[win]
        score[block] = _margin(cmin, win)
    return Suggestions(unlabeled, code, score)


def _sq_distances(q: NDArray[np.float32], D: NDArray[np.float32], d_sq: NDArray) -> NDArray:
    """Squared Euclidean distances of a block of rows to ``D``, float32 (n_block, n_db)."""
    d = q @ D.T
    d *= -2.0
    d += d_sq[None, :]
    d += np.einsum("ij,ij->i", q, q)[:, None]
    return np.maximum(d, 0.0, out=d)


def _margin(cmin: NDArray[np.float64], win: NDArray[np.intp]) -> NDArray[np.float64]:
    """``d_other / (d_same + d_other)`` per row of class-nearest distances (n, n_present)."""
    rows = np.arange(cmin.shape[0])
    d_same = cmin[rows, win]
    other = cmin.copy()
    other[rows, win] = np.inf
    d_other = other.min(axis=1) if other.shape[1] > 1 else np.full(rows.size, np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        m = d_other / (d_same + d_other)
    m[np.isinf(d_other)] = 1.0  # one labeled class only: nothing to confuse it with
    m[~np.isfinite(m)] = 0.5  # both at distance 0
    return m


def propagate_labels(
    Z: ArrayLike,
    codes: ArrayLike,
    *,
    k: int = 10,
    alpha: float = 0.9,
    n_iter: int = 30,
    n_classes: int | None = None,
) -> Suggestions:
    """Suggest classes by label spreading over the k-NN graph of every clip (Zhou et al. 2004).

    The graph links each clip to its ``k`` nearest clips with weight ``exp(-(d / m)^2 / 2)``
    (``m``: the median neighbour distance), symmetrised; ``F <- alpha S F + (1 - alpha) Y`` is
    iterated ``n_iter`` times with ``S = D^-1/2 W D^-1/2`` and ``Y`` the one-hot labels.

    Parameters
    ----------
    Z : array-like of shape (n_clips, n_components)
        Embedded clips.
    codes : array-like of int, shape (n_clips,)
        Class codes, ``-1`` for unlabeled.
    k : int, default=10
        Graph neighbours.
    alpha : float, default=0.9
        How far labels spread (0: not at all).
    n_iter : int, default=30
        Iterations.
    n_classes : int, optional
        Number of classes (default: the largest code + 1).

    Returns
    -------
    Suggestions
        As :func:`suggest_labels`, but ``score`` is the winning class's share of ``F``.
    """
    from scipy import sparse

    Z = np.asarray(Z, dtype=np.float64)
    codes = np.asarray(codes, dtype=np.int64)
    n_classes = int(codes.max() + 1 if codes.size else 0) if n_classes is None else n_classes
    unlabeled = np.flatnonzero(codes < 0)
    if unlabeled.size == 0 or not np.any(codes >= 0):
        return suggest_labels(Z, codes, n_classes=n_classes)
    nn, dist = knn(Z, Z, k, exclude_self=True)
    m = float(np.median(dist)) + _EPS
    rows = np.repeat(np.arange(Z.shape[0]), nn.shape[1])
    W = sparse.csr_matrix(
        (np.exp(-((dist.ravel() / m) ** 2) / 2.0), (rows, nn.ravel())),
        shape=(Z.shape[0], Z.shape[0]),
    )
    W = W.maximum(W.T)
    deg = np.asarray(W.sum(axis=1)).ravel()
    inv = 1.0 / np.sqrt(np.where(deg > 0, deg, 1.0))
    S = sparse.diags(inv) @ W @ sparse.diags(inv)
    Y = np.zeros((Z.shape[0], n_classes))
    lab = np.flatnonzero(codes >= 0)
    Y[lab, codes[lab]] = 1.0
    F = Y.copy()
    for _ in range(n_iter):
        F = alpha * (S @ F) + (1.0 - alpha) * Y
    proba = F[unlabeled]
    total = proba.sum(axis=1, keepdims=True)
    proba = np.where(total > 0, proba / np.where(total > 0, total, 1.0), 1.0 / max(n_classes, 1))
    code = np.argmax(proba, axis=1).astype(np.int64)
    return Suggestions(unlabeled, code, proba[np.arange(code.size), code])


@dataclass(frozen=True)
class Calibration:
    """Platt scaling of the raw score: ``p = 1 / (1 + exp(-(a logit(score) + b)))``.

    Attributes
    ----------
    a, b : float
        Slope and intercept on the logit of the raw score.
    n_fitted : int
        Suggestions it was fitted on (0: the defaults of no evidence, ``a = 1, b = 0``).
    """

    a: float = 1.0
    b: float = 0.0
    n_fitted: int = 0

    def __call__(self, score: ArrayLike) -> NDArray[np.float64]:
        """Map raw scores to calibrated confidences in (0, 1).

        Parameters
        ----------
        score : array-like of shape (n,)
            Raw scores of :func:`suggest_labels`.

        Returns
        -------
        ndarray of shape (n,)
        """
        z = self.a * _logit(np.asarray(score, dtype=np.float64)) + self.b
        return 1.0 / (1.0 + np.exp(-z))


LEARNED_CALIBRATION = Calibration(a=5.018, b=0.734, n_fitted=594)
"""Platt constants under an active learned model (``python -m bench.suggestions
--fit-calibration --seeds 0 1 2 3 4 5``; RESULTS.md, "Label suggestions")."""
EUCLIDEAN_CALIBRATION = Calibration(a=3.944, b=0.676, n_fitted=594)
"""Platt constants without a model (Euclidean metric), fitted the same way."""


def _logit(p: NDArray[np.float64]) -> NDArray[np.float64]:
    p = np.clip(p, _SCORE_FLOOR, 1.0 - _SCORE_FLOOR)
    return np.log(p) - np.log1p(-p)


def fit_calibration(score: ArrayLike, right: ArrayLike, *, ridge: float = 1e-3) -> Calibration:
    """Fit Platt scaling of raw scores to whether the suggestions were right.

    Parameters
    ----------
    score : array-like of shape (n,)
        Raw scores of :func:`suggest_labels` on clips whose true class is known to the caller.
    right : array-like of bool, shape (n,)
        Whether each suggestion was right.
    ridge : float, default=1e-3
        L2 penalty on ``a`` and ``b`` (keeps the fit finite when every suggestion is right).

    Returns
    -------
    Calibration
        Fitted by Newton's method on the penalised log-likelihood.
    """
    x = _logit(np.asarray(score, dtype=np.float64).reshape(-1))
    t = np.asarray(right, dtype=np.float64).reshape(-1)
    if x.size == 0:
        return Calibration()
    A = np.column_stack([x, np.ones_like(x)])  # (n, 2)
    w = np.array([1.0, 0.0])
    for _ in range(100):
        p = 1.0 / (1.0 + np.exp(-(A @ w)))
        grad = A.T @ (p - t) + ridge * x.size * w
        hess = (A * (p * (1 - p))[:, None]).T @ A + ridge * x.size * np.eye(2)
        step = np.linalg.solve(hess, grad)
        w -= step
        if np.max(np.abs(step)) < 1e-10:
            break
    return Calibration(float(w[0]), float(w[1]), int(x.size))


def labeling_priority(
    Z: ArrayLike,
    codes: ArrayLike,
    confidence: ArrayLike,
    suggested: ArrayLike,
    *,
    n: int,
    k: int = 10,
    coverage_weight: float = 1.0,
) -> NDArray[np.intp]:
    """Choose the ``n`` unlabeled clips whose labels would help most, best first.

    Each unlabeled clip ``i`` gets ``(1 - c_i) * rho_i * (1 + w / (1 + n_s))``: ``c_i`` its
    calibrated confidence (uncertain clips first), ``rho_i`` its density (the mean Gaussian
    similarity to its ``k`` nearest unlabeled clips, ``exp(-(d / m)^2 / 2)`` with ``m`` the
    median neighbour distance of the library: a clip in a crowd carries its neighbours' labels
    with it; beyond 2,000 unlabeled clips the neighbours are looked for among 2,000 of them,
    evenly spread, so the cost grows linearly), and ``n_s`` the labeled clips of its suggested
    class (``w = coverage_weight``: a thinly labeled class comes first). The batch is then chosen
    greedily: after each pick the score of the pick's ``k`` nearest unlabeled neighbours is
    halved, so one batch does not spend ten labels on one crowd.

    Parameters
    ----------
    Z : array-like of shape (n_clips, n_components)
        Embedded clips.
    codes : array-like of int, shape (n_clips,)
        Class codes, ``-1`` for unlabeled.
    confidence : array-like of shape (n_unlabeled,)
        Calibrated confidence of each unlabeled clip's suggestion, in the order of the unlabeled
        rows of ``codes`` (increasing row); for a library without labels pass zeros.
    suggested : array-like of int, shape (n_unlabeled,)
        Suggested class code of each unlabeled clip (any value when ``confidence`` is zero).
    n : int
        How many to choose.
    k : int, default=10
        Unlabeled neighbours that define the density and the batch penalty.
    coverage_weight : float, default=1.0
        Weight ``w`` of the class-coverage term (0 turns it off).

    Returns
    -------
    ndarray of int, shape (min(n, n_unlabeled),)
        Rows of ``Z``, the best first.
    """
    Z = np.asarray(Z)
    codes = np.asarray(codes, dtype=np.int64)
    unlabeled = np.flatnonzero(codes < 0)
    conf = np.asarray(confidence, dtype=np.float64).reshape(-1)
    sugg = np.asarray(suggested, dtype=np.int64).reshape(-1)
    if conf.size != unlabeled.size or sugg.size != unlabeled.size:
        raise ValueError(
            f"confidence ({conf.size}) and suggested ({sugg.size}) need one entry per unlabeled "
            f"clip ({unlabeled.size})"
        )
    n = int(min(max(n, 0), unlabeled.size))
    if n == 0:
        return unlabeled[:0]
    U = np.ascontiguousarray(Z[unlabeled], dtype=np.float32)
    u_sq = np.einsum("ij,ij->i", U, U)  # (n_unlabeled,)
    k = int(min(k, unlabeled.size - 1))
    density = np.ones(unlabeled.size)
    # the density is measured against at most _DENSITY_SAMPLE unlabeled clips, evenly spread
    sample = np.unique(np.linspace(0, unlabeled.size - 1, _DENSITY_SAMPLE).astype(np.intp))
    sample = sample if sample.size < unlabeled.size else np.arange(unlabeled.size)
    k_density = int(min(k, sample.size - 1))
    if k_density > 0:
        S, s_sq = U[sample], u_sq[sample]
        near = np.empty((unlabeled.size, k_density))  # distances to the nearest other clips
        for start in range(0, unlabeled.size, _BLOCK_ROWS):
            d = _distances(U[start : start + _BLOCK_ROWS], S, s_sq)  # (n_block, n_sample)
            rows, cols = np.nonzero(
                sample[None, :] == np.arange(start, start + d.shape[0])[:, None]
            )
            d[rows, cols] = np.inf  # not its own neighbour
            near[start : start + d.shape[0]] = np.partition(d, k_density - 1, axis=1)[:, :k_density]
        m = float(np.median(near)) + _EPS
        density = np.exp(-0.5 * (near / m) ** 2).mean(axis=1)
    per_class = np.bincount(codes[codes >= 0], minlength=int(max(sugg.max(initial=0), 0)) + 1)
    n_same = per_class[np.clip(sugg, 0, per_class.size - 1)]
    score = (1.0 - np.clip(conf, 0.0, 1.0) + _EPS) * density
    score = score * (1.0 + coverage_weight / (1.0 + n_same))
    chosen: list[int] = []
    for _ in range(n):
        best = int(np.argmax(score))
        chosen.append(best)
        score[best] = -np.inf
        if k > 0:  # halve the score of the pick's k nearest unlabeled clips
            d = _distances(U[best : best + 1], U, u_sq)[0]
            d[best] = np.inf
            score[np.argpartition(d, k - 1)[:k]] *= 0.5
    return unlabeled[np.asarray(chosen, dtype=np.intp)]
