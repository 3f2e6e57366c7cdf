"""Baselines of METHOD.md sec 11 and the scikit-learn peers, as estimators.

- B0 ``EuclideanMetric``: Euclidean on normalised VGPD; ``fit`` learns only the scale.
- B1 ``RelationalEuclidean``: Euclidean on the JP_d and LP_a blocks (the real-valued counterpart
  of Mueller-style relational features).
- B2 ``VJRDAdaptiveFeatureSelection``: VJRD (the JJ_d block) with "AFS-lite", a query-dependent
  weighted Euclidean distance; it is not one linear map, so it has its own ``pairwise_distances``
  and ``rank``.
- B3 and B4 are configurations of ``SemiSupervisedTraceRatio`` (see ``kinemetric.learn``).
- ``LabeledNCA`` and ``LabeledLDA`` wrap scikit-learn's ``NeighborhoodComponentsAnalysis`` and
  ``LinearDiscriminantAnalysis`` so they take the semi-supervised ``y`` (they use the labeled
  clips only) and the same normalisation.
"""

from __future__ import annotations

import numbers

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.decomposition import PCA
from sklearn.discriminant_analysis import LinearDiscriminantAnalysis
from sklearn.linear_model import Ridge
from sklearn.neighbors import NeighborhoodComponentsAnalysis
from sklearn.utils.validation import check_is_fitted, validate_data

from kinemetric.learn.base import (
    EXTRA_COMPONENTS,
    NORM_MODES,
    MahalanobisMixin,
    fit_feature_scale,
    split_labeled,
)

__all__ = [
    "JJ_D_BLOCK",
    "RELATIONAL_BLOCKS",
    "EuclideanMetric",
    "LabeledLDA",
    "LabeledNCA",
    "RelationalEuclidean",
    "VJRDAdaptiveFeatureSelection",
]

JJ_D_BLOCK = (45, 150)  # joint-joint distances: JRD, 105 values (METHOD.md 2.5)
RELATIONAL_BLOCKS = ((1248, 1368), (1368, 1638))  # JP_d and LP_a (METHOD.md 2.5)


def _check_norm(norm) -> None:
    if norm not in NORM_MODES:
        raise ValueError(f"norm={norm!r} must be one of {NORM_MODES}")


def _block_columns(blocks, n_features: int) -> np.ndarray:
    """Column indices of the half-open ``(start, stop)`` blocks, checked against ``n_features``."""
    columns = []
    for block in blocks:
        start, stop = block
        if not 0 <= start < stop <= n_features:
            raise ValueError(
                f"block {tuple(block)} does not fit n_features={n_features}: the GPD layout has "
                "1683 features (METHOD.md 2.5)"
            )
        columns.append(np.arange(start, stop))
    return np.concatenate(columns)


class _SelectionMetric(MahalanobisMixin, TransformerMixin, BaseEstimator):
    """Euclidean distance on normalised features of chosen columns (no learning besides scale)."""

    def _fit_selection(self, X, frame_sketches, frame_counts, blocks):
        _check_norm(self.norm)
        X = validate_data(self, X, dtype=np.float64)
        columns = np.arange(X.shape[1]) if blocks is None else _block_columns(blocks, X.shape[1])
        self.feature_scale_ = fit_feature_scale(X, self.norm, frame_sketches, frame_counts)
        self.columns_ = columns
        components = np.zeros((len(columns), X.shape[1]))
        components[np.arange(len(columns)), columns] = 1.0
        self.components_ = components  # (n_components, n_features): a selection matrix
        self.n_components_ = len(columns)
        return self

    def transform(self, X):
        """Select and scale the features (equal to ``(X * feature_scale_) @ components_.T``).

        Parameters
        ----------
        X : array-like of shape (n_clips, n_features)
            Raw VGPD.

        Returns
        -------
        Y : ndarray of shape (n_clips, n_components)
            Normalised values of the selected features.
        """
        X = self._check_input(X)
        return X[:, self.columns_] * self.feature_scale_[self.columns_]


class EuclideanMetric(_SelectionMetric):
    """B0: Euclidean distance on normalised VGPD.

    Parameters
    ----------
    norm : {"global_robust", "theoretical", "none"}, default="global_robust"
        Normalisation learned in ``fit`` (METHOD.md sec 3).

    Attributes
    ----------
    components_ : ndarray of shape (n_features, n_features)
        The identity.
    feature_scale_ : ndarray of shape (n_features,)
        ``x_norm = x_raw * feature_scale_``.
    n_components_ : int
    n_features_in_ : int

    Examples
    --------
    >>> import numpy as np
    >>> model = EuclideanMetric(norm="none").fit(np.eye(3))
    >>> float(model.pair_distance([[1.0, 0, 0]], [[0, 1.0, 0]])[0]) ** 2
    2.0000000000000004
    """

    def __init__(self, *, norm="global_robust"):
        self.norm = norm

    def fit(self, X, y=None, frame_sketches=None, frame_counts=None):
        """Learn the normalisation.

        Parameters
        ----------
        X : array-like of shape (n_clips, n_features)
            Raw VGPD of the training clips.
        y : ignored
            Accepted for a uniform API.
        frame_sketches : ndarray of shape (n_clips, n_levels, n_features), optional
        frame_counts : ndarray of shape (n_clips,), optional

        Returns
        -------
        self : EuclideanMetric
        """
        return self._fit_selection(X, frame_sketches, frame_counts, None)


class RelationalEuclidean(_SelectionMetric):
    """B1: Euclidean distance on the JP_d and LP_a blocks of normalised VGPD.

    Parameters
    ----------
    blocks : tuple of (start, stop), default=((1248, 1368), (1368, 1638))
        Half-open column ranges of the GPD layout (METHOD.md 2.5): JP_d and LP_a.
    norm : {"global_robust", "theoretical", "none"}, default="global_robust"

    Attributes
    ----------
    components_ : ndarray of shape (390, n_features)
        Selection matrix of the blocks' columns.
    feature_scale_ : ndarray of shape (n_features,)
    columns_ : ndarray of shape (n_components,)
    n_components_ : int
    n_features_in_ : int
    """

    def __init__(self, *, blocks=RELATIONAL_BLOCKS, norm="global_robust"):
        self.blocks = blocks
        self.norm = norm

    def fit(self, X, y=None, frame_sketches=None, frame_counts=None):
        """Learn the normalisation and fix the selected columns.

        Parameters
        ----------
        X : array-like of shape (n_clips, n_features)
            Raw VGPD of the training clips.
        y : ignored
        frame_sketches : ndarray of shape (n_clips, n_levels, n_features), optional
        frame_counts : ndarray of shape (n_clips,), optional

        Returns
        -------
        self : RelationalEuclidean
        """
        return self._fit_selection(X, frame_sketches, frame_counts, self.blocks)


class VJRDAdaptiveFeatureSelection(TransformerMixin, BaseEstimator):
    """B2: VJRD with AFS-lite, a query-dependent weighted Euclidean distance.

    ``transform`` gives the normalised VJRD vectors (the JJ_d block, 105 values); Euclidean
    distance on them is "VJRD + Euclidean". The AFS-lite distance of ``pairwise_distances`` and
    ``rank`` weighs each VJRD feature per query:

    1. per labeled class ``c``, Fisher scores of class ``c`` against the rest on the labeled
       clips, ``F_c = (mu_c - mu_rest)^2 / (var_c + var_rest)``, rescaled to mean 1;
    2. a ridge regression from VJRD to one-hot class indicators gives the query's class
       posterior ``p(q)`` (clipped at 0 and renormalised; uniform if all are 0);
    3. the query's weights are ``w(q) = sum_c p_c(q) F_c`` and the distance is
       ``sqrt(sum_k w_k(q) (q_k - x_k)^2)``.

    It is asymmetric (the weights come from the query) and not a single linear map. There is no
    relevance-feedback loop: [LS14] reports fully automatic runs.

    Parameters
    ----------
    block : tuple of (start, stop), default=(45, 150)
        The JJ_d columns of the GPD layout.
    alpha : float, default=1.0
        Ridge penalty of the posterior regression (on normalised VJRD).
    norm : {"global_robust", "theoretical", "none"}, default="global_robust"

    Attributes
    ----------
    feature_scale_ : ndarray of shape (n_features,)
    classes_ : ndarray of shape (n_classes,)
    class_weights_ : ndarray of shape (n_classes, n_block)
        Fisher-score weights per class (mean 1 per class).
    coef_ : ndarray of shape (n_classes, n_block)
        Ridge coefficients of the class posterior.
    intercept_ : ndarray of shape (n_classes,)
    n_features_in_ : int
    """

    def __init__(self, *, block=JJ_D_BLOCK, alpha=1.0, norm="global_robust"):
        self.block = block
        self.alpha = alpha
        self.norm = norm

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.required = True
        return tags

    def fit(self, X, y, frame_sketches=None, frame_counts=None):
        """Learn the normalisation, the class weights and the posterior regression.

        Parameters
        ----------
        X : array-like of shape (n_clips, n_features)
            Raw VGPD of the training clips.
        y : array-like of shape (n_clips,)
            Labels; ``-1`` or ``"-1"`` marks an unlabeled clip (not used).
        frame_sketches : ndarray of shape (n_clips, n_levels, n_features), optional
        frame_counts : ndarray of shape (n_clips,), optional

        Returns
        -------
        self : VJRDAdaptiveFeatureSelection
        """
        _check_norm(self.norm)
        if not (isinstance(self.alpha, numbers.Real) and self.alpha > 0):
            raise ValueError(f"alpha={self.alpha!r} must be > 0")
        X, y = validate_data(self, X, y, ensure_min_samples=2, dtype=np.float64)
        self.columns_ = _block_columns([self.block], X.shape[1])
        labeled, codes, classes = split_labeled(y)
        if len(classes) < 2:
            raise ValueError(f"y holds {len(classes)} labeled class(es); AFS-lite needs >= 2")
        self.feature_scale_ = fit_feature_scale(X, self.norm, frame_sketches, frame_counts)
        V = X[labeled][:, self.columns_] * self.feature_scale_[self.columns_]
        lab = codes[labeled]
        n_classes = len(classes)
        eps = 1e-12 * max(float(V.var(axis=0).max()), np.finfo(float).tiny)
        weights = np.ones((n_classes, V.shape[1]))
        for c in range(n_classes):
            inside, outside = V[lab == c], V[lab != c]
            num = (inside.mean(axis=0) - outside.mean(axis=0)) ** 2
            score = num / (inside.var(axis=0) + outside.var(axis=0) + eps)
            if score.sum() > 0:
                weights[c] = score * (len(score) / score.sum())
        indicators = np.eye(n_classes)[lab]  # (n_labeled, n_classes)
        regression = Ridge(alpha=self.alpha, fit_intercept=True).fit(V, indicators)
        self.class_weights_ = weights
        self.coef_ = regression.coef_
        self.intercept_ = regression.intercept_
        self.classes_ = classes
        return self

    def transform(self, X):
        """Normalised VJRD vectors.

        Parameters
        ----------
        X : array-like of shape (n_clips, n_features)
            Raw VGPD.

        Returns
        -------
        V : ndarray of shape (n_clips, n_block)
        """
        check_is_fitted(self, ["class_weights_"])
        X = validate_data(self, X, reset=False, dtype=np.float64)
        return X[:, self.columns_] * self.feature_scale_[self.columns_]

    def class_posterior(self, X):
        """Class posterior from the ridge regression, clipped at 0 and normalised.

        Parameters
        ----------
        X : array-like of shape (n_clips, n_features)
            Raw VGPD.

        Returns
        -------
        posterior : ndarray of shape (n_clips, n_classes)
            Rows sum to 1.
        """
        V = self.transform(X)
        scores = np.maximum(V @ self.coef_.T + self.intercept_, 0.0)
        total = scores.sum(axis=1, keepdims=True)
        uniform = np.full_like(scores, 1.0 / scores.shape[1])
        return np.where(total > 0, scores / np.where(total > 0, total, 1.0), uniform)

    def query_weights(self, Q):
        """Per-query feature weights ``w(q) = sum_c p_c(q) F_c``.

        Parameters
        ----------
        Q : array-like of shape (n_queries, n_features)
            Raw VGPD of the queries.

        Returns
        -------
        weights : ndarray of shape (n_queries, n_block)
        """
        return self.class_posterior(Q) @ self.class_weights_

    def pairwise_distances(self, Q, D):
        """AFS-lite distances from every query to every database clip.

        Parameters
        ----------
        Q : array-like of shape (n_queries, n_features)
            Raw VGPD of the queries (their weights are used).
        D : array-like of shape (n_db, n_features)
            Raw VGPD of the database clips.

        Returns
        -------
        distances : ndarray of shape (n_queries, n_db)
            ``sqrt(sum_k w_k(q) (q_k - x_k)^2)``.
        """
        VQ, VD = self.transform(Q), self.transform(D)
        weights = self.query_weights(Q)  # (n_queries, n_block)
        sq = (
            np.sum(weights * VQ**2, axis=1)[:, None]
            + weights @ (VD**2).T
            - 2.0 * (weights * VQ) @ VD.T
        )  # (n_queries, n_db)
        return np.sqrt(np.maximum(sq, 0.0))

    def rank(self, Q, D):
        """Database indices by increasing AFS-lite distance, ties broken by database index.

        Parameters
        ----------
        Q : array-like of shape (n_queries, n_features)
        D : array-like of shape (n_db, n_features)

        Returns
        -------
        order : ndarray of int of shape (n_queries, n_db)
        """
        return np.argsort(self.pairwise_distances(Q, D), axis=1, kind="stable")


def _labeled_normalised(estimator, X, y, frame_sketches, frame_counts):
    _check_norm(estimator.norm)
    X, y = validate_data(estimator, X, y, ensure_min_samples=2, dtype=np.float64)
    labeled, codes, classes = split_labeled(y)
    if len(classes) < 2:
        raise ValueError(f"y holds {len(classes)} labeled class(es); at least 2 are needed")
    scale = fit_feature_scale(X, estimator.norm, frame_sketches, frame_counts)
    return X[labeled] * scale, codes[labeled], classes, scale


def _check_positive_int(name, value, allow_none=True):
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name}={value!r} must be a positive integer" + " or None" * allow_none)


class LabeledNCA(MahalanobisMixin, TransformerMixin, BaseEstimator):
    """scikit-learn's NCA on the labeled clips, with the project's normalisation.

    Unlabeled clips (``-1``) are dropped. ``pca_components`` optionally reduces the labeled
    clips by PCA first (NCA's cost per iteration grows with ``n_features * n_components``); the
    stored ``components_`` is then the product of the two maps. PCA's centring is left out of
    ``transform``, which shifts every embedding by one constant vector and leaves distances as
    they are. At the trace ratio's default ``d' = N_L - 1 + 40`` a PCA of the labeled clips
    (at most ``N_L`` dimensions) cannot keep ``d'`` dimensions, so the comparison at the same
    ``d'`` runs without it; docs/BENCHMARKS.md ("## Training") has the measured cost at
    ``d = 1683``.

    Parameters
    ----------
    n_components : int or None, default=None
        ``None`` gives ``min(N_L - 1 + 40, n_inputs)`` (the trace ratio's default d'), where
        ``n_inputs`` is ``pca_components`` or ``n_features``.
    pca_components : int or None, default=None
        Dimensions of the PCA pre-reduction; ``None`` for none.
    max_iter : int, default=50
        L-BFGS iterations of NCA.
    tol : float, default=1e-5
    random_state : int or None, default=0
    norm : {"global_robust", "theoretical", "none"}, default="global_robust"

    Attributes
    ----------
    components_ : ndarray of shape (n_components, n_features)
    feature_scale_ : ndarray of shape (n_features,)
    n_components_ : int
    n_iter_ : int
    classes_ : ndarray of shape (n_classes,)
    n_features_in_ : int
    """

    def __init__(
        self,
        n_components=None,
        *,
        pca_components=None,
        max_iter=50,
        tol=1e-5,
        random_state=0,
        norm="global_robust",
    ):
        self.n_components = n_components
        self.pca_components = pca_components
        self.max_iter = max_iter
        self.tol = tol
        self.random_state = random_state
        self.norm = norm

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.required = True
        return tags

    def fit(self, X, y, frame_sketches=None, frame_counts=None):
        """Fit NCA on the labeled clips.

        Parameters
        ----------
        X : array-like of shape (n_clips, n_features)
            Raw VGPD of the training clips.
        y : array-like of shape (n_clips,)
            Labels; ``-1`` or ``"-1"`` marks an unlabeled clip (dropped).
        frame_sketches : ndarray of shape (n_clips, n_levels, n_features), optional
        frame_counts : ndarray of shape (n_clips,), optional

        Returns
        -------
        self : LabeledNCA
        """
        _check_positive_int("n_components", self.n_components)
        _check_positive_int("pca_components", self.pca_components)
        _check_positive_int("max_iter", self.max_iter, allow_none=False)
        XL, codes, classes, scale = _labeled_normalised(self, X, y, frame_sketches, frame_counts)
        n_features = XL.shape[1]
        pre = None
        if self.pca_components is not None:
            limit = min(XL.shape)
            if self.pca_components > limit:
                raise ValueError(
                    f"pca_components={self.pca_components} exceeds min(n_labeled, n_features)"
                    f"={limit}"
                )
            pre = PCA(n_components=self.pca_components, svd_solver="full").fit(XL)
            XL = pre.transform(XL)
        n_inputs = XL.shape[1]
        if self.n_components is None:
            n_components = min(len(codes) - 1 + EXTRA_COMPONENTS, n_inputs)
        elif self.n_components > n_inputs:
            raise ValueError(
                f"n_components={self.n_components} exceeds the NCA input dimension {n_inputs} "
                f"(n_features={n_features}, pca_components={self.pca_components})"
            )
        else:
            n_components = self.n_components
        nca = NeighborhoodComponentsAnalysis(
            n_components=n_components,
            max_iter=self.max_iter,
            tol=self.tol,
            random_state=self.random_state,
        ).fit(XL, codes)
        components = nca.components_
        if pre is not None:
            components = components @ pre.components_
        self.components_ = components  # (n_components, n_features)
        self.feature_scale_ = scale
        self.n_components_ = n_components
        self.n_iter_ = nca.n_iter_
        self.classes_ = classes
        return self


class LabeledLDA(MahalanobisMixin, TransformerMixin, BaseEstimator):
    """scikit-learn's LDA on the labeled clips, with the project's normalisation.

    Unlabeled clips (``-1``) are dropped. LDA has at most ``n_classes - 1`` directions, so at a
    larger ``d'`` it cannot be compared at the same dimension; ``n_components=None`` takes
    ``n_classes - 1``. ``transform`` leaves out LDA's centring (a constant shift).

    Parameters
    ----------
    n_components : int or None, default=None
        At most ``n_classes - 1``.
    solver : {"svd", "eigen"}, default="svd"
        Passed to ``LinearDiscriminantAnalysis``.
    shrinkage : None, "auto" or float, default=None
        Passed to ``LinearDiscriminantAnalysis`` (``"eigen"`` only).
    norm : {"global_robust", "theoretical", "none"}, default="global_robust"

    Attributes
    ----------
    components_ : ndarray of shape (n_components, n_features)
    feature_scale_ : ndarray of shape (n_features,)
    n_components_ : int
    classes_ : ndarray of shape (n_classes,)
    n_features_in_ : int
    """

    def __init__(self, n_components=None, *, solver="svd", shrinkage=None, norm="global_robust"):
        self.n_components = n_components
        self.solver = solver
        self.shrinkage = shrinkage
        self.norm = norm

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.required = True
        return tags

    def fit(self, X, y, frame_sketches=None, frame_counts=None):
        """Fit LDA on the labeled clips.

        Parameters
        ----------
        X : array-like of shape (n_clips, n_features)
            Raw VGPD of the training clips.
        y : array-like of shape (n_clips,)
            Labels; ``-1`` or ``"-1"`` marks an unlabeled clip (dropped).
        frame_sketches : ndarray of shape (n_clips, n_levels, n_features), optional
        frame_counts : ndarray of shape (n_clips,), optional

        Returns
        -------
        self : LabeledLDA
        """
        _check_positive_int("n_components", self.n_components)
        if self.solver not in ("svd", "eigen"):
            raise ValueError(f"solver={self.solver!r} must be 'svd' or 'eigen'")
        XL, codes, classes, scale = _labeled_normalised(self, X, y, frame_sketches, frame_counts)
        limit = min(len(classes) - 1, XL.shape[1])
        if self.n_components is None:
            n_components = limit
        elif self.n_components > limit:
            raise ValueError(
                f"n_components={self.n_components} exceeds min(n_classes - 1, n_features)"
                f"={limit} (n_classes={len(classes)}, n_features={XL.shape[1]})"
            )
        else:
            n_components = self.n_components
        lda = LinearDiscriminantAnalysis(
            n_components=n_components, solver=self.solver, shrinkage=self.shrinkage
        ).fit(XL, codes)
        self.components_ = lda.scalings_[:, :n_components].T.copy()  # may be fewer: rank
        self.feature_scale_ = scale
        self.n_components_ = self.components_.shape[0]
        self.classes_ = classes
        return self
