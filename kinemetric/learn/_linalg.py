"""A symmetric eigensolver that survives LAPACK's MRRR driver failing.

The trace-ratio solver asks ``scipy.linalg.eigh`` for subsets of eigenpairs with the MRRR driver
(``driver="evr"``, also scipy's default for ``subset_by_index``). On some matrices with tight
eigenvalue clusters (the ridge-degenerate eigenspace of a supervised-only fit is one) LAPACK's
``dsyevr`` stops with "Internal Error", while the divide-and-conquer driver (``evd``) on the full
matrix succeeds. Seen on the dev set (supervised fits, several seeds, one BLAS thread) and on a
30 x 30 synthetic case.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import scipy.linalg

__all__ = ["eigh"]

log = logging.getLogger(__name__)


def eigh(a, b=None, **kwargs: Any):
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
    As ``scipy.linalg.eigh``: eigenvalues ascending (and eigenvectors as columns), the same subset
    whichever driver computed them.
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
