"""Adapter: let the trace-ratio solver survive LAPACK's MRRR eigensolver failing.

``kinemetric.learn.trace_ratio`` asks ``scipy.linalg.eigh`` for the top ``d'`` eigenpairs with the
MRRR driver (``driver="evr"``, also scipy's default for a ``subset_by_index``). On some matrices
with tight eigenvalue clusters (the ridge-degenerate eigenspace of a supervised-only fit is one)
LAPACK's ``dsyevr`` stops with "Internal Error" and ``dsyevx`` with "eigenvectors failed to
converge", while the divide-and-conquer driver (``evd``) on the full matrix succeeds. This was seen
on the dev set (supervised, seed 0, one BLAS thread) and on a 30 x 30 synthetic case.

Until the learner falls back by itself, :func:`install` wraps the solver's two subset calls
(``_top_eigh`` and ``_f``) so that a ``LinAlgError`` is retried with a full ``evd``
decomposition, of which the same subset is taken. Results are unchanged whenever ``evr``
succeeds. The wrap is idempotent and process-wide.
"""

from __future__ import annotations

import functools
import importlib
import logging

import numpy as np
import scipy.linalg

__all__ = ["install"]

log = logging.getLogger(__name__)

_MARK = "_kinemetric_evd_fallback"


def _top_eigh_evd(M: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    vals, vecs = scipy.linalg.eigh(M, driver="evd")  # ascending
    return vals[::-1][:k], vecs[:, ::-1][:, :k]


def _with_fallback(original, fallback, what: str):
    @functools.wraps(original)
    def wrapped(*args, **kwargs):
        try:
            return original(*args, **kwargs)
        except np.linalg.LinAlgError as exc:
            log.info("%s: LAPACK subset eigensolver failed (%s); full evd decomposition", what, exc)
            return fallback(*args, **kwargs)

    setattr(wrapped, _MARK, True)
    return wrapped


def install() -> None:
    """Wrap the trace-ratio solver's subset eigensolvers with the ``evd`` fallback (once)."""
    module = importlib.import_module("kinemetric.learn.trace_ratio")
    top = getattr(module, "_top_eigh", None)
    f = getattr(module, "_f", None)
    if top is not None and not getattr(top, _MARK, False):
        module._top_eigh = _with_fallback(top, _top_eigh_evd, "trace ratio top eigenpairs")
    if f is not None and not getattr(f, _MARK, False):

        def _f_evd(A, B, lam, k):
            vals = scipy.linalg.eigh(A - lam * B, eigvals_only=True, driver="evd")
            return float(np.sort(vals)[::-1][:k].sum())

        module._f = _with_fallback(f, _f_evd, "trace ratio f(lambda)")
