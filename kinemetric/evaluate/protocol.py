"""The stratified split of METHOD.md sec 10.1 and 10.3: queries, search database, training set.

Per class with ``n`` clips (rounding half up, so 0.5 becomes 1):

- ``n_Q = max(1, round(0.1 n))`` queries;
- ``n_DB = floor((n - n_Q) / 2)`` database clips;
- ``n_TRAIN = n - n_Q - n_DB`` training clips;
- of a labeled class, ``round(0.4 n_TRAIN)`` training clips are labeled; the others and all training
  clips of the unlabeled-only classes form the unlabeled part.

The labeled classes are drawn uniformly, ``round(40/52 * n_classes)`` of them (the paper's 40 of 52;
22 of the dev set's 29). Each seed redraws classes and splits; a seed always gives the same split.

Examples
--------
>>> split_sizes(20)
ClassSizes(n_query=2, n_database=9, n_train=9, n_labeled=4)
>>> split_sizes(6)
ClassSizes(n_query=1, n_database=2, n_train=3, n_labeled=1)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "LABELED_CLASS_FRACTION",
    "LABELED_FRACTION",
    "PAPER_SEEDS",
    "QUERY_FRACTION",
    "UNLABELED",
    "ClassSizes",
    "Split",
    "encode_labels",
    "round_half_up",
    "split_sizes",
    "stratified_split",
]

QUERY_FRACTION = 0.1
LABELED_FRACTION = 0.4
LABELED_CLASS_FRACTION = 40 / 52
PAPER_SEEDS: tuple[int, ...] = (0, 1, 2, 3, 4)
UNLABELED = -1


class ClassSizes(NamedTuple):
    """How one class of ``n`` clips is divided."""

    n_query: int
    n_database: int
    n_train: int
    n_labeled: int


def round_half_up(value: float) -> int:
    """Round to the nearest integer, halves upwards (Python's ``round`` rounds halves to even).

    Parameters
    ----------
    value : float
        A non-negative number.

    Returns
    -------
    int
        ``floor(value + 0.5)``.

    Examples
    --------
    >>> round_half_up(0.5), round_half_up(2.5), round(2.5)
    (1, 3, 2)
    """
    return math.floor(value + 0.5)


def split_sizes(
    n: int,
    *,
    query_fraction: float = QUERY_FRACTION,
    labeled_fraction: float = LABELED_FRACTION,
) -> ClassSizes:
    """Divide a class of ``n`` clips into queries, database, training and labeled counts.

    Parameters
    ----------
    n : int
        Clips of the class (at least 1).
    query_fraction : float, default=0.1
        Share of the class used as queries (at least one query).
    labeled_fraction : float, default=0.4
        Share of the training clips that is labeled when the class is a labeled class.

    Returns
    -------
    ClassSizes
        ``n_query + n_database + n_train == n``; ``n_labeled <= n_train``.
    """
    if n < 1:
        raise ValueError(f"n={n}: a class needs at least one clip")
    n_query = min(n, max(1, round_half_up(query_fraction * n)))
    n_database = (n - n_query) // 2
    n_train = n - n_query - n_database
    n_labeled = min(n_train, round_half_up(labeled_fraction * n_train))
    return ClassSizes(n_query, n_database, n_train, n_labeled)


@dataclass(frozen=True, eq=False)
class Split:
    """One draw of the protocol: which clips are queries, database, training, labeled.

    Attributes
    ----------
    seed : int
        The seed that drew it.
    classes : ndarray of shape (n_classes,)
        Every class, sorted.
    labeled_classes : ndarray of shape (n_labeled_classes,)
        The classes drawn as labeled, sorted; the others are the unlabeled-only classes.
    query, database, train : ndarray of int
        Sorted clip indices of the three disjoint parts; together they cover every clip.
    labeled : ndarray of int
        Sorted indices of the labeled training clips (a subset of ``train``).
    """

    seed: int
    classes: NDArray
    labeled_classes: NDArray
    query: NDArray[np.intp]
    database: NDArray[np.intp]
    train: NDArray[np.intp]
    labeled: NDArray[np.intp]

    @property
    def unlabeled(self) -> NDArray[np.intp]:
        """Sorted indices of the training clips whose labels the learner does not see."""
        return np.setdiff1d(self.train, self.labeled)

    @property
    def unlabeled_only_classes(self) -> NDArray:
        """The classes none of whose clips is labeled, sorted."""
        return np.setdiff1d(self.classes, self.labeled_classes)

    def training_targets(
        self, codes: ArrayLike, *, transductive: bool = False
    ) -> NDArray[np.int64]:
        """Targets ``y`` for the learner: class codes of labeled clips, ``-1`` elsewhere.

        Parameters
        ----------
        codes : array-like of int, shape (n_clips,)
            Non-negative integer class code of every clip of the data set.
        transductive : bool, default=False
            Append the database clips (all unlabeled) after the training clips, as a service that
            trains on every clip it holds (METHOD.md sec 5.4, "trans").

        Returns
        -------
        ndarray of int, shape (n_train,) or (n_train + n_db,)
            In the order of :meth:`training_indices`.
        """
        codes = np.asarray(codes, dtype=np.int64)
        y = np.full(self.train.size, UNLABELED, dtype=np.int64)
        is_labeled = np.isin(self.train, self.labeled)
        y[is_labeled] = codes[self.train[is_labeled]]
        if transductive:
            y = np.concatenate([y, np.full(self.database.size, UNLABELED, dtype=np.int64)])
        return y

    def training_indices(self, *, transductive: bool = False) -> NDArray[np.intp]:
        """Clip indices the learner is fitted on.

        Parameters
        ----------
        transductive : bool, default=False
            Also the database clips, after the training clips.

        Returns
        -------
        ndarray of int
            ``train``, or ``train`` followed by ``database``.
        """
        if transductive:
            return np.concatenate([self.train, self.database])
        return self.train

    def describe(self) -> dict[str, int]:
        """Return the sizes of the parts, for logs and reports.

        Returns
        -------
        dict
            Counts of queries, database, training, labeled and unlabeled clips, and of classes.
        """
        return {
            "n_query": int(self.query.size),
            "n_database": int(self.database.size),
            "n_train": int(self.train.size),
            "n_labeled": int(self.labeled.size),
            "n_unlabeled": int(self.train.size - self.labeled.size),
            "n_classes": int(self.classes.size),
            "n_labeled_classes": int(self.labeled_classes.size),
        }


def stratified_split(
    labels: ArrayLike,
    seed: int,
    *,
    query_fraction: float = QUERY_FRACTION,
    labeled_fraction: float = LABELED_FRACTION,
    labeled_class_fraction: float = LABELED_CLASS_FRACTION,
) -> Split:
    """Draw the split of METHOD.md sec 10.1 (stratified by class) for one seed.

    Parameters
    ----------
    labels : array-like, shape (n_clips,)
        Class of every clip (any hashable, sortable values).
    seed : int
        Seed of the draw (the protocol uses 0..4).
    query_fraction : float, default=0.1
        Per-class share of queries; METHOD.md sec 5.4's prototype used 0.2.
    labeled_fraction : float, default=0.4
        Share of a labeled class's training clips that is labeled.
    labeled_class_fraction : float, default=40/52
        Share of classes drawn as labeled.

    Returns
    -------
    Split
        Deterministic in ``seed``.

    Examples
    --------
    >>> split = stratified_split(["a"] * 10 + ["b"] * 10, seed=0, labeled_class_fraction=0.5)
    >>> split.describe()["n_query"], len(split.labeled_classes)
    (2, 1)
    """
    labels = np.asarray(labels)
    if labels.ndim != 1 or labels.size == 0:
        raise ValueError(f"labels must be a non-empty 1-D array, got shape {labels.shape}")
    if not 0.0 <= labeled_class_fraction <= 1.0:
        raise ValueError(f"labeled_class_fraction={labeled_class_fraction} must be in [0, 1]")
    rng = np.random.default_rng(seed)
    classes = np.unique(labels)
    n_labeled_classes = round_half_up(labeled_class_fraction * classes.size)
    labeled_classes = np.sort(rng.choice(classes, size=n_labeled_classes, replace=False))
    is_labeled_class = set(labeled_classes.tolist())
    parts: dict[str, list[NDArray[np.intp]]] = {k: [] for k in ("q", "db", "train", "lab")}
    for cls in classes:
        members = rng.permutation(np.flatnonzero(labels == cls))
        sizes = split_sizes(
            members.size, query_fraction=query_fraction, labeled_fraction=labeled_fraction
        )
        n_q, n_db = sizes.n_query, sizes.n_database
        parts["q"].append(members[:n_q])
        parts["db"].append(members[n_q : n_q + n_db])
        train = members[n_q + n_db :]
        parts["train"].append(train)
        if cls in is_labeled_class:
            parts["lab"].append(train[: sizes.n_labeled])
    return Split(
        seed=int(seed),
        classes=classes,
        labeled_classes=labeled_classes,
        query=np.sort(np.concatenate(parts["q"])),
        database=np.sort(np.concatenate(parts["db"])),
        train=np.sort(np.concatenate(parts["train"])),
        labeled=np.sort(np.concatenate(parts["lab"] or [np.empty(0, dtype=np.intp)])),
    )


def encode_labels(labels: ArrayLike) -> tuple[NDArray, NDArray[np.int64]]:
    """Map class labels to integer codes ``0..n_classes-1`` in sorted order.

    Parameters
    ----------
    labels : array-like, shape (n_clips,)
        Class of every clip.

    Returns
    -------
    classes : ndarray of shape (n_classes,)
        Sorted classes; ``classes[codes]`` gives the labels back.
    codes : ndarray of int, shape (n_clips,)
        Code of every clip.
    """
    classes, codes = np.unique(np.asarray(labels), return_inverse=True)
    return classes, codes.astype(np.int64)
