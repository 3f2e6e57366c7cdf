"""Shared pieces of the metric learners: the Mahalanobis mixin, labels, and normalisation.

Every learner stores two plain arrays, which are the whole model (ARCHITECTURE.md, "Learners"):
``components_`` of shape (n_components, n_features), which is ``W'``, and ``feature_scale_`` of
shape (n_features,), the per-feature normalisation of METHOD.md sec 3. A raw VGPD vector ``x`` is
embedded as ``(x * feature_scale_) @ components_.T`` and the learned distance is Euclidean there,
which is the Mahalanobis distance with ``M = W W'`` on normalised features (METHOD.md sec 9).
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np
from sklearn.utils.validation import check_is_fitted, validate_data

from kinemetric.features.normalize import NORM_MODES, fit_scale

__all__ = [
    "EXTRA_COMPONENTS",
    "NORM_MODES",
    "MahalanobisMixin",
    "fit_feature_scale",
    "split_labeled",
]

log = logging.getLogger(__name__)

EXTRA_COMPONENTS = 40
"""Components past ``N_L - 1`` in a learner's default ``d'`` (METHOD.md 7.5, ``N_L`` labeled
clips): the trace ratio's ``min(N_L - 1 + 40, r // 2)``, capped (docs/RESULTS.md), and NCA's
``min(N_L - 1 + 40, n_inputs)``."""
UNLABELED = -1  # the label of an unlabeled clip; the string "-1" is accepted too


def split_labeled(y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Separate labeled from unlabeled clips and encode the labels.

    Parameters
    ----------
    y : array-like of shape (n_clips,)
        Class labels, integers or strings; ``-1`` (or the string ``"-1"``) marks an unlabeled
        clip.

    Returns
    -------
    labeled : ndarray of bool of shape (n_clips,)
        Whether each clip carries a class label.
    codes : ndarray of int of shape (n_clips,)
        Index of the clip's class in ``classes``, or -1 for unlabeled clips.
    classes : ndarray of shape (n_classes,)
        The distinct labels of the labeled clips, sorted.

    Examples
    --------
    >>> labeled, codes, classes = split_labeled(["walk", "-1", "run", "walk"])
    >>> labeled.tolist(), codes.tolist(), classes.tolist()
    ([True, False, True, True], [1, -1, 0, 1], ['run', 'walk'])
    """
    y = np.asarray(y)
    if y.ndim != 1:
        raise ValueError(f"y must be 1-dimensional, got shape {y.shape}")
    if y.dtype.kind in "iuf":
        labeled = y != UNLABELED
    else:
        labeled = np.array([str(v) != str(UNLABELED) for v in y], dtype=bool)
    classes, inverse = np.unique(y[labeled], return_inverse=True)
    codes = np.full(y.shape[0], -1, dtype=np.int64)
    codes[labeled] = inverse
    return labeled, codes, classes


def fit_feature_scale(
    X: np.ndarray,
    norm: str,
    frame_sketches: np.ndarray | None,
    frame_counts: np.ndarray | None,
) -> np.ndarray:
    """Learn the per-feature scale that maps raw VGPD to normalised VGPD (METHOD.md sec 3).

    Parameters
    ----------
    X : ndarray of shape (n_clips, n_features)
        Raw VGPD of the training clips (only its shape is used).
    norm : {"global_robust", "theoretical", "none"}
        ``"none"`` gives a scale of ones. The other modes call
        ``kinemetric.features.normalize.fit_scale(frame_sketches, frame_counts, norm)`` on the
        training clips' per-frame quantile sketches. Without sketches, ``"global_robust"`` treats
        ``X`` as already normalised (scale of ones) and logs that it did, and ``"theoretical"``
        (data-free) uses its fixed scale.
    frame_sketches : ndarray of shape (n_clips, n_levels, n_features) or None
        Per-clip quantile sketches of the raw GPD.
    frame_counts : ndarray of shape (n_clips,) or None
        Frames behind each sketch (its weight in the merged percentiles).

    Returns
    -------
    scale : ndarray of shape (n_features,)
        Multiply raw VGPD by it: ``x_norm = x_raw * scale``.
    """
    n_clips, n_features = X.shape
    if norm not in NORM_MODES:
        raise ValueError(f"norm={norm!r} must be one of {NORM_MODES}")
    if norm == "none":
        return np.ones(n_features)
    if frame_sketches is None:
        if norm == "global_robust":
            log.info("norm='global_robust' without frame_sketches: X is taken as normalised")
            return np.ones(n_features)
        return _checked_scale(fit_scale(None, None, norm), n_features)
    sketches = np.asarray(frame_sketches)
    if sketches.ndim != 3 or sketches.shape[0] != n_clips or sketches.shape[2] != n_features:
        raise ValueError(
            f"frame_sketches has shape {sketches.shape}, expected "
            f"(n_clips={n_clips}, n_levels, n_features={n_features})"
        )
    if frame_counts is None:
        raise ValueError("frame_sketches given without frame_counts")
    counts = np.asarray(frame_counts)
    if counts.shape != (n_clips,):
        raise ValueError(f"frame_counts has shape {counts.shape}, expected ({n_clips},)")
    return _checked_scale(fit_scale(sketches, counts, norm), n_features)


def _checked_scale(fitted, n_features: int) -> np.ndarray:
    scale = np.asarray(fitted[0], dtype=np.float64)
    if scale.shape != (n_features,) or not np.all(np.isfinite(scale)):
        raise ValueError(
            f"the normalisation scale has shape {scale.shape} or non-finite values; "
            f"expected ({n_features},) finite values"
        )
    return scale


def report(progress: Callable[[float, str], None] | None, fraction: float, message: str) -> None:
    """Log a step and pass it to the ``progress`` callback when there is one."""
    log.debug("%.0f%% %s", 100 * fraction, message)
    if progress is not None:
        progress(float(min(max(fraction, 0.0), 1.0)), message)


class MahalanobisMixin:
    """Embedding and distances derived from ``components_`` and ``feature_scale_``.

    A learner that sets ``components_`` (n_components, n_features) and ``feature_scale_``
    (n_features,) in ``fit`` gets ``transform``, ``pair_distance``, ``pairwise_distances``,
    ``score_pairs`` and ``get_mahalanobis_matrix``. All methods take **raw** VGPD; the scale is
    applied inside.
    """

    def _check_input(self, X) -> np.ndarray:
        check_is_fitted(self, ["components_", "feature_scale_"])
        return validate_data(self, X, reset=False, dtype=np.float64)

    def transform(self, X):
        """Embed clips: ``(X * feature_scale_) @ components_.T``.

        Parameters
        ----------
        X : array-like of shape (n_clips, n_features)
            Raw VGPD.

        Returns
        -------
        Y : ndarray of shape (n_clips, n_components)
            Embedded clips; Euclidean distance here is the learned distance.
        """
        X = self._check_input(X)
        return (X * self.feature_scale_) @ self.components_.T

    def _embed_checked(self, X) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64)
        if X.ndim == 1:
            X = X[None, :]
        return self.transform(X)

    def pair_distance(self, X1, X2):
        """Learned distance between paired clips, row by row.

        Parameters
        ----------
        X1, X2 : array-like of shape (n_pairs, n_features)
            Raw VGPD; row ``i`` of ``X1`` is paired with row ``i`` of ``X2``.

        Returns
        -------
        distances : ndarray of shape (n_pairs,)
            ``sqrt((x1 - x2)' M (x1 - x2))`` with ``M`` from ``get_mahalanobis_matrix`` applied
            to normalised features.
        """
        Y1, Y2 = self._embed_checked(X1), self._embed_checked(X2)
        if Y1.shape != Y2.shape:
            raise ValueError(f"X1 and X2 must pair up row by row, got {Y1.shape} and {Y2.shape}")
        return np.linalg.norm(Y1 - Y2, axis=1)

    def score_pairs(self, pairs):
        """Learned distance of each pair, in metric-learn's ``score_pairs`` layout.

        Parameters
        ----------
        pairs : array-like of shape (n_pairs, 2, n_features)
            Raw VGPD pairs.

        Returns
        -------
        distances : ndarray of shape (n_pairs,)
        """
        pairs = np.asarray(pairs, dtype=np.float64)
        if pairs.ndim != 3 or pairs.shape[1] != 2:
            raise ValueError(f"pairs must have shape (n_pairs, 2, n_features), got {pairs.shape}")
        return self.pair_distance(pairs[:, 0], pairs[:, 1])

    def pairwise_distances(self, Q, D):
        """Learned distances between every query and every database clip.

        Parameters
        ----------
        Q : array-like of shape (n_queries, n_features)
            Raw VGPD of the queries.
        D : array-like of shape (n_db, n_features)
            Raw VGPD of the database clips.

        Returns
        -------
        distances : ndarray of shape (n_queries, n_db)
        """
        YQ, YD = self._embed_checked(Q), self._embed_checked(D)
        sq = (
            np.sum(YQ**2, axis=1)[:, None] + np.sum(YD**2, axis=1)[None, :] - 2.0 * YQ @ YD.T
        )  # (n_queries, n_db)
        return np.sqrt(np.maximum(sq, 0.0))

    def get_mahalanobis_matrix(self):
        """Return the learned metric ``M = W W'`` on **normalised** features.

        ``W = components_.T`` of shape (n_features, n_components). For raw VGPD the metric is
        ``diag(feature_scale_) M diag(feature_scale_)``.

        Returns
        -------
        M : ndarray of shape (n_features, n_features)
            Symmetric positive semi-definite, rank at most ``n_components``.
        """
        check_is_fitted(self, ["components_", "feature_scale_"])
        return self.components_.T @ self.components_
