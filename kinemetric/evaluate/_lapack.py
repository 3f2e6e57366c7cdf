"""Adapter: let the trace-ratio solver survive LAPACK's MRRR eigensolver failing.

``kinemetric.learn.trace_ratio`` asks ``scipy.linalg.eigh`` for subsets of eigenpairs with the
MRRR driver (``driver="evr"``, also scipy's default for a ``subset_by_index``). On some matrices
with tight eigenvalue clusters (the ridge-degenerate eigenspace of a supervised-only fit is one)
LAPACK's ``dsyevr`` stops with "Internal Error" and ``dsyevx`` with "eigenvectors failed to
converge", while the divide-and-conquer driver (``evd``) on the full matrix succeeds. Seen on the
dev set (supervised fits, several seeds, one BLAS thread) and on a 30 x 30 synthetic case.

Until the learner falls back by itself, :func:`install` points the solver module's ``scipy`` at a
thin proxy whose ``linalg.eigh`` retries a failed subset decomposition with a full ``evd`` one and
returns the same subset (eigenvalues ascending, as scipy does). Every other attribute is scipy's
own, and results are unchanged whenever the first call succeeds. It is installed once per process.
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

import numpy as np
import scipy
import scipy.linalg

__all__ = ["install", "robust_eigh"]

log = logging.getLogger(__name__)


def robust_eigh(a, b=None, **kwargs: Any):
    """Call ``scipy.linalg.eigh``; if a subset decomposition fails, take it from a full ``evd``.

    Parameters
    ----------
    a : ndarray of shape (n, n)
        Symmetric matrix.
    b : ndarray of shape (n, n), optional
        Generalised problem matrix (no fallback for it).
    **kwargs
        As ``scipy.linalg.eigh``.

    Returns
    -------
    As ``scipy.linalg.eigh``.
    """
    try:
        return scipy.linalg.eigh(a, b, **kwargs)
    except np.linalg.LinAlgError as exc:
        subset = kwargs.get("subset_by_index")
        if b is not None or subset is None or kwargs.get("overwrite_a"):
            raise
        log.info("eigh subset %s failed (%s); full evd decomposition instead", subset, exc)
        lo, hi = int(subset[0]), int(subset[1])
        full = {k: v for k, v in kwargs.items() if k not in ("subset_by_index", "driver")}
        result = scipy.linalg.eigh(a, driver="evd", **full)
        if kwargs.get("eigvals_only"):
            return result[lo : hi + 1]
        vals, vecs = result
        return vals[lo : hi + 1], vecs[:, lo : hi + 1]


class _Linalg:
    eigh = staticmethod(robust_eigh)

    def __getattr__(self, name: str) -> Any:
        return getattr(scipy.linalg, name)


class _Scipy:
    linalg = _Linalg()

    def __getattr__(self, name: str) -> Any:
        return getattr(scipy, name)


def install() -> None:
    """Give ``kinemetric.learn.trace_ratio`` the ``evd`` fallback (once per process)."""
    module = importlib.import_module("kinemetric.learn.trace_ratio")
    if not isinstance(getattr(module, "scipy", None), _Scipy):
        module.scipy = _Scipy()
