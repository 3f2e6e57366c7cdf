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
import warnings
from dataclasses import dataclass

import numpy as np
from sklearn.exceptions import ConvergenceWarning
from sklearn.utils.extmath import randomized_svd

from kinemetric.learn import _linalg

__all__ = [
    "INITS",
    "TraceRatioResult",
    "add_ridge",
    "reduce_to_span",
    "trace_ratio",
]

log = logging.getLogger(__name__)

INITS = ("zero", "ratio_trace")  # the starts of the Newton iteration (``init``)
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
    if init not in INITS:
        raise ValueError(f"init={init!r} must be one of {INITS}")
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
