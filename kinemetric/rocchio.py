"""Query by several examples: the Rocchio combination of embedded clips (METHOD.md sec 9.3).

"More like these" turns one or more positive examples, and optionally negative ones, into one
query vector in the space the distance is Euclidean in (the learned embedding ``y = W^T x`` or the
scaled descriptor vectors):

``q = mean(positives) + w * (mean(positives) - mean(negatives))``

that is ``(1 + w) mean(P) - w mean(N)``: the mean of the positives, minus a weighted mean of the
negatives, with weights that sum to 1. The ranking is by Euclidean distance, which does not
depend on where the origin of the space is, so the query must not either: an affine combination
moves with the clips when the space is translated, whereas the textbook ``mean(P) - w mean(N)``
would also pull the query towards the (arbitrary) origin by ``w mean(N)``. With ``w = 0`` or no
negatives the query is the centroid of the positives; one positive alone is that clip's vector
exactly.

Examples
--------
>>> import numpy as np
>>> combine_examples(np.array([[1.0, 0.0], [3.0, 2.0]]))
array([2., 1.])
>>> combine_examples(np.array([[2.0, 0.0]]), np.array([[0.0, 0.0]]), negative_weight=0.5)
array([3., 0.])
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["DEFAULT_NEGATIVE_WEIGHT", "combine_examples"]

DEFAULT_NEGATIVE_WEIGHT = 0.25
"""Default ``w``: chosen on the dev set by ``python -m bench.more_like_these`` (RESULTS.md)."""


def combine_examples(
    positives: ArrayLike,
    negatives: ArrayLike | None = None,
    *,
    negative_weight: float = DEFAULT_NEGATIVE_WEIGHT,
) -> NDArray[np.float64]:
    """Combine embedded example clips into one query vector (Rocchio, affine form).

    Parameters
    ----------
    positives : array-like of shape (n_positive, dim)
        Embedded clips the results should resemble (at least one).
    negatives : array-like of shape (n_negative, dim), optional
        Embedded clips the results should not resemble; None or no rows: none.
    negative_weight : float, default=DEFAULT_NEGATIVE_WEIGHT
        ``w >= 0``, how far the query moves from the centroid of the positives away from that
        of the negatives, in units of the distance between the two centroids.

    Returns
    -------
    ndarray of shape (dim,)
        ``(1 + w) mean(positives) - w mean(negatives)`` in float64 (``mean(positives)`` without
        negatives; the positive itself, bit for bit, when it is the only example).

    Raises
    ------
    ValueError
        When there is no positive, the arrays are not 2-D of one width, ``negative_weight`` is
        negative or not finite, or an example is not finite.
    """
    pos = np.asarray(positives, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[0] == 0:
        raise ValueError(f"positives must have shape (n_positive >= 1, dim), got {pos.shape}")
    if not np.isfinite(negative_weight) or negative_weight < 0:
        raise ValueError(f"negative_weight={negative_weight} must be a finite number >= 0")
    neg = None
    if negatives is not None:
        neg = np.asarray(negatives, dtype=np.float64)
        if neg.size == 0:
            neg = None
        elif neg.ndim != 2 or neg.shape[1] != pos.shape[1]:
            raise ValueError(
                f"negatives must have shape (n_negative, {pos.shape[1]}), got {neg.shape}"
            )
    if not np.isfinite(pos).all() or (neg is not None and not np.isfinite(neg).all()):
        raise ValueError("every example must be finite")
    centroid = pos[0].copy() if pos.shape[0] == 1 else pos.mean(axis=0)  # (dim,)
    if neg is None or negative_weight == 0:
        return centroid
    return centroid + negative_weight * (centroid - neg.mean(axis=0))
