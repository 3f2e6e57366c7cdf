"""Fit the normalisation scale once and share it between the fits that use the same clips.

Every learner learns its ``feature_scale_`` in ``fit`` from the training clips' sketches
(``norm="global_robust"``). That merge of sketches is the most expensive step of a fit at the
dev set's size (seconds) and of a library of a thousand clips (tens of seconds), and it is the same
for every method and configuration fitted on the same clips. So the evaluation computes it once per
clip set and norm with :func:`kinemetric.learn.fit_feature_scale` and fits the learners on
``X * scale`` with ``norm="none"``, which gives bit-identical embeddings: the learner would
compute ``X * scale`` itself. Only fits whose models are thrown away after scoring use this; a model
that is kept is fitted the ordinary way, so its ``feature_scale_`` is stored with it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemetric.learn import fit_feature_scale, make_learner

__all__ = ["FitInputs", "ScaleCache"]


@dataclass(frozen=True, eq=False)
class FitInputs:
    """What to fit a learner on, and how to prepare the clips it then embeds.

    Attributes
    ----------
    X : ndarray of shape (n_clips, n_features)
        Training VGPD, pre-scaled when ``scale`` is set.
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
            Raw VGPD.

        Returns
        -------
        ndarray of shape (n_clips, n_features)
        """
        X = np.asarray(X, dtype=np.float64)
        return X if self.scale is None else X * self.scale


class ScaleCache:
    """Normalisation scales of one set of training clips, by norm mode.

    Parameters
    ----------
    X : ndarray of shape (n_clips, n_features)
        Raw VGPD of the clips the learners are fitted on.
    frame_sketches : ndarray of shape (n_clips, n_levels, n_features) or None
        Their sketches.
    frame_counts : ndarray of shape (n_clips,) or None
        Frames behind each sketch.
    """

    def __init__(
        self,
        X: NDArray[np.float64],
        frame_sketches: NDArray | None,
        frame_counts: NDArray | None,
    ) -> None:
        self.X = X
        self.frame_sketches = frame_sketches
        self.frame_counts = frame_counts
        self._scales: dict[str, NDArray[np.float64]] = {}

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
        return FitInputs(self.X * scale, {**params, "norm": "none"}, None, None, scale)

    def scale(self, norm: str) -> NDArray[np.float64]:
        """Return the scale of ``norm`` for these clips (computed on first use).

        Parameters
        ----------
        norm : str
            A norm mode of :func:`kinemetric.learn.fit_feature_scale`.

        Returns
        -------
        ndarray of shape (n_features,)
        """
        if norm not in self._scales:
            self._scales[norm] = fit_feature_scale(
                self.X, norm, self.frame_sketches, self.frame_counts
            )
        return self._scales[norm]
