"""Fit the normalisation scale once and share it between the fits that use the same clips.

Every learner learns its ``feature_scale_`` in ``fit`` from the training clips' sketches
(``norm="global_robust"``), for the VGPD; a richer clip descriptor needs the scale of
:func:`kinemetric.features.descriptor.fit_descriptor_scale`, which only this pre-scaling applies.
That merge of sketches is the most expensive step of a fit at the dev set's size (seconds) and of
a library of a thousand clips (tens of seconds), and it is the same for every method and
configuration fitted on the same clips. So the evaluation computes it once per clip set and norm
with :func:`~kinemetric.features.descriptor.fit_descriptor_scale` and fits the learners on
``X * scale`` with ``norm="none"``, which gives bit-identical embeddings: the learner would
compute ``X * scale`` itself. A model that is kept (the training job's refit) is fitted the same way
and then carries the scale: :meth:`FitInputs.adopt` sets its ``feature_scale_`` to ``scale``, so
``transform`` takes raw descriptor vectors.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemetric.features.descriptor import Descriptor, fit_descriptor_scale, get_descriptor
from kinemetric.learn import fit_feature_scale, make_learner

__all__ = ["FitInputs", "ScaleCache"]


@dataclass(frozen=True, eq=False)
class FitInputs:
    """What to fit a learner on, and how to prepare the clips it then embeds.

    Attributes
    ----------
    X : ndarray of shape (n_clips, n_features)
        Training descriptor vectors, pre-scaled when ``scale`` is set.
    params : dict
        Learner parameters (``norm="none"`` when pre-scaled).
    frame_sketches, frame_counts : ndarray or None
        For the learner's own normalisation; None when pre-scaled.
    scale : ndarray of shape (n_features,) or None
        The scale applied to ``X``.
    """

    X: NDArray[np.float64]
    params: dict[str, Any]
    frame_sketches: NDArray | None
    frame_counts: NDArray | None
    scale: NDArray[np.float64] | None

    def prepare(self, X: NDArray) -> NDArray[np.float64]:
        """Apply the same pre-scaling to clips to embed or rank.

        Parameters
        ----------
        X : ndarray of shape (n_clips, n_features)
            Raw descriptor vectors.

        Returns
        -------
        ndarray of shape (n_clips, n_features)
        """
        X = np.asarray(X, dtype=np.float64)
        return X if self.scale is None else X * self.scale

    def adopt(self, estimator: Any, norm: str | None) -> Any:
        """Make an estimator fitted on these inputs embed raw vectors itself.

        Parameters
        ----------
        estimator : fitted learner
            Fitted on ``self.X`` with ``self.params``.
        norm : str or None
            The norm the caller asked for, restored in the estimator's parameters.

        Returns
        -------
        estimator
            The same object, with ``feature_scale_`` multiplied by ``scale``.
        """
        if self.scale is not None:
            estimator.feature_scale_ = np.asarray(estimator.feature_scale_) * self.scale
            if norm is not None:
                estimator.set_params(norm=norm)
        return estimator


class ScaleCache:
    """Normalisation scales of one set of training clips, by norm mode.

    Parameters
    ----------
    X : ndarray of shape (n_clips, n_features)
        Raw descriptor vectors of the clips the learners are fitted on.
    frame_sketches : ndarray of shape (n_clips, n_levels, 1683) or None
        Their GPD sketches.
    frame_counts : ndarray of shape (n_clips,) or None
        Frames behind each sketch.
    descriptor : str, Descriptor or None, default None
        The descriptor of ``X`` (:func:`kinemetric.features.descriptor.fit_descriptor_scale`);
        None for any other features, scaled as the learners would
        (:func:`kinemetric.learn.fit_feature_scale`).
    """

    def __init__(
        self,
        X: NDArray[np.float64],
        frame_sketches: NDArray | None,
        frame_counts: NDArray | None,
        descriptor: str | Descriptor | None = None,
    ) -> None:
        self.descriptor = None if descriptor is None else get_descriptor(descriptor)
        self.X = X
        self.frame_sketches = frame_sketches
        self.frame_counts = frame_counts
        self._scales: dict[str, NDArray[np.float64]] = {}
        self._scaled: dict[str, NDArray[np.float64]] = {}
        self._parent: ScaleCache | None = None

    def subset(self, index: NDArray[np.intp]) -> ScaleCache:
        """Return the cache of some of these clips that uses these clips' scales.

        Parameters
        ----------
        index : ndarray of int
            Rows of ``X`` to fit on.

        Returns
        -------
        ScaleCache
            Its ``X`` is ``X[index]``; its scales are this cache's (fitted on every clip, once),
            so no sketch is copied.
        """
        child = ScaleCache(self.X[index], None, None, self.descriptor)
        child._parent = self
        return child

    def clear(self) -> None:
        """Drop the clips' arrays (raw, scaled, sketches) held here; the fitted scales stay."""
        self.X = self.X[:0]
        self.frame_sketches = self.frame_counts = None
        self._scaled.clear()

    def fit_inputs(self, learner: str, params: Mapping[str, Any]) -> FitInputs:
        """Return what to fit ``learner`` with ``params`` on, for these clips.

        Parameters
        ----------
        learner : str
            Registry name for :func:`kinemetric.learn.make_learner`.
        params : mapping
            The learner's parameters.

        Returns
        -------
        FitInputs
            Pre-scaled inputs with ``norm="none"`` when the learner has a ``norm`` parameter;
            the raw inputs otherwise.
        """
        norm = make_learner(learner, **params).get_params().get("norm")
        if not isinstance(norm, str):
            return FitInputs(self.X, dict(params), self.frame_sketches, self.frame_counts, None)
        scale = self.scale(norm)
        if norm not in self._scaled:  # one array per norm: fits on it can share their terms
            self._scaled[norm] = self.X * scale
        return FitInputs(self._scaled[norm], {**params, "norm": "none"}, None, None, scale)

    def scale(self, norm: str) -> NDArray[np.float64]:
        """Return the scale of ``norm`` for these clips (computed on first use).

        Parameters
        ----------
        norm : str
            A norm mode of :func:`kinemetric.features.descriptor.fit_descriptor_scale`.

        Returns
        -------
        ndarray of shape (n_features,)
        """
        if self._parent is not None:
            return self._parent.scale(norm)
        if norm not in self._scales:
            if self.descriptor is None:
                scale = fit_feature_scale(self.X, norm, self.frame_sketches, self.frame_counts)
            else:
                scale = fit_descriptor_scale(
                    self.descriptor, self.X, self.frame_sketches, self.frame_counts, norm
                )
            self._scales[norm] = scale
        return self._scales[norm]
