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

from kinemetric.learn.base import split_labeled
from kinemetric.learn.solver import reduce_to_span

__all__ = [
    "AUGMENT_TERMS",
    "AugmentedPoints",
    "AugmentedSamples",
    "FeedbackPairs",
    "augmented_pair_scatters",
    "ResidualTerm",
    "SharedTerms",
    "link_scatter",
    "pair_scatters",
    "weighted_pair_scatters",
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


def weighted_pair_scatters(
    points: np.ndarray, codes: np.ndarray, weights: np.ndarray, n_classes: int
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Same-class and different-class pair scatters of weighted labeled points, and pair counts.

    A pair ``(i, j)`` counts ``v_i v_j`` times: ``S_sim = sum over i < j of one class of
    v_i v_j (x_i - x_j)(x_i - x_j)'``, which is ``V_c sum_i v_i (x_i - m_c)(x_i - m_c)'`` per
    class (``V_c`` the class's weight, ``m_c`` its weighted mean), and ``S_dis`` the same over
    pairs of two classes. With every weight 1 these are :func:`pair_scatters`' (to round-off).

    Parameters
    ----------
    points : ndarray of shape (n_points, r)
        Labeled points in the span's coordinates (clips, then augmented samples).
    codes : ndarray of int of shape (n_points,)
        Class of each point, in ``[0, n_classes)``.
    weights : ndarray of shape (n_points,)
        Non-negative weight of each point.
    n_classes : int

    Returns
    -------
    s_sim, s_dis : ndarray of shape (r, r)
    n_same, n_diff : float
        Weighted pair counts ``sum v_i v_j`` over the same-class and different-class pairs.
    """
    v = np.asarray(weights, dtype=np.float64)
    class_w = np.bincount(codes, weights=v, minlength=n_classes)  # V_c
    sums = np.zeros((n_classes, points.shape[1]))
    np.add.at(sums, codes, v[:, None] * points)
    means = sums / np.where(class_w > 0, class_w, 1.0)[:, None]
    f_sim = np.sqrt(v * class_w[codes])[:, None] * (points - means[codes])
    total = v.sum()
    f_tot = np.sqrt(v * total)[:, None] * (points - (v @ points) / total)
    s_sim = f_sim.T @ f_sim
    s_dis = f_tot.T @ f_tot - s_sim
    sq = np.bincount(codes, weights=v * v, minlength=n_classes)
    n_same = float(np.sum(class_w**2 - sq) / 2)
    n_diff = float((total**2 - np.sum(v * v)) / 2 - n_same)
    return s_sim, s_dis, n_same, n_diff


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


AUGMENT_TERMS = ("within", "pairs", "between", "source")
"""Where augmented samples enter the pair scatters (``augment_terms``, METHOD.md sec 5.8)."""


@dataclass(frozen=True, eq=False)
class AugmentedPoints:
    """Augmented samples of one fit in the span's coordinates.

    Attributes
    ----------
    coords : ndarray of shape (n_augmented, r)
    codes : ndarray of int64 of shape (n_augmented,)
        Class code of each sample.
    weights : ndarray of shape (n_augmented,)
        Weight of each sample.
    lab_row : ndarray of int64 of shape (n_augmented,)
        Position of each sample's clip among the labeled clips.
    """

    coords: np.ndarray
    codes: np.ndarray
    weights: np.ndarray
    lab_row: np.ndarray


def augmented_pair_scatters(
    lab_points: np.ndarray,
    lab_codes: np.ndarray,
    n_classes: int,
    points: AugmentedPoints,
    clips_only: tuple[np.ndarray, np.ndarray, float, float],
    terms: str,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Pair scatters and pair counts of the labeled clips with augmented samples (sec 5.8).

    Parameters
    ----------
    lab_points : ndarray of shape (n_labeled, r)
        The labeled clips in the span's coordinates.
    lab_codes : ndarray of int of shape (n_labeled,)
    n_classes : int
    points : AugmentedPoints
    clips_only : tuple
        ``(S_sim, S_dis, P_s, P_d)`` of the clips alone.
    terms : {"within", "pairs", "between", "source"}
        ``"within"``: the samples join the same-class scatter (with every clip and sample of
        their class), ``S_dis`` stays the clips'; ``"pairs"``: both; ``"between"``: the
        different-class one only; ``"source"``: ``S_sim`` gains ``v_k (a_k - x_k)(a_k - x_k)'``
        for each sample ``a_k`` and its own clip ``x_k``, and ``P_s`` the weights.

    Returns
    -------
    s_sim, s_dis : ndarray of shape (r, r)
    n_same, n_diff : float
    """
    if terms not in AUGMENT_TERMS:
        raise ValueError(f"augment_terms={terms!r} must be one of {AUGMENT_TERMS}")
    s_sim0, s_dis0, n_same0, n_diff0 = clips_only
    if terms == "source":
        diff = points.coords - lab_points[points.lab_row]
        s_sim = s_sim0 + (points.weights[:, None] * diff).T @ diff
        return s_sim, s_dis0, n_same0 + float(points.weights.sum()), n_diff0
    s_sim, s_dis, n_same, n_diff = weighted_pair_scatters(
        np.concatenate([lab_points, points.coords]),
        np.concatenate([lab_codes, points.codes]),
        np.concatenate([np.ones(len(lab_points)), points.weights]),
        n_classes,
    )
    if terms == "pairs":
        return s_sim, s_dis, n_same, n_diff
    if terms == "between":
        return s_sim0, s_dis, n_same0, n_diff
    return s_sim, s_dis0, n_same, n_diff0


@dataclass(frozen=True, eq=False)
class AugmentedSamples:
    """Checked augmented samples of one fit: parts of labeled clips (METHOD.md sec 5.8).

    Attributes
    ----------
    vectors : ndarray of shape (n_augmented, n_features)
        Raw descriptor vectors, float64.
    source : ndarray of int64 of shape (n_augmented,)
        Row of the training ``X`` (a labeled clip) each sample comes from.
    codes : ndarray of int64 of shape (n_augmented,)
        Class code of each sample (its clip's, as :func:`~kinemetric.learn.base.split_labeled`
        numbers the classes).
    lab_row : ndarray of int64 of shape (n_augmented,)
        Position of each sample's clip among the labeled clips (in row order).
    """

    vectors: np.ndarray
    source: np.ndarray
    codes: np.ndarray
    lab_row: np.ndarray

    @classmethod
    def of(cls, augment, augment_of, X: np.ndarray, y) -> AugmentedSamples:
        """Check the samples given to ``fit`` against its ``X`` and ``y``.

        Raises
        ------
        ValueError
            For samples without ``augment_of`` (or the reverse), another width than ``X``,
            non-finite values, a length mismatch, or a source row out of range or unlabeled.
        """
        n_features = X.shape[1]
        none = np.empty(0, np.int64)
        empty = cls(np.empty((0, n_features)), none, none, none)
        if augment is None and augment_of is None:
            return empty
        if augment is None or augment_of is None:
            raise ValueError("augment and augment_of go together: give both or neither")
        vectors = np.asarray(augment, dtype=np.float64)
        source = np.asarray(augment_of)
        if vectors.size == 0 and source.size == 0:
            return empty
        if vectors.ndim != 2 or vectors.shape[1] != n_features:
            raise ValueError(
                f"augment has shape {vectors.shape}, expected (n_augmented, {n_features})"
            )
        if not np.all(np.isfinite(vectors)):
            raise ValueError("augment holds non-finite values")
        if source.shape != (len(vectors),) or source.dtype.kind not in "iu":
            raise ValueError(
                f"augment_of must be {len(vectors)} integer rows of X, got shape {source.shape} "
                f"and dtype {source.dtype}"
            )
        source = source.astype(np.int64)
        if source.min() < 0 or source.max() >= len(X):
            raise ValueError(f"augment_of holds rows outside X's {len(X)} rows")
        labeled, codes, _ = split_labeled(y)
        if not labeled[source].all():
            row = int(source[~labeled[source]][0])
            raise ValueError(
                f"augment_of names row {row}, an unlabeled clip: augmented samples take their "
                "clip's class"
            )
        lab_row = np.cumsum(labeled) - 1  # a labeled clip's position among the labeled
        return cls(vectors, source, codes[source], lab_row[source])

    def used(self, weight: float) -> bool:
        """Whether the fit uses the samples (some, at a positive weight)."""
        return bool(len(self.vectors)) and float(weight) > 0

    def points(self, scale: np.ndarray, basis: np.ndarray, weight: float) -> AugmentedPoints:
        """Return the samples in the span's coordinates, with their classes and weights.

        The samples of one clip share ``weight`` (each ``weight / n`` for ``n`` samples).
        """
        per_clip = np.bincount(self.source)[self.source]
        return AugmentedPoints(
            (self.vectors * scale) @ basis, self.codes, float(weight) / per_clip, self.lab_row
        )

    def applied(self, weight: float, terms: str) -> dict[str, object]:
        """Return what the fit used, for ``fitted_config_`` (0 samples: unused)."""
        used = self.used(weight)
        return {
            "augment_weight": float(weight) if used else 0.0,
            "augment_terms": terms if used else None,
            "n_augmented": int(len(self.vectors)) if used else 0,
            "n_augmented_clips": int(len(np.unique(self.source))) if used else 0,
        }
