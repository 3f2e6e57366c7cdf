"""What a training snapshot leaves out before the fit: unlabeled long takes (METHOD.md sec 5.9).

A long take (minutes of an actor chaining many motions) held as an unlabeled clip "contains" every
class: the group-lasso and sparse-coding terms of the semi-supervised learner rebuild any labeled
clip from it, and the learned ``W`` pulls labeled clips towards it, so the takes become hubs of
whole-clip search (docs/RESULTS.md, "Long takes as unlabeled training clips"). A take is searched
by its segments (its windows), not as a clip; the training snapshot leaves out the unlabeled
clips much longer than every labeled one (:func:`long_unlabeled`), and says so in the model's
report.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from kinemetric.evaluate.selection import is_unlabeled

__all__ = ["LONG_TAKE_FACTOR", "LongUnlabeled", "long_unlabeled"]

LONG_TAKE_FACTOR = 2.5
"""An unlabeled clip longer than this many times the longest labeled clip is left out."""


@dataclass(frozen=True, eq=False)
class LongUnlabeled:
    """The unlabeled clips a snapshot leaves out for their length.

    Attributes
    ----------
    mask : ndarray of bool, shape (n_clips,)
        True for a clip left out.
    threshold_s : float or None
        Duration in seconds above which an unlabeled clip is left out; None without labeled
        clips (nothing is left out then).
    longest_labeled_s : float or None
        The longest labeled clip's duration in seconds.
    factor : float
        The factor applied to it.
    """

    mask: NDArray[np.bool_]
    threshold_s: float | None
    longest_labeled_s: float | None
    factor: float

    @property
    def n_left_out(self) -> int:
        """How many clips are left out."""
        return int(np.count_nonzero(self.mask))


def long_unlabeled(
    durations_s: ArrayLike, y: ArrayLike, *, factor: float = LONG_TAKE_FACTOR
) -> LongUnlabeled:
    """Mark the unlabeled clips longer than ``factor`` times the longest labeled clip.

    Parameters
    ----------
    durations_s : array-like of shape (n_clips,)
        Each clip's duration in seconds; a NaN duration (unknown) never qualifies.
    y : array-like, shape (n_clips,)
        Labels, ``-1`` (or ``"-1"``) for unlabeled clips.
    factor : float, default LONG_TAKE_FACTOR
        Multiple of the longest labeled clip beyond which an unlabeled clip is a take.

    Returns
    -------
    LongUnlabeled
        The mask (all False without labeled clips) and the threshold.

    Examples
    --------
    >>> out = long_unlabeled([2.0, 5.0, 9.0, 30.0, 11.0], [0, 1, -1, -1, 1])
    >>> out.mask.tolist(), out.threshold_s
    ([False, False, False, True, False], 27.5)
    """
    d = np.asarray(durations_s, dtype=np.float64)
    unlabeled = is_unlabeled(y)
    if d.shape != unlabeled.shape:
        raise ValueError(f"durations_s has shape {d.shape} but y has {unlabeled.shape}")
    if not (np.isfinite(factor) and factor >= 1.0):
        raise ValueError(f"factor={factor!r} must be a finite number >= 1")
    labeled = d[~unlabeled & np.isfinite(d)]
    if labeled.size == 0:
        return LongUnlabeled(np.zeros(d.shape, dtype=bool), None, None, float(factor))
    longest = float(labeled.max())
    threshold = float(factor) * longest
    with np.errstate(invalid="ignore"):
        mask = unlabeled & (d > threshold)  # NaN compares False
    return LongUnlabeled(mask, threshold, longest, float(factor))
