"""The semi-supervised trace-ratio metric learner of [LS14] (METHOD.md secs 5-7).

:class:`SemiSupervisedTraceRatio` is the estimator: it normalises the training clips, reduces them
to their span, builds ``A`` and ``B`` from the terms of :mod:`kinemetric.learn.terms` and solves
the trace-ratio problem with :func:`kinemetric.learn.solver.trace_ratio`. The solver's and the
terms' public names are importable from here too (``from kinemetric.learn.trace_ratio import
SharedTerms, trace_ratio``), where they lived before the split.
"""

from __future__ import annotations

import logging
import numbers
import time
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.utils import check_random_state
from sklearn.utils.validation import validate_data

from kinemetric.learn.base import (
    EXTRA_COMPONENTS,
    NORM_MODES,
    MahalanobisMixin,
    fit_feature_scale,
    report,
    split_labeled,
)
from kinemetric.learn.reconstruction import group_lasso_codes, sparse_codes
from kinemetric.learn.solver import INITS, TraceRatioResult, add_ridge, reduce_to_span, trace_ratio
from kinemetric.learn.terms import (
    AUGMENT_TERMS,
    AugmentedSamples,
    FeedbackPairs,
    ResidualTerm,
    SharedTerms,
    augmented_pair_scatters,
    link_scatter,
    pair_scatters,
    residual_term,
    span_coordinates,
)

__all__ = [
    "FEEDBACK_WEIGHT",
    "PARAM_CHOICES",
    "SemiSupervisedTraceRatio",
    "SharedTerms",
    "TraceRatioResult",
    "add_ridge",
    "reduce_to_span",
    "trace_ratio",
]

log = logging.getLogger(__name__)

FEEDBACK_WEIGHT = 10.0
"""Default ``feedback_weight``: one feedback pair counts as this many labeled pairs."""

_TERM_SCALINGS = ("mean", "sum")
_SR_DICTIONARIES = ("unlabeled", "all")

PARAM_CHOICES: Mapping[str, tuple[str, ...]] = MappingProxyType(
    {
        "residuals": ("debiased", "paper"),
        "term_scaling": _TERM_SCALINGS,
        "norm": NORM_MODES,
        "sr_dictionary": _SR_DICTIONARIES,
        "init": INITS,
    }
)
"""The string parameters of :class:`SemiSupervisedTraceRatio` and the values each accepts (the
service types its retrain params from this)."""


class SemiSupervisedTraceRatio(MahalanobisMixin, TransformerMixin, BaseEstimator):
    """Semi-supervised trace-ratio metric on VGPD vectors ([LS14], METHOD.md secs 5-7).

    Learns ``W`` (n_features x n_components, ``W'W = I``) maximising ``tr(W'AW) / tr(W'BW)``,
    where ``A`` is the mean different-class pair scatter of the labeled clips and ``B`` the
    weighted sum of the mean same-class pair scatter, the group-lasso residual scatter of the
    labeled classes rebuilt from unlabeled clips, and the sparse-coding residual scatter of the
    unlabeled clips rebuilt from each other, plus a ridge. Everything is computed in the span of
    the training clips (thin SVD of the uncentred data), so no d x d matrix is formed.

    Parameters
    ----------
    n_components : int or None, default=None
        ``d'``. ``None`` gives ``min(N_L - 1 + 40, r // 2)`` with ``N_L`` the labeled clips and
        ``r`` the rank of the training data; an explicit value must be below ``r``. METHOD.md 7.5
        caps the default at ``r - 1``; the tighter cap keeps the metric from degenerating into a
        rotation of the Euclidean one when most training clips are labeled (then
        ``N_L - 1 + 40 >= r``): on the dev set it is worth +0.12 R-precision with every training
        clip labeled and changes nothing (+0.001) under the paper's split (docs/RESULTS.md).
    beta_s : float, default=1.0
        Weight of the same-class pair scatter in ``B``.
    beta_g : float, default=0.03
        Weight of the group-lasso residual scatter. ``0`` skips the group lasso.
    beta_sr : float, default=0.1
        Weight of the sparse-coding residual scatter. ``0`` skips the sparse coding.
        ``beta_g = beta_sr = 0`` is the supervised-only baseline B3.
    rho_g, rho_s : float, default=0.1
        Group-lasso and sparse-coding penalties as fractions of ``alpha_max`` (per class and per
        target).
    ridge : float, default=1e-2
        ``gamma``: ``mu = gamma * tr(B~) / r`` is added to the reduced ``B~``.
    residuals : {"debiased", "paper"}, default="debiased"
        Residuals of the least-squares refit on the selected atoms, or of the shrunk lasso
        solution as the paper writes it.
    term_scaling : {"mean", "sum"}, default="mean"
        ``"mean"`` divides each term by its pair or residual count; ``"sum"`` uses raw sums. The
        paper-literal configuration is ``term_scaling="sum", beta_g=1, beta_sr=1,
        residuals="paper"``.
    norm : {"global_robust", "theoretical", "none"}, default="global_robust"
        Feature normalisation learned in ``fit`` from ``frame_sketches`` (METHOD.md sec 3);
        without sketches ``"global_robust"`` takes ``X`` as already normalised.
    sr_dictionary : {"unlabeled", "all"}, default="unlabeled"
        Targets and dictionary of the sparse coding: the unlabeled clips (the paper), or all
        training clips (the RDSR-like baseline B4). A clip never codes itself.
    sr_exclude_group_atoms : bool, default=False
        Also drop from the sparse-coding targets the unlabeled clips used by the group lasso.
    positive : bool, default=False
        Non-negative sparse codes.
    max_rank : int or None, default=512
        Cap on ``r``: the fit works in the leading ``max_rank`` directions of the uncentred
        training data (a PCA pre-reduction) instead of their whole span. ``None`` keeps the whole
        span (``r`` up to ``min(n_clips, n_features)``). Every step after the span costs
        ``O(r^3)`` or ``O(N r)``: at N = 3634 clips of the 3655-value ``motion@1`` descriptor the
        whole span (r = 3634) took 371 s per fit, the cap 512 about 30 s
        (docs/BENCHMARKS.md); below ``max_rank`` clips (the dev set) it changes nothing. The
        evaluation that it costs no R-precision is in docs/RESULTS.md ("Training cost").
    max_unlabeled : int or None, default=2000
        Cap on the unlabeled clips the reconstructions use: beyond it, the group lasso's atoms
        and the sparse coding's targets and atoms are a fixed random subset (seed 0) of this
        many unlabeled clips, so their cost (one working-set solve per target, a Gram matrix of
        the atoms) stops growing with N. ``None`` uses every unlabeled clip. The residual
        scatters are means over their targets, so a subset estimates the same terms.
    nullspace_first : bool, default=False
        When the unregularised ``B~`` has a null space of dimension ``>= d'``, take the top
        directions of ``A`` inside it (``ratio_ = inf``).
    init : {"zero", "ratio_trace"}, default="zero"
        Start of the Newton iteration.
    tol : float, default=1e-10
        Relative stopping tolerance of the Newton iteration.
    max_iter : int, default=100
        Newton iterations before the bisection fallback.
    augment_weight : float, default=0.3
        Weight of the augmented samples of ``fit`` (``augment``: descriptors of parts of labeled
        clips, METHOD.md sec 5.8): together, the samples of one clip weigh ``augment_weight``
        labeled clips (each ``augment_weight / n`` for a clip with ``n`` samples). ``0`` ignores
        them. Unused without ``augment`` (the default fit has none).
    augment_terms : {"within", "pairs", "between", "source"}, default="within"
        Where the augmented samples go: ``"within"``, the same-class pair scatter of ``B`` only
        (a part of a clip should lie near its class); ``"pairs"``, both pair scatters, as extra
        labeled clips; ``"between"``, the different-class scatter ``A`` only (a part should lie
        far from other classes); ``"source"``, ``B``'s same-class scatter, each sample paired
        with its own clip only (a part should lie near its clip).
    feedback_weight : float, default=FEEDBACK_WEIGHT
        ``w``: weight of one feedback pair (``must_link`` / ``cannot_link`` of ``fit``) relative
        to one pair of labeled clips. Must-link pairs join the same-class pair scatter and
        cannot-link pairs the different-class one, each counted ``w`` times in the sum and in
        the pair count of the mean (METHOD.md sec 5.7); ``0`` ignores the pairs. The default
        comes from ``bench.feedback`` (docs/RESULTS.md, "Relevance feedback").
    progress : callable or None, default=None
        ``progress(fraction, message)`` is called as the fit advances.

    Attributes
    ----------
    components_ : ndarray of shape (n_components, n_features)
        ``W'``; rows are orthonormal. The learned distance is Euclidean after ``transform``.
    feature_scale_ : ndarray of shape (n_features,)
        Normalisation, ``x_norm = x_raw * feature_scale_``.
    n_components_ : int
        The ``d'`` used.
    ratio_ : float
        The optimal trace ratio ``rho*``.
    n_iter_ : int
        Solver iterations.
    solver_ : str
        ``"newton"``, ``"bisection"`` or ``"nullspace"``.
    classes_ : ndarray of shape (n_classes,)
        Labels of the labeled clips.
    rank_ : int
        ``r``, the dimension of the training data span.
    ridge_mu_ : float
        The ridge ``mu`` added to ``B~``.
    semi_supervised_ : bool
        False when the fit fell back to supervised-only (no unlabeled clips).
    fitted_config_ : dict
        The configuration the fit actually used, which may differ from the parameters:
        ``beta_s``, ``beta_g`` and ``beta_sr`` as applied (0 for a term that was off, e.g.
        ``beta_g`` with fewer than two unlabeled clips, or ``beta_sr`` with no sparse-coding
        target), ``semi_supervised`` (bool), ``n_components`` (d'), ``rank`` (r), ``n_labeled``,
        ``n_unlabeled`` (clips the fit saw) and ``fallback``: None, or why a requested term was
        dropped (the same text as the ``UserWarning``). Plain Python values, JSON-ready.
    term_traces_ : dict of str to float
        Traces of the weighted terms of ``A`` and ``B`` in the reduced space (``"A"``,
        ``"S_sim"``, ``"S_G"``, ``"S_Sr"``, ``"ridge"``).
    projected_traces_ : dict of str to float
        The same terms after projection, ``tr(W' term W)``: which term dominates the solution.
    n_nonzero_ : dict of str to float or ndarray
        ``"group_rows"`` (non-zero rows per labeled class), ``"group_rows_mean"``,
        ``"sparse_nnz_mean"`` (mean non-zeros per sparse code), ``"sparse_targets"``.
    timings_ : dict of str to float
        Seconds per step: ``"normalise"``, ``"svd"``, ``"group_lasso"``, ``"sparse_coding"``,
        ``"products"``, ``"trace_ratio"``.
    n_features_in_ : int

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = np.abs(rng.normal(size=(60, 8))) + np.repeat(np.eye(3, 8) * 3, 20, axis=0)
    >>> y = np.repeat([0, 1, 2], 20); y[::2] = -1
    >>> model = SemiSupervisedTraceRatio(n_components=2, norm="none").fit(X, y)
    >>> model.transform(X).shape
    (60, 2)
    """

    def __init__(
        self,
        n_components=None,
        *,
        beta_s=1.0,
        beta_g=0.03,
        beta_sr=0.1,
        rho_g=0.1,
        rho_s=0.1,
        ridge=1e-2,
        residuals="debiased",
        term_scaling="mean",
        norm="global_robust",
        sr_dictionary="unlabeled",
        sr_exclude_group_atoms=False,
        positive=False,
        max_rank=512,
        max_unlabeled=2000,
        nullspace_first=False,
        init="zero",
        tol=1e-10,
        max_iter=100,
        augment_weight=0.3,
        augment_terms="within",
        feedback_weight=FEEDBACK_WEIGHT,
        progress=None,
    ):
        self.n_components = n_components
        self.beta_s = beta_s
        self.beta_g = beta_g
        self.beta_sr = beta_sr
        self.rho_g = rho_g
        self.rho_s = rho_s
        self.ridge = ridge
        self.residuals = residuals
        self.term_scaling = term_scaling
        self.norm = norm
        self.sr_dictionary = sr_dictionary
        self.sr_exclude_group_atoms = sr_exclude_group_atoms
        self.positive = positive
        self.max_rank = max_rank
        self.max_unlabeled = max_unlabeled
        self.nullspace_first = nullspace_first
        self.init = init
        self.tol = tol
        self.max_iter = max_iter
        self.augment_weight = augment_weight
        self.augment_terms = augment_terms
        self.feedback_weight = feedback_weight
        self.progress = progress

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.required = True
        tags.input_tags.allow_nan = False
        return tags

    def _validate_params(self) -> None:
        for name in ("beta_s", "beta_g", "beta_sr", "ridge", "augment_weight", "feedback_weight"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r} must be a finite number >= 0")
        if not self.beta_s > 0:
            raise ValueError(f"beta_s={self.beta_s!r} must be > 0: B needs the same-class term")
        for name in ("rho_g", "rho_s"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and 0 < value < 1):
                raise ValueError(f"{name}={value!r} must lie in (0, 1)")
        for name, allowed in (*PARAM_CHOICES.items(), ("augment_terms", AUGMENT_TERMS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r} must be one of {allowed}")
        n = self.n_components
        if n is not None and (isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 1):
            raise ValueError(f"n_components={n!r} must be a positive integer or None")
        m = self.max_rank
        if m is not None and (isinstance(m, bool) or not isinstance(m, numbers.Integral) or m < 2):
            raise ValueError(f"max_rank={m!r} must be an integer >= 2 or None")
        m = self.max_unlabeled
        if m is not None and (isinstance(m, bool) or not isinstance(m, numbers.Integral) or m < 2):
            raise ValueError(f"max_unlabeled={m!r} must be an integer >= 2 or None")
        if not (isinstance(self.max_iter, numbers.Integral) and self.max_iter >= 1):
            raise ValueError(f"max_iter={self.max_iter!r} must be a positive integer")
        if not (isinstance(self.tol, numbers.Real) and self.tol > 0):
            raise ValueError(f"tol={self.tol!r} must be > 0")
        if self.progress is not None and not callable(self.progress):
            raise ValueError(f"progress={self.progress!r} must be callable or None")

    def fit(
        self,
        X,
        y,
        frame_sketches=None,
        frame_counts=None,
        shared=None,
        *,
        must_link=None,
        cannot_link=None,
        augment=None,
        augment_of=None,
    ):
        """Learn the metric from labeled and unlabeled training clips.

        Parameters
        ----------
        X : array-like of shape (n_clips, n_features)
            Raw VGPD of the training clips.
        y : array-like of shape (n_clips,)
            Class labels (integers or strings); ``-1`` or ``"-1"`` marks an unlabeled clip.
        frame_sketches : ndarray of shape (n_clips, n_levels, n_features), optional
            Per-clip quantile sketches of the raw GPD, for the normalisation.
        frame_counts : ndarray of shape (n_clips,), optional
            Frames behind each sketch.
        shared : SharedTerms, optional
            Work that does not depend on the ``beta`` weights (normalisation, span, pair
            scatters, group-lasso and sparse-coding residual scatters), kept from earlier fits
            on the same ``X``, ``y`` and sketches and reused; this fit adds what it computes.
            The result is the same, to round-off, as without it; the Newton iteration then
            starts from the ratio of the previous fit (the root is unique).
        must_link : array-like of shape (n_pairs, 2), optional
            Row indices into ``X`` of pairs of clips known to be alike (relevance feedback:
            "this hit is relevant to that query"), labeled or not. Their differences join the
            same-class pair scatter of ``B`` with weight ``feedback_weight`` (METHOD.md sec 5.7).
            Each unordered pair counts once (``(i, j)`` and ``(j, i)`` are one pair, repeats are
            dropped). None or empty: the fit is exactly the fit without the argument.
        cannot_link : array-like of shape (n_pairs, 2), optional
            Pairs known to differ ("not relevant"); their differences join the different-class
            pair scatter ``A`` in the same way.
        augment : array-like of shape (n_augmented, n_features), optional
            Extra labeled samples, raw like ``X``: descriptors of parts of labeled training clips
            (their time windows, METHOD.md sec 5.8), each of the class of its clip. They join the
            pair scatters (``augment_terms``) with weight ``augment_weight``; they are not
            clips (the normalisation, the span, ``d'`` and the reconstructions stay the clips').
            None or empty: the fit is exactly the fit without the argument.
        augment_of : array-like of int of shape (n_augmented,), optional
            Row of ``X`` (a labeled clip) each augmented sample comes from; required with
            ``augment``.

        Returns
        -------
        self : SemiSupervisedTraceRatio
            The fitted estimator.

        Raises
        ------
        ValueError
            For invalid hyper-parameters, non-finite ``X``, fewer than two labeled classes, no
            same-class pair, ``n_components`` not below the rank of the data, ``shared``
            holding another training set, or pairs that are not index pairs into ``X``, pair a
            clip with itself, or are both must-link and cannot-link, or augmented samples
            without ``augment_of``, of another width than ``X`` or of an unlabeled clip.

        Warns
        -----
        UserWarning
            When ``beta_g`` or ``beta_sr`` is positive but fewer than two clips are unlabeled:
            the fit falls back to supervised-only (``semi_supervised_ = False``).
        ConvergenceWarning
            When a reconstruction or the trace-ratio solver does not converge.
        """
        X, y, cache = self._validate_inputs(X, y, frame_sketches, shared)
        links = FeedbackPairs.of(must_link, cannot_link, len(X))
        aug = AugmentedSamples.of(augment, augment_of, X, y)
        progress = self.progress
        timings: dict[str, float] = {}
        with _timed(timings, "normalise"):
            labels = _Labels.of(y)
            use_g, use_sr, semi, fallback = self._active_terms(labels.n_unlabeled)
            report(progress, 0.0, "normalising features")
            scale_key = ("scale", self.norm)
            scale = cache.get(
                scale_key, lambda: fit_feature_scale(X, self.norm, frame_sketches, frame_counts)
            )

        report(progress, 0.02, "reducing to the data span")
        with _timed(timings, "svd"):
            Xn = cache.get(  # (n_clips, n_features); a pre-scaled X (norm "none") is not copied
                (*scale_key, "X"), lambda: X if np.all(scale == 1.0) else X * scale
            )
            span_key = (*scale_key, "span", self.max_rank)
            basis, reduced = cache.get(span_key, lambda: span_coordinates(Xn, self.max_rank))
        r = basis.shape[1]  # reduced: (n_clips, r), the clips in the span's coordinates
        n_components = self._resolve_n_components(X.shape[1], r, labels.n_labeled)

        lab_idx, unl_idx = self._clip_subsets(labels)
        self.n_nonzero_ = {}
        with _timed(timings, "group_lasso"):
            group = None
            if use_g:
                group = self._group_lasso_term(cache, span_key, Xn, basis, labels, lab_idx, unl_idx)
        with _timed(timings, "sparse_coding"):
            sparse = None
            if use_sr:
                sparse = self._sparse_coding_term(
                    cache, span_key, Xn, basis, lab_idx, unl_idx, group
                )

        report(progress, 0.8, "building A and B")
        with _timed(timings, "products"):
            points = (
                aug.points(scale, basis, self.augment_weight)
                if aug.used(self.augment_weight)
                else None
            )
            A, terms, data = self._scatter_terms(
                cache, span_key, reduced, labels, lab_idx, group, sparse, links, points
            )
            B_unreg = sum(terms.values())
            B, mu = add_ridge(B_unreg, self.ridge)

        report(progress, 0.85, "solving the trace ratio")
        with _timed(timings, "trace_ratio"):
            start = cache.last_ratio.get(span_key) if shared is not None else None
            result = self._solve(A, B, B_unreg, data, n_components, start)
            if np.isfinite(result.ratio):
                cache.last_ratio[span_key] = result.ratio

        self._set_fitted(result, A, terms, mu, basis, scale, labels, fallback, timings)
        self.fitted_config_.update(links.applied(self.feedback_weight))
        self.fitted_config_.update(aug.applied(self.augment_weight, self.augment_terms))
        report(progress, 1.0, "done")
        return self

    def _validate_inputs(
        self, X, y, frame_sketches, shared
    ) -> tuple[np.ndarray, np.ndarray, SharedTerms]:
        """Check the parameters, ``X`` and ``y``, and bind the shared terms to this training set.

        Returns
        -------
        X : ndarray of shape (n_clips, n_features)
        y : ndarray of shape (n_clips,)
        cache : SharedTerms
            ``shared``, or a fresh one for this fit alone.
        """
        self._validate_params()
        X, y = validate_data(self, X, y, ensure_min_samples=2, dtype=np.float64)
        if shared is not None and not isinstance(shared, SharedTerms):
            raise ValueError(f"shared={shared!r} must be a SharedTerms or None")
        return X, y, (shared if shared is not None else SharedTerms())._bind(X, y, frame_sketches)

    def _active_terms(self, n_unlabeled: int) -> tuple[bool, bool, bool, str | None]:
        """Which residual terms this fit builds: ``(use_g, use_sr, semi_supervised, fallback)``.

        The group lasso, and the sparse coding over unlabeled clips, need at least two unlabeled
        clips; without them the fit falls back to the supervised-only metric, with a warning
        whose text is ``fallback`` (None when nothing was dropped).
        """
        use_g, use_sr = self.beta_g > 0, self.beta_sr > 0
        if (use_g or (use_sr and self.sr_dictionary == "unlabeled")) and n_unlabeled < 2:
            fallback = (
                f"beta_g={self.beta_g} and beta_sr={self.beta_sr} need unlabeled clips, but "
                f"y has {n_unlabeled}; fitting the supervised-only metric instead"
            )
            warnings.warn(fallback, UserWarning, stacklevel=3)  # the caller of fit
            return False, use_sr and self.sr_dictionary == "all", False, fallback
        return use_g, use_sr, True, None

    def _clip_subsets(self, labels: _Labels) -> tuple[np.ndarray, np.ndarray]:
        """Return the indices of the labeled clips and of the unlabeled clips the codings use."""
        lab_idx, unl_idx = np.flatnonzero(labels.labeled), np.flatnonzero(~labels.labeled)
        cap = self.max_unlabeled
        if cap is not None and len(unl_idx) > cap:
            # a fixed random subset (seed 0): the reconstructions' cost stops growing with N
            unl_idx = np.sort(check_random_state(0).choice(unl_idx, cap, replace=False))
        return lab_idx, unl_idx

    def _group_lasso_term(
        self, cache, span_key, Xn, basis, labels, lab_idx, unl_idx
    ) -> ResidualTerm:
        """Group-lasso residual scatter of the labeled classes rebuilt from unlabeled clips."""
        report(self.progress, 0.1, "group lasso over the unlabeled clips")
        key = (*span_key, "group", self.rho_g, self.residuals, self.max_unlabeled)
        group = cache.get(
            key,
            lambda: _group_term(
                Xn,
                basis,
                lab_idx,
                unl_idx,
                labels.codes[lab_idx],
                self.rho_g,
                self.residuals,
                _sub_progress(self.progress, 0.1, 0.4, "group lasso"),
            ),
        )
        nnz = group.result.nnz
        self.n_nonzero_["group_rows"] = nnz
        self.n_nonzero_["group_rows_mean"] = float(nnz.mean())
        log.info(
            "group lasso: %d classes, non-zero rows per class mean %.1f (min %d, max %d)",
            len(nnz),
            nnz.mean(),
            nnz.min(),
            nnz.max(),
        )
        return group

    def _sparse_coding_term(
        self, cache, span_key, Xn, basis, lab_idx, unl_idx, group
    ) -> ResidualTerm:
        """Sparse-coding residual scatter of the targets rebuilt from the other clips."""
        report(self.progress, 0.4, "sparse coding")
        if self.sr_dictionary == "all":
            atom_idx = np.union1d(lab_idx, unl_idx)
            target_idx = atom_idx
        else:
            atom_idx = unl_idx
            keep = np.ones(len(unl_idx), dtype=bool)
            if self.sr_exclude_group_atoms and group is not None:
                keep = np.diff(group.result.codes.tocsr().indptr) == 0  # unused atoms
            target_idx = unl_idx[keep]
        exclude = bool(self.sr_exclude_group_atoms and group is not None)
        key = (
            *span_key,
            "sparse",
            self.rho_s,
            self.residuals,
            self.positive,
            self.sr_dictionary,
            (self.rho_g if exclude else None),
            self.max_unlabeled,
        )
        sparse = cache.get(
            key,
            lambda: _sparse_term(
                Xn,
                basis,
                atom_idx,
                target_idx,
                self.rho_s,
                self.residuals,
                self.positive,
                _sub_progress(self.progress, 0.4, 0.8, "sparse coding"),
            ),
        )
        nnz_mean = float(sparse.result.nnz.mean()) if sparse.n_targets else 0.0
        self.n_nonzero_["sparse_nnz_mean"] = nnz_mean
        self.n_nonzero_["sparse_targets"] = sparse.n_targets
        log.info("sparse coding: %d targets, mean nnz %.1f", sparse.n_targets, nnz_mean)
        return sparse

    def _scatter_terms(
        self, cache, span_key, reduced, labels, lab_idx, group, sparse, links, points=None
    ):
        """Return ``A`` and the weighted terms of ``B`` (without the ridge), each (r, r).

        Augmented samples (``points``, or None) join the pair scatters as weighted labeled
        points (:func:`~kinemetric.learn.terms.augmented_pair_scatters`, METHOD.md sec 5.8).
        Feedback pairs (``links``) are added to the pair scatters before the means, counted
        ``feedback_weight`` times each (METHOD.md sec 5.7); without any, nothing changes.

        Returns
        -------
        A : ndarray of shape (r, r)
        terms : dict of str to ndarray of shape (r, r)
            ``"S_sim"``, and ``"S_G"``, ``"S_Sr"`` when the fit builds them.
        data : ndarray of shape (n_clips, r)
            The centred training clips in the span's coordinates (the solver's tie-break).
        """
        s_sim, s_dis, data = cache.get(
            (*span_key, "pairs"),
            lambda: pair_scatters(reduced, lab_idx, labels.codes[lab_idx], labels.classes),
        )
        mean = self.term_scaling == "mean"
        n_labeled, n_same_pairs = labels.n_labeled, labels.n_same_pairs
        n_diff_pairs = n_labeled * (n_labeled - 1) // 2 - n_same_pairs
        if points is not None:
            s_sim, s_dis, n_same_pairs, n_diff_pairs = augmented_pair_scatters(
                reduced[lab_idx],
                labels.codes[lab_idx],
                len(labels.classes),
                points,
                (s_sim, s_dis, n_same_pairs, n_diff_pairs),
                self.augment_terms,
            )
        w = float(self.feedback_weight)
        if w > 0:  # without pairs, or at weight 0, nothing below changes a bit
            s_sim, n_same_pairs = _add_links(
                cache, (*span_key, "must_link"), reduced, links.must_link, w, s_sim, n_same_pairs
            )
            s_dis, n_diff_pairs = _add_links(
                cache,
                (*span_key, "cannot_link"),
                reduced,
                links.cannot_link,
                w,
                s_dis,
                n_diff_pairs,
            )
        A = s_dis / n_diff_pairs if mean else s_dis
        terms = {"S_sim": self.beta_s * (s_sim / n_same_pairs if mean else s_sim)}
        if group is not None:
            terms["S_G"] = self.beta_g * group.scatter / (n_labeled if mean else 1)
        if sparse is not None and sparse.n_targets:
            terms["S_Sr"] = self.beta_sr * sparse.scatter / (sparse.n_targets if mean else 1)
        return A, terms, data

    def _solve(self, A, B, B_unreg, data, n_components, start) -> TraceRatioResult:
        """Solve the trace-ratio problem with this estimator's solver settings."""
        return trace_ratio(
            A,
            B,
            n_components,
            init=self.init,
            tol=self.tol,
            max_iter=self.max_iter,
            B_unreg=B_unreg,
            data=data,
            nullspace_first=self.nullspace_first,
            start=start,
        )

    def _set_fitted(self, result, A, terms, mu, basis, scale, labels, fallback, timings) -> None:
        """Set the fitted attributes from the solution ``W`` (r, n_components) and the terms."""
        semi = fallback is None
        W = result.components  # (r, n_components)
        r, n_components = W.shape
        self.components_ = (basis @ W).T  # (n_components, n_features)
        self.feature_scale_ = scale
        self.n_components_ = n_components
        self.ratio_ = result.ratio
        self.n_iter_ = result.n_iter
        self.solver_ = result.method
        self.classes_ = labels.classes
        self.rank_ = r
        self.ridge_mu_ = mu
        self.semi_supervised_ = semi
        self.fitted_config_ = {
            "beta_s": float(self.beta_s),
            "beta_g": float(self.beta_g) if "S_G" in terms else 0.0,
            "beta_sr": float(self.beta_sr) if "S_Sr" in terms else 0.0,
            "semi_supervised": bool(semi),
            "n_components": int(n_components),
            "rank": int(r),
            "n_labeled": int(labels.n_labeled),
            "n_unlabeled": int(labels.n_unlabeled),
            "fallback": fallback,
        }
        self.timings_ = timings
        self.term_traces_ = {"A": float(np.trace(A))}
        self.projected_traces_ = {"A": float(np.sum(W * (A @ W)))}
        for name, term in terms.items():
            self.term_traces_[name] = float(np.trace(term))
            self.projected_traces_[name] = float(np.sum(W * (term @ W)))
        self.term_traces_["ridge"] = mu * r
        self.projected_traces_["ridge"] = mu * n_components
        log.info(
            "trace ratio: r=%d d'=%d rho*=%.6g in %d %s steps; %s",
            r,
            n_components,
            result.ratio,
            result.n_iter,
            result.method,
            ", ".join(f"{k} {v:.3g}s" for k, v in timings.items()),
        )

    def _resolve_n_components(self, n_features: int, r: int, n_labeled: int) -> int:
        if r < 2:
            raise ValueError(
                f"the training data span has rank r={r} (n_features={n_features}); the "
                "metric needs r >= 2"
            )
        if self.n_components is None:
            return int(max(1, min(n_labeled - 1 + EXTRA_COMPONENTS, r // 2)))
        if self.n_components > n_features:
            raise ValueError(f"n_components={self.n_components} exceeds n_features={n_features}")
        if self.n_components >= r:
            raise ValueError(
                f"n_components={self.n_components} must be below the rank r={r} of the "
                f"training data (n_features={n_features}): W needs d' < r"
            )
        return int(self.n_components)


@dataclass(frozen=True, eq=False)
class _Labels:
    """The labeled clips of ``y`` and their classes.

    Attributes
    ----------
    labeled : ndarray of shape (n_clips,)
        Boolean, True for a labeled clip.
    codes : ndarray of shape (n_clips,)
        Class index of each labeled clip into ``classes``, ``-1`` for an unlabeled one.
    classes : ndarray of shape (n_classes,)
    n_labeled, n_unlabeled, n_same_pairs : int
        Counts of clips and of same-class pairs of labeled clips.
    """

    labeled: np.ndarray
    codes: np.ndarray
    classes: np.ndarray
    n_labeled: int
    n_unlabeled: int
    n_same_pairs: int

    @classmethod
    def of(cls, y: np.ndarray) -> _Labels:
        """Split ``y``; raise when there are fewer than two classes or no same-class pair."""
        labeled, codes, classes = split_labeled(y)
        n_labeled = int(labeled.sum())
        if len(classes) < 2:
            raise ValueError(
                f"y holds {len(classes)} labeled class(es); the different-class term needs "
                "at least 2"
            )
        class_sizes = np.bincount(codes[labeled], minlength=len(classes))
        n_same_pairs = int(np.sum(class_sizes * (class_sizes - 1) // 2))
        if n_same_pairs == 0:
            raise ValueError(
                f"too few labeled clips: the {n_labeled} labeled clips are all in different "
                "classes, so there is no same-class pair"
            )
        return cls(labeled, codes, classes, n_labeled, len(y) - n_labeled, n_same_pairs)


@contextmanager
def _timed(timings: dict[str, float], step: str) -> Iterator[None]:
    """Record the wall seconds of the ``with`` block as ``timings[step]``."""
    clock = time.perf_counter()
    yield
    timings[step] = time.perf_counter() - clock


def _sub_progress(progress, start: float, stop: float, what: str):
    """Map a sub-step's own (fraction, message) onto ``[start, stop]`` of the whole fit."""
    if progress is None:
        return None

    def forward(fraction: float, message: str) -> None:
        report(progress, start + (stop - start) * fraction, message)

    return forward


def _add_links(cache, key, reduced, pairs, weight, scatter, count):
    """Return ``scatter + weight * S_pairs`` and ``count + weight * n_pairs`` (sec 5.7).

    Without pairs, ``scatter`` and ``count`` themselves (the same objects), so a fit without
    feedback is bit-identical to one before feedback existed.
    """
    if not len(pairs):
        return scatter, count
    s_pairs = cache.get((*key, pairs.tobytes()), lambda: link_scatter(reduced, pairs))
    return scatter + weight * s_pairs, count + weight * len(pairs)


def _group_term(Xn, basis, lab_idx, unl_idx, lab_codes, rho, residuals, progress) -> ResidualTerm:
    # The codes are those of the whole normalised vectors; only their residuals are projected
    # on the (possibly capped) span. Coding in the capped span instead made the dictionary
    # overcomplete (2500 atoms in 512 dimensions) and the solvers 2.5x slower (measured).
    atoms, targets = Xn[unl_idx], Xn[lab_idx]
    result = group_lasso_codes(
        atoms, targets, lab_codes, rho=rho, residuals=residuals, progress=progress
    )
    return residual_term(result, atoms, targets, basis)


def _sparse_term(
    Xn, basis, atom_idx, target_idx, rho, residuals, positive, progress
) -> ResidualTerm:
    self_atom = np.searchsorted(atom_idx, target_idx)
    atoms, targets = Xn[atom_idx], Xn[target_idx]
    result = sparse_codes(
        atoms,
        targets,
        self_atom,
        rho=rho,
        residuals=residuals,
        positive=positive,
        progress=progress,
    )
    return residual_term(result, atoms, targets, basis)
