"""The trace-ratio problem ``max_{W'W = I} tr(W'AW) / tr(W'BW)`` (METHOD.md sec 7).

The optimum ``rho*`` is the root of ``f(lam) = sum of the d' largest eigenvalues of A - lam B``,
which falls strictly when ``B`` is positive definite; Newton's method on ``f`` is the iterative
trace-ratio (ITR) update ``lam <- tr(W'AW) / tr(W'BW)`` of Wang et al. (CVPR 2007). Bisection on
the sign of ``f`` is the fallback when Newton does not settle. The optimal ``W`` spans the top
``d'`` eigenvectors of ``A - rho* B``; inside a degenerate eigenspace the basis is made
deterministic (ordered by the unregularised ``B`` form, then by the data variance), so rankings do
not depend on the LAPACK path or the number of BLAS threads.
"""

from __future__ import annotations

import logging
import numbers
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.exceptions import ConvergenceWarning
from sklearn.utils import check_random_state
from sklearn.utils.extmath import randomized_svd
from sklearn.utils.validation import validate_data

from kinemetric.learn import _linalg
from kinemetric.learn.base import (
    NORM_MODES,
    MahalanobisMixin,
    fit_feature_scale,
    report,
    split_labeled,
)
from kinemetric.learn.reconstruction import group_lasso_codes, sparse_codes

__all__ = [
    "SemiSupervisedTraceRatio",
    "SharedTerms",
    "TraceRatioResult",
    "add_ridge",
    "reduce_to_span",
    "trace_ratio",
]

log = logging.getLogger(__name__)

_INITS = ("zero", "ratio_trace")
_TIE_RTOL = 1e-9  # eigenvalues closer than this (relative to the spectrum) form one eigenspace
_NULL_RTOL = 1e-10  # eigenvalues of B below this (relative) count as its null space
_ROOT_RTOL = 1e-8  # |f(rho*)| must be below this times tr(W'AW)
_EXTRA_EIGS = 16  # eigenpairs computed past d' to see a degenerate eigenspace crossing the cut


@dataclass(frozen=True, eq=False)
class TraceRatioResult:
    """Solution of one trace-ratio problem.

    Attributes
    ----------
    components : ndarray of shape (r, n_components)
        ``W`` with orthonormal columns, best direction first.
    ratio : float
        ``rho* = tr(W'AW) / tr(W'BW)``; ``inf`` for the null-space solution.
    n_iter : int
        Newton (ITR) iterations, plus bisection steps when the fallback ran.
    lambdas : ndarray of shape (n_lambdas,)
        The Newton iterates, starting with the initial value.
    method : {"newton", "bisection", "nullspace"}
        How the root was found.
    f_root : float
        ``f(rho*)``, the sum of the top ``n_components`` eigenvalues of ``A - rho* B``.
    converged : bool
        Whether the stopping rule was met and ``|f(rho*)|`` passed its check.
    """

    components: np.ndarray
    ratio: float
    n_iter: int
    lambdas: np.ndarray
    method: str
    f_root: float
    converged: bool


def reduce_to_span(
    X: np.ndarray, rtol: float = 1e-10, *, max_rank: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal basis of the span of the training clips, by thin SVD of the uncentred data.

    Parameters
    ----------
    X : ndarray of shape (n_clips, n_features)
        Normalised training clips, not centred (the residual terms are not translation
        invariant, so the whole data span is kept).
    rtol : float, default=1e-10
        Singular values at most ``rtol * sigma_1`` are dropped.
    max_rank : int or None, default=None
        Keep at most this many directions, the leading ones (uncentred PCA). When it is below
        ``min(n_clips, n_features)`` they come from a randomized SVD (Halko et al. 2011; two
        power iterations, fixed seed): at 3634 x 3655 it takes 4 s for 512 directions where
        the exact SVD takes about a minute (docs/BENCHMARKS.md, "Training").

    Returns
    -------
    basis : ndarray of shape (n_features, r)
        ``P``, orthonormal columns, ``r <= min(n_clips, n_features, max_rank)``.
    singular_values : ndarray of shape (r,)
    """
    if max_rank is not None and max_rank < min(X.shape):
        _, s, vt = randomized_svd(X, max_rank, n_oversamples=10, n_iter=2, random_state=0)
    else:
        _, s, vt = np.linalg.svd(X, full_matrices=False)  # gesdd; 3x faster here than scipy's
    if s.size == 0 or s[0] <= 0.0:
        return np.zeros((X.shape[1], 0)), s[:0]
    r = int(np.count_nonzero(s > rtol * s[0]))
    return vt[:r].T.copy(), s[:r]


def add_ridge(B: np.ndarray, gamma: float) -> tuple[np.ndarray, float]:
    """Return ``B + mu I`` with ``mu = gamma * tr(B) / r`` (METHOD.md 7.3).

    Parameters
    ----------
    B : ndarray of shape (r, r)
    gamma : float
        Relative ridge; ``gamma=0`` returns ``B`` unchanged.

    Returns
    -------
    regularised : ndarray of shape (r, r)
    mu : float
    """
    mu = gamma * float(np.trace(B)) / B.shape[0]
    return B + mu * np.eye(B.shape[0]), mu


def _top_eigh(M: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Top ``k`` eigenpairs of symmetric ``M``, in descending order."""
    r = M.shape[0]
    if k > r // 2:  # measured: beyond about half the spectrum a full decomposition is cheaper
        vals, vecs = _linalg.eigh(M, driver="evr")
        return vals[::-1][:k], vecs[:, ::-1][:, :k]
    vals, vecs = _linalg.eigh(M, subset_by_index=[r - k, r - 1], driver="evr")
    return vals[::-1], vecs[:, ::-1]


def _f(A: np.ndarray, B: np.ndarray, lam: float, k: int) -> float:
    r = A.shape[0]
    M = A - lam * B
    if k <= r // 2:
        vals = _linalg.eigh(M, eigvals_only=True, subset_by_index=[r - k, r - 1])
        return float(vals.sum())
    # the top k are the trace minus the bottom r - k: fewer eigenvalues to compute
    vals = _linalg.eigh(M, eigvals_only=True, subset_by_index=[0, r - k - 1])
    return float(np.trace(M) - vals.sum())


def _top_traces(A: np.ndarray, B: np.ndarray, lam: float, k: int) -> tuple[float, float]:
    """``tr(W'AW)`` and ``tr(W'BW)`` for ``W`` the top-``k`` eigenvectors of ``A - lam B``.

    For ``k > r/2`` it uses the bottom ``r - k`` eigenvectors ``V`` and the complement:
    ``tr(W'AW) = tr(A) - tr(V'AV)``, as the two subspaces are orthogonal complements.
    """
    r = A.shape[0]
    if k <= r // 2:
        _, W = _top_eigh(A - lam * B, k)
        return float(np.sum(W * (A @ W))), float(np.sum(W * (B @ W)))
    _, V = _linalg.eigh(A - lam * B, subset_by_index=[0, r - k - 1], driver="evr")
    return (
        float(np.trace(A) - np.sum(V * (A @ V))),
        float(np.trace(B) - np.sum(V * (B @ V))),
    )


def _ratio(A: np.ndarray, B: np.ndarray, W: np.ndarray) -> float:
    return float(np.sum(W * (A @ W)) / np.sum(W * (B @ W)))


def _clusters(vals: np.ndarray, scale: float) -> list[np.ndarray]:
    """Split descending ``vals`` into runs of neighbours at most ``_TIE_RTOL * scale`` apart."""
    if vals.size == 0:
        return []
    breaks = np.flatnonzero(np.abs(np.diff(vals)) > _TIE_RTOL * scale) + 1
    return np.split(np.arange(vals.size), breaks)


def _order_within(V: np.ndarray, B_unreg: np.ndarray | None, data: np.ndarray | None):
    """Deterministic basis of span(V): ascending ``B_unreg`` form, then descending data variance."""
    if B_unreg is not None:
        scale_b = max(float(np.max(np.abs(np.diag(B_unreg)))), np.finfo(float).tiny)
        h_vals, h_vecs = _linalg.eigh(V.T @ B_unreg @ V)  # ascending
        V = V @ h_vecs
        groups = _clusters(h_vals, scale_b)
    else:
        groups = [np.arange(V.shape[1])]
    if data is not None:
        pieces = []
        for g in groups:
            block = V[:, g]
            if len(g) > 1:
                projected = data @ block  # (n_clips, len(g)), centred data
                v_vals, v_vecs = _linalg.eigh(projected.T @ projected)
                block = block @ v_vecs[:, ::-1]  # descending variance
            pieces.append(block)
        V = np.hstack(pieces)
    return V


def _fix_signs(W: np.ndarray) -> np.ndarray:
    """Make the largest-magnitude entry of each column positive (distances are unaffected)."""
    if W.size == 0:
        return W
    idx = np.argmax(np.abs(W), axis=0)
    signs = np.sign(W[idx, np.arange(W.shape[1])])
    signs[signs == 0] = 1.0
    return W * signs


def _deterministic_top(
    M: np.ndarray, k: int, B_unreg: np.ndarray | None, data: np.ndarray | None
) -> np.ndarray:
    """Top-``k`` eigenvectors of ``M`` with a deterministic basis inside tied eigenspaces."""
    r = M.shape[0]
    n_eigs = min(r, k + _EXTRA_EIGS)
    if n_eigs > r // 2:
        n_eigs = r  # _top_eigh computes all of them anyway
    vals, vecs = _top_eigh(M, n_eigs)
    scale = max(float(np.max(np.abs(vals))), np.finfo(float).tiny)
    groups = _clusters(vals, scale)
    crossing = next(g for g in groups if g[-1] >= k - 1)
    if crossing[-1] == n_eigs - 1 and n_eigs < r:
        # The eigenspace at the cut may continue past the computed eigenpairs: take them all.
        vals, vecs = _linalg.eigh(M)
        vals, vecs = vals[::-1], vecs[:, ::-1]
        scale = max(float(np.max(np.abs(vals))), np.finfo(float).tiny)
        groups = _clusters(vals, scale)
    columns = []
    for g in groups:
        if g[0] >= k:
            break
        block = vecs[:, g]
        if len(g) > 1:
            block = _order_within(block, B_unreg, data)
        columns.append(block)
    W = np.hstack(columns)[:, :k]
    return _fix_signs(W)


def _check(A: np.ndarray, B: np.ndarray, n_components: int) -> None:
    if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape != B.shape:
        raise ValueError(f"A and B must be square and of one shape, got {A.shape} and {B.shape}")
    r = A.shape[0]
    if not 0 < n_components < r:
        raise ValueError(
            f"n_components={n_components} must satisfy 0 < n_components < r={r} "
            "(the dimension of the reduced problem)"
        )


def _nullspace_solution(A, B_unreg, n_components, data) -> np.ndarray | None:
    vals, vecs = _linalg.eigh(B_unreg)
    null = vals <= _NULL_RTOL * max(float(vals[-1]), np.finfo(float).tiny)
    if np.count_nonzero(null) < n_components:
        return None
    N = vecs[:, null]  # (r, n_null)
    inner = _deterministic_top(N.T @ A @ N, n_components, None, None if data is None else data @ N)
    return _fix_signs(N @ inner)


def trace_ratio(
    A: np.ndarray,
    B: np.ndarray,
    n_components: int,
    *,
    init: str = "zero",
    tol: float = 1e-10,
    max_iter: int = 100,
    B_unreg: np.ndarray | None = None,
    data: np.ndarray | None = None,
    nullspace_first: bool = False,
    start: float | None = None,
) -> TraceRatioResult:
    """Solve ``max_{W'W = I} tr(W'AW) / tr(W'BW)`` by Newton (ITR) iteration.

    Parameters
    ----------
    A : ndarray of shape (r, r)
        Symmetric positive semi-definite numerator matrix.
    B : ndarray of shape (r, r)
        Symmetric positive definite denominator matrix (already regularised).
    n_components : int
        ``d'``, with ``0 < d' < r``.
    init : {"zero", "ratio_trace"}, default="zero"
        Start from ``lam = 0``, or from the ratio of the orthonormalised top-``d'`` generalised
        eigenvectors of ``(A, B)``. The optimum does not depend on it.
    tol : float, default=1e-10
        Stop when ``|lam_new - lam| <= tol * max(1, |lam_new|)``.
    max_iter : int, default=100
        Newton iterations before the bisection fallback.
    B_unreg : ndarray of shape (r, r), optional
        ``B`` without its ridge: orders the basis inside degenerate eigenspaces (ascending), and
        defines the null space for ``nullspace_first``.
    data : ndarray of shape (n_clips, r), optional
        Centred training data in the reduced coordinates: breaks remaining ties by descending
        variance.
    nullspace_first : bool, default=False
        If ``B_unreg`` has a null space of dimension at least ``d'``, return the top-``d'``
        eigenvectors of ``A`` restricted to it (the "ratio = inf" regime).
    start : float, optional
        Warm start: the first ``lam``, in place of ``init`` (for example the ratio of a nearby
        problem). From above the root the first step lands below it, then Newton rises
        monotonically; the root, and so the result, does not depend on it.

    Returns
    -------
    TraceRatioResult

    Warns
    -----
    RuntimeWarning
        When ``lam`` decreases after the first step (only round-off can cause it).
    ConvergenceWarning
        When ``|f(rho*)|`` fails its check.

    Examples
    --------
    >>> import numpy as np
    >>> A = np.diag([3.0, 2.0, 1.0]); B = np.eye(3)
    >>> res = trace_ratio(A, B, 1)
    >>> round(res.ratio, 12), res.method
    (3.0, 'newton')
    """
    _check(A, B, n_components)
    if init not in _INITS:
        raise ValueError(f"init={init!r} must be one of {_INITS}")
    A = 0.5 * (A + A.T)
    B = 0.5 * (B + B.T)
    b_min = _linalg.eigh(B, eigvals_only=True, subset_by_index=[0, 0])[0]
    if not b_min > 0.0:
        raise ValueError(
            f"B must be positive definite on the search space, its smallest eigenvalue is "
            f"{b_min:.3g}; increase the ridge"
        )
    if nullspace_first:
        if B_unreg is None:
            raise ValueError("nullspace_first=True needs B_unreg, the unregularised B")
        W = _nullspace_solution(A, 0.5 * (B_unreg + B_unreg.T), n_components, data)
        if W is not None:
            log.info(
                "trace ratio: null space of B holds d'=%d directions: ratio = inf", n_components
            )
            return TraceRatioResult(W, np.inf, 0, np.zeros(0), "nullspace", np.nan, True)

    if start is not None and np.isfinite(start):
        lam = float(start)
    elif init == "zero":
        lam = 0.0
    else:
        vals, vecs = _linalg.eigh(A, B)
        W0, _ = np.linalg.qr(vecs[:, ::-1][:, :n_components])
        lam = _ratio(A, B, W0)
    lambdas = [lam]
    converged = False
    non_monotone = 0
    n_iter = 0
    for t in range(1, max_iter + 1):
        n_iter = t
        num, den = _top_traces(A, B, lam, n_components)
        lam_new = num / den
        lambdas.append(lam_new)
        if abs(lam_new - lam) <= tol * max(1.0, abs(lam_new)):
            lam = lam_new
            converged = True
            break
        if t >= 2 and lam_new < lam - 1e-12 * abs(lam):
            non_monotone += 1
            warnings.warn(
                f"trace-ratio iteration is non-monotone at step {t}: {lam_new!r} < {lam!r}",
                RuntimeWarning,
                stacklevel=2,
            )
            if non_monotone >= 2:
                break
        lam = lam_new
    method = "newton"
    if not converged:
        log.info(
            "trace ratio: Newton did not settle after %d steps (%d non-monotone); bisection",
            n_iter,
            non_monotone,
        )
        a_max = _linalg.eigh(A, eigvals_only=True, subset_by_index=[len(A) - 1, len(A) - 1])
        lam, steps = _bisection(A, B, n_components, 0.0, max(float(a_max[0]), 0.0) / b_min, tol)
        n_iter += steps
        method = "bisection"
        converged = True

    W = _deterministic_top(A - lam * B, n_components, B_unreg, data)
    ratio = _ratio(A, B, W)
    f_root = _f(A, B, ratio, n_components)
    scale = abs(float(np.sum(W * (A @ W))))
    if abs(f_root) > _ROOT_RTOL * max(scale, np.finfo(float).tiny):
        converged = False
        warnings.warn(
            f"trace ratio: f(rho*)={f_root:.3g} is not ~0 (tr(W'AW)={scale:.3g})",
            ConvergenceWarning,
            stacklevel=2,
        )
    return TraceRatioResult(W, ratio, n_iter, np.asarray(lambdas), method, f_root, converged)


def _bisection(
    A: np.ndarray, B: np.ndarray, k: int, lo: float, hi: float, tol: float
) -> tuple[float, int]:
    """Root of ``f`` in ``[lo, hi]`` by bisection on its sign (``f(lo) >= 0 >= f(hi)``)."""
    steps = 0
    while hi - lo > tol * max(1.0, abs(hi)) and steps < 200:
        mid = 0.5 * (lo + hi)
        if _f(A, B, mid, k) > 0.0:
            lo = mid
        else:
            hi = mid
        steps += 1
    return 0.5 * (lo + hi), steps


# --------------------------------------------------------------------------------------------
# The estimator
# --------------------------------------------------------------------------------------------

_TERM_SCALINGS = ("mean", "sum")
_SR_DICTIONARIES = ("unlabeled", "all")
_EXTRA_COMPONENTS = 40  # default d' = min(N_L - 1 + 40, r // 2): METHOD.md 7.5, capped (RESULTS.md)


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
        self.progress = progress

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.required = True
        tags.input_tags.allow_nan = False
        return tags

    def _validate_params(self) -> None:
        for name in ("beta_s", "beta_g", "beta_sr", "ridge"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}={value!r} must be a finite number >= 0")
        if not self.beta_s > 0:
            raise ValueError(f"beta_s={self.beta_s!r} must be > 0: B needs the same-class term")
        for name in ("rho_g", "rho_s"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and 0 < value < 1):
                raise ValueError(f"{name}={value!r} must lie in (0, 1)")
        choices = {
            "residuals": ("debiased", "paper"),
            "term_scaling": _TERM_SCALINGS,
            "norm": NORM_MODES,
            "sr_dictionary": _SR_DICTIONARIES,
            "init": _INITS,
        }
        for name, allowed in choices.items():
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

    def fit(self, X, y, frame_sketches=None, frame_counts=None, shared=None):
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

        Returns
        -------
        self : SemiSupervisedTraceRatio
            The fitted estimator.

        Raises
        ------
        ValueError
            For invalid hyper-parameters, non-finite ``X``, fewer than two labeled classes, no
            same-class pair, ``n_components`` not below the rank of the data, or ``shared``
            holding another training set.

        Warns
        -----
        UserWarning
            When ``beta_g`` or ``beta_sr`` is positive but fewer than two clips are unlabeled:
            the fit falls back to supervised-only (``semi_supervised_ = False``).
        ConvergenceWarning
            When a reconstruction or the trace-ratio solver does not converge.
        """
        self._validate_params()
        X, y = validate_data(self, X, y, ensure_min_samples=2, dtype=np.float64)
        if shared is not None and not isinstance(shared, SharedTerms):
            raise ValueError(f"shared={shared!r} must be a SharedTerms or None")
        warm = shared is not None
        cache = (shared if warm else SharedTerms())._bind(X, y, frame_sketches)
        progress = self.progress
        timings: dict[str, float] = {}
        clock = time.perf_counter()
        labeled, codes, classes = split_labeled(y)
        n_labeled = int(labeled.sum())
        n_unlabeled = X.shape[0] - n_labeled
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
        use_g, use_sr = self.beta_g > 0, self.beta_sr > 0
        semi = True
        if (use_g or (use_sr and self.sr_dictionary == "unlabeled")) and n_unlabeled < 2:
            warnings.warn(
                f"beta_g={self.beta_g} and beta_sr={self.beta_sr} need unlabeled clips, but "
                f"y has {n_unlabeled}; fitting the supervised-only metric instead",
                UserWarning,
                stacklevel=2,
            )
            use_g = False
            use_sr = use_sr and self.sr_dictionary == "all"
            semi = False

        report(progress, 0.0, "normalising features")
        scale_key = ("scale", self.norm)
        scale = cache.get(
            scale_key, lambda: fit_feature_scale(X, self.norm, frame_sketches, frame_counts)
        )
        timings["normalise"] = time.perf_counter() - clock

        report(progress, 0.02, "reducing to the data span")
        clock = time.perf_counter()
        Xn = cache.get(  # (n_clips, n_features); a pre-scaled X (norm "none") is not copied
            (*scale_key, "X"), lambda: X if np.all(scale == 1.0) else X * scale
        )
        span_key = (*scale_key, "span", self.max_rank)
        basis, reduced = cache.get(span_key, lambda: _span(Xn, self.max_rank))
        r = basis.shape[1]  # reduced: (n_clips, r), the clips in the span's coordinates
        timings["svd"] = time.perf_counter() - clock
        n_components = self._resolve_n_components(X.shape[1], r, n_labeled)

        lab_idx, unl_idx = np.flatnonzero(labeled), np.flatnonzero(~labeled)
        lab_codes = codes[lab_idx]
        cap = self.max_unlabeled
        if cap is not None and len(unl_idx) > cap:
            # a fixed random subset (seed 0): the reconstructions' cost stops growing with N
            unl_idx = np.sort(check_random_state(0).choice(unl_idx, cap, replace=False))
        self.n_nonzero_ = {}
        clock = time.perf_counter()
        group = None
        if use_g:
            report(progress, 0.1, "group lasso over the unlabeled clips")
            group_key = (*span_key, "group", self.rho_g, self.residuals, cap)
            group = cache.get(
                group_key,
                lambda: _group_term(
                    Xn,
                    basis,
                    lab_idx,
                    unl_idx,
                    lab_codes,
                    self.rho_g,
                    self.residuals,
                    _sub_progress(progress, 0.1, 0.4, "group lasso"),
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
        timings["group_lasso"] = time.perf_counter() - clock

        clock = time.perf_counter()
        sparse = None
        if use_sr:
            report(progress, 0.4, "sparse coding")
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
            sparse_key = (
                *span_key,
                "sparse",
                self.rho_s,
                self.residuals,
                self.positive,
                self.sr_dictionary,
                (self.rho_g if exclude else None),
                cap,
            )
            sparse = cache.get(
                sparse_key,
                lambda: _sparse_term(
                    Xn,
                    basis,
                    atom_idx,
                    target_idx,
                    self.rho_s,
                    self.residuals,
                    self.positive,
                    _sub_progress(progress, 0.4, 0.8, "sparse coding"),
                ),
            )
            nnz_mean = float(sparse.result.nnz.mean()) if sparse.n_targets else 0.0
            self.n_nonzero_["sparse_nnz_mean"] = nnz_mean
            self.n_nonzero_["sparse_targets"] = sparse.n_targets
            log.info("sparse coding: %d targets, mean nnz %.1f", sparse.n_targets, nnz_mean)
        timings["sparse_coding"] = time.perf_counter() - clock

        report(progress, 0.8, "building A and B")
        clock = time.perf_counter()
        mean = self.term_scaling == "mean"
        s_sim, s_dis, data = cache.get(
            (*span_key, "pairs"), lambda: _pair_scatters(reduced, lab_idx, lab_codes, classes)
        )
        n_diff_pairs = n_labeled * (n_labeled - 1) // 2 - n_same_pairs
        A = s_dis / n_diff_pairs if mean else s_dis
        terms = {"S_sim": self.beta_s * (s_sim / n_same_pairs if mean else s_sim)}
        if group is not None:
            terms["S_G"] = self.beta_g * group.scatter / (n_labeled if mean else 1)
        if sparse is not None and sparse.n_targets:
            terms["S_Sr"] = self.beta_sr * sparse.scatter / (sparse.n_targets if mean else 1)
        B_unreg = sum(terms.values())
        B, mu = add_ridge(B_unreg, self.ridge)
        timings["products"] = time.perf_counter() - clock

        report(progress, 0.85, "solving the trace ratio")
        clock = time.perf_counter()
        start = cache.last_ratio.get(span_key) if warm else None
        result = trace_ratio(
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
        if np.isfinite(result.ratio):
            cache.last_ratio[span_key] = result.ratio
        timings["trace_ratio"] = time.perf_counter() - clock
        W = result.components  # (r, n_components)

        self.components_ = (basis @ W).T  # (n_components, n_features)
        self.feature_scale_ = scale
        self.n_components_ = n_components
        self.ratio_ = result.ratio
        self.n_iter_ = result.n_iter
        self.solver_ = result.method
        self.classes_ = classes
        self.rank_ = r
        self.ridge_mu_ = mu
        self.semi_supervised_ = semi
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
        report(progress, 1.0, "done")
        return self

    def _resolve_n_components(self, n_features: int, r: int, n_labeled: int) -> int:
        if r < 2:
            raise ValueError(
                f"the training data span has rank r={r} (n_features={n_features}); the "
                "metric needs r >= 2"
            )
        if self.n_components is None:
            return int(max(1, min(n_labeled - 1 + _EXTRA_COMPONENTS, r // 2)))
        if self.n_components > n_features:
            raise ValueError(f"n_components={self.n_components} exceeds n_features={n_features}")
        if self.n_components >= r:
            raise ValueError(
                f"n_components={self.n_components} must be below the rank r={r} of the "
                f"training data (n_features={n_features}): W needs d' < r"
            )
        return int(self.n_components)


def _class_means(X: np.ndarray, codes: np.ndarray, n_classes: int) -> np.ndarray:
    """Per-class means of the rows of ``X``; shape (n_classes, n_columns)."""
    sums = np.zeros((n_classes, X.shape[1]))
    np.add.at(sums, codes, X)
    return sums / np.bincount(codes, minlength=n_classes)[:, None]


def _sub_progress(progress, start: float, stop: float, what: str):
    """Map a sub-step's own (fraction, message) onto ``[start, stop]`` of the whole fit."""
    if progress is None:
        return None

    def forward(fraction: float, message: str) -> None:
        report(progress, start + (stop - start) * fraction, message)

    return forward


# --------------------------------------------------------------------------------------------
# Work that does not depend on the beta weights
# --------------------------------------------------------------------------------------------


class SharedTerms:
    """What fits of :class:`SemiSupervisedTraceRatio` on one training set have in common.

    Only ``B``'s weights (``beta_s``, ``beta_g``, ``beta_sr``), the ridge and the solver's
    settings leave the normalisation, the span, the pair scatters and the group-lasso and
    sparse-coding residual scatters unchanged: a model-selection grid over the weights computes
    them once (docs/BENCHMARKS.md, "Training job"). Pass one instance as ``shared`` to every
    ``fit`` on the same ``X``, ``y`` and sketches; entries are keyed by the parameters they
    depend on, so fits with other ``norm``, ``max_rank``, ``rho_g``... add their own.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = np.abs(rng.normal(size=(60, 8))) + np.repeat(np.eye(3, 8) * 3, 20, axis=0)
    >>> y = np.repeat([0, 1, 2], 20); y[::2] = -1
    >>> shared = SharedTerms()
    >>> a = SemiSupervisedTraceRatio(2, norm="none").fit(X, y, shared=shared)
    >>> len(shared.keys())  # scale, scaled X, span, group lasso, sparse coding, pair scatters
    6
    >>> b = SemiSupervisedTraceRatio(2, norm="none", beta_sr=0.3).fit(X, y, shared=shared)
    >>> len(shared.keys())  # b reused all six
    6
    """

    def __init__(self) -> None:
        self._store: dict[tuple, Any] = {}
        self._data: tuple[np.ndarray, np.ndarray, Any] | None = None
        self.last_ratio: dict[tuple, float] = {}

    def keys(self) -> list[tuple]:
        """Return the keys of the terms held so far.

        Returns
        -------
        list of tuple
        """
        return list(self._store)

    def clear(self) -> None:
        """Drop every term and the training set they belong to (to free their memory)."""
        self._store.clear()
        self._data = None
        self.last_ratio.clear()

    def _bind(self, X: np.ndarray, y: np.ndarray, frame_sketches: Any) -> SharedTerms:
        if self._data is None:
            self._data = (X, np.asarray(y), frame_sketches)
            return self
        X0, y0, sk0 = self._data
        same = (X is X0 or (X.shape == X0.shape and np.array_equal(X, X0))) and np.array_equal(
            np.asarray(y), y0
        )
        if not same or frame_sketches is not sk0:
            raise ValueError(
                "shared holds the terms of another training set (X, y or frame_sketches "
                "differ): use one SharedTerms per training set"
            )
        return self

    def get(self, key: tuple, compute: Callable[[], Any]) -> Any:
        """Return the entry of ``key``, computing it on first use.

        Parameters
        ----------
        key : tuple
            What the entry depends on.
        compute : callable
            Builds the entry.

        Returns
        -------
        object
        """
        if key not in self._store:
            self._store[key] = compute()
        return self._store[key]


@dataclass(frozen=True, eq=False)
class _ResidualTerm:
    """Codes of one reconstruction and the unweighted scatter of its residuals.

    Attributes
    ----------
    result : ReconstructionCodes
    scatter : ndarray of shape (r, r)
        ``R'R`` for the residuals ``R`` (n_targets, r) in the span's coordinates.
    n_targets : int
    """

    result: Any
    scatter: np.ndarray
    n_targets: int


def _span(Xn: np.ndarray, max_rank: int | None) -> tuple[np.ndarray, np.ndarray]:
    basis, _ = reduce_to_span(Xn, max_rank=max_rank)  # (n_features, r)
    return basis, Xn @ basis  # (n_clips, r)


def _group_term(Xn, basis, lab_idx, unl_idx, lab_codes, rho, residuals, progress) -> _ResidualTerm:
    # The codes are those of the whole normalised vectors; only their residuals are projected
    # on the (possibly capped) span. Coding in the capped span instead made the dictionary
    # overcomplete (2500 atoms in 512 dimensions) and the solvers 2.5x slower (measured).
    atoms, targets = Xn[unl_idx], Xn[lab_idx]
    result = group_lasso_codes(
        atoms, targets, lab_codes, rho=rho, residuals=residuals, progress=progress
    )
    return _residual_term(result, atoms, targets, basis)


def _sparse_term(
    Xn, basis, atom_idx, target_idx, rho, residuals, positive, progress
) -> _ResidualTerm:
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
    return _residual_term(result, atoms, targets, basis)


def _residual_term(result, atoms, targets, basis) -> _ResidualTerm:
    """Return the scatter of the residuals ``targets - codes.T @ atoms``, projected on the span."""
    res = (targets - result.codes.T @ atoms) @ basis  # (n_targets, r)
    return _ResidualTerm(result, res.T @ res, len(targets))


def _pair_scatters(reduced, lab_idx, lab_codes, classes):
    """Unweighted same-class and different-class pair scatters, and the centred data."""
    lab = reduced[lab_idx]  # (n_labeled, r)
    n_labeled = len(lab_idx)
    class_sizes = np.bincount(lab_codes, minlength=len(classes))
    centred = lab - _class_means(lab, lab_codes, len(classes))[lab_codes]
    f_sim = np.sqrt(class_sizes[lab_codes])[:, None] * centred  # (n_labeled, r)
    f_tot = np.sqrt(n_labeled) * (lab - lab.mean(axis=0))
    s_sim = f_sim.T @ f_sim  # (r, r)
    s_dis = f_tot.T @ f_tot - s_sim
    return s_sim, s_dis, reduced - reduced.mean(axis=0)
