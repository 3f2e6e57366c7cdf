"""The terms of the trace-ratio problem that do not depend on the ``beta`` weights.

:class:`~kinemetric.learn.trace_ratio.SemiSupervisedTraceRatio` builds ``A`` and ``B`` (METHOD.md
secs 5-7) from the span of the normalised training clips (:func:`span_coordinates`), the
same-class and different-class pair scatters of the labeled clips (:func:`pair_scatters`) and the
scatters of the group-lasso and sparse-coding residuals (:func:`residual_term`), all ``r x r`` in
the span's coordinates. :class:`SharedTerms` keeps them across the fits of a model-selection grid.
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from kinemetric.learn.solver import reduce_to_span

__all__ = [
    "FeedbackPairs",
    "ResidualTerm",
    "SharedTerms",
    "link_scatter",
    "pair_scatters",
    "residual_term",
    "span_coordinates",
]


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
    >>> from kinemetric.learn.trace_ratio import SemiSupervisedTraceRatio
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
class ResidualTerm:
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


def span_coordinates(Xn: np.ndarray, max_rank: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal basis of the span of ``Xn`` and the clips in its coordinates.

    Parameters
    ----------
    Xn : ndarray of shape (n_clips, n_features)
        Normalised training clips.
    max_rank : int or None
        Cap on ``r`` (see :func:`~kinemetric.learn.solver.reduce_to_span`).

    Returns
    -------
    basis : ndarray of shape (n_features, r)
    reduced : ndarray of shape (n_clips, r)
    """
    basis, _ = reduce_to_span(Xn, max_rank=max_rank)  # (n_features, r)
    return basis, Xn @ basis  # (n_clips, r)


def residual_term(result, atoms, targets, basis) -> ResidualTerm:
    """Return the scatter of the residuals ``targets - codes.T @ atoms``, projected on the span."""
    res = (targets - result.codes.T @ atoms) @ basis  # (n_targets, r)
    return ResidualTerm(result, res.T @ res, len(targets))


def pair_scatters(reduced, lab_idx, lab_codes, classes):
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


def _class_means(X: np.ndarray, codes: np.ndarray, n_classes: int) -> np.ndarray:
    """Per-class means of the rows of ``X``; shape (n_classes, n_columns)."""
    sums = np.zeros((n_classes, X.shape[1]))
    np.add.at(sums, codes, X)
    return sums / np.bincount(codes, minlength=n_classes)[:, None]


@dataclass(frozen=True, eq=False)
class FeedbackPairs:
    """Checked must-link and cannot-link pairs of one fit (METHOD.md sec 5.7).

    Attributes
    ----------
    must_link, cannot_link : ndarray of shape (n_pairs, 2)
        Row indices into the training ``X``, int64, each row ``i < j``, sorted, no repeats.
    """

    must_link: np.ndarray
    cannot_link: np.ndarray

    @classmethod
    def of(cls, must_link, cannot_link, n_clips: int) -> FeedbackPairs:
        """Check and normalise the pairs given to ``fit``.

        Parameters
        ----------
        must_link, cannot_link : array-like of shape (n_pairs, 2) or None
            Index pairs into the ``n_clips`` training rows.
        n_clips : int

        Returns
        -------
        FeedbackPairs

        Raises
        ------
        ValueError
            For a shape other than (n_pairs, 2), a non-integer or out-of-range index, a clip
            paired with itself, or a pair that is both must-link and cannot-link.
        """
        ml = _normalised_pairs(must_link, "must_link", n_clips)
        cl = _normalised_pairs(cannot_link, "cannot_link", n_clips)
        if len(ml) and len(cl):
            both = _common_rows(ml, cl)
            if len(both):
                i, j = (int(v) for v in both[0])
                raise ValueError(
                    f"{len(both)} pair(s) are both must_link and cannot_link, e.g. ({i}, {j}): "
                    "decide which before fitting"
                )
        return cls(ml, cl)

    def applied(self, weight: float) -> dict[str, float | int]:
        """Return the counts and weight the fit used, for ``fitted_config_`` (0: unused)."""
        used = float(weight) > 0 and bool(len(self.must_link) or len(self.cannot_link))
        return {
            "feedback_weight": float(weight) if used else 0.0,
            "n_must_link": int(len(self.must_link)) if used else 0,
            "n_cannot_link": int(len(self.cannot_link)) if used else 0,
        }


def link_scatter(reduced: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """Unweighted scatter of the differences of the given pairs of clips.

    Parameters
    ----------
    reduced : ndarray of shape (n_clips, r)
        The training clips in the span's coordinates.
    pairs : ndarray of shape (n_pairs, 2)
        Row indices into ``reduced``.

    Returns
    -------
    ndarray of shape (r, r)
        ``sum over (i, j) of (x_i - x_j)(x_i - x_j)'``.
    """
    diff = reduced[pairs[:, 0]] - reduced[pairs[:, 1]]  # (n_pairs, r)
    return diff.T @ diff


def _normalised_pairs(pairs, name: str, n_clips: int) -> np.ndarray:
    """Return ``pairs`` as sorted unique ``(i, j)`` rows with ``i < j``; check every index."""
    if pairs is None:
        return np.empty((0, 2), dtype=np.int64)
    arr = np.asarray(pairs)
    if arr.size == 0:
        return np.empty((0, 2), dtype=np.int64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name} must have shape (n_pairs, 2), got {arr.shape}")
    if arr.dtype.kind not in "iu" and (
        arr.dtype.kind == "b" or not all(isinstance(v, numbers.Integral) for v in arr.flat)
    ):
        raise ValueError(f"{name} must hold integer row indices, got dtype {arr.dtype}")
    arr = arr.astype(np.int64)
    bad = (arr < 0) | (arr >= n_clips)
    if bad.any():
        row = int(np.flatnonzero(bad.any(axis=1))[0])
        raise ValueError(
            f"{name}[{row}]={arr[row].tolist()} is out of range for X with {n_clips} rows"
        )
    same = arr[:, 0] == arr[:, 1]
    if same.any():
        row = int(np.flatnonzero(same)[0])
        raise ValueError(f"{name}[{row}] pairs clip {int(arr[row, 0])} with itself")
    return np.unique(np.sort(arr, axis=1), axis=0)


def _common_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rows present in both ``(n, 2)`` arrays."""
    joined = np.concatenate([a, b])
    rows, counts = np.unique(joined, axis=0, return_counts=True)
    return rows[counts > 1]  # each array holds unique rows, so a repeat is in both
