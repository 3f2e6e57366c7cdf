"""Metric learners on VGPD: the semi-supervised trace ratio, its baselines and peers.

Every learner is a scikit-learn estimator whose ``fit(X, y, frame_sketches=None,
frame_counts=None)`` takes raw VGPD and labels with ``-1`` (or ``"-1"``) for unlabeled clips.
``make_learner(name, **params)`` builds one by its registry name:

==================  ===========================================================================
name                learner
==================  ===========================================================================
``euclidean``       B0: ``EuclideanMetric``, Euclidean on normalised VGPD
``b1_relational``   B1: ``RelationalEuclidean``, the JP_d and LP_a blocks
``vjrd_afs``        B2: ``VJRDAdaptiveFeatureSelection``, VJRD with AFS-lite weights
``supervised``      B3: ``SemiSupervisedTraceRatio(beta_g=0, beta_sr=0)``
``rdsr``            B4: ``SemiSupervisedTraceRatio(beta_g=0, sr_dictionary="all")``
``semi_supervised`` [LS14]: ``SemiSupervisedTraceRatio()`` with the defaults of METHOD.md
``nca``             ``LabeledNCA``: scikit-learn's NCA on the labeled clips
``lda``             ``LabeledLDA``: scikit-learn's LDA on the labeled clips
==================  ===========================================================================
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

from sklearn.base import BaseEstimator

from kinemetric.learn.base import MahalanobisMixin, fit_feature_scale, split_labeled
from kinemetric.learn.baselines import (
    EuclideanMetric,
    LabeledLDA,
    LabeledNCA,
    RelationalEuclidean,
    VJRDAdaptiveFeatureSelection,
)
from kinemetric.learn.trace_ratio import SemiSupervisedTraceRatio, TraceRatioResult, trace_ratio

__all__ = [
    "LEARNERS",
    "EuclideanMetric",
    "LabeledLDA",
    "LabeledNCA",
    "MahalanobisMixin",
    "RelationalEuclidean",
    "SemiSupervisedTraceRatio",
    "TraceRatioResult",
    "VJRDAdaptiveFeatureSelection",
    "fit_feature_scale",
    "make_learner",
    "split_labeled",
    "trace_ratio",
]

LEARNERS: Mapping[str, tuple[type[BaseEstimator], dict[str, Any]]] = MappingProxyType(
    {
        "euclidean": (EuclideanMetric, {}),
        "b1_relational": (RelationalEuclidean, {}),
        "vjrd_afs": (VJRDAdaptiveFeatureSelection, {}),
        "supervised": (SemiSupervisedTraceRatio, {"beta_g": 0.0, "beta_sr": 0.0}),
        "rdsr": (SemiSupervisedTraceRatio, {"beta_g": 0.0, "sr_dictionary": "all"}),
        "semi_supervised": (SemiSupervisedTraceRatio, {}),
        "nca": (LabeledNCA, {}),
        "lda": (LabeledLDA, {}),
    }
)
"""Registry: name -> (estimator class, the parameters that define the configuration)."""


def make_learner(name: str, **params) -> BaseEstimator:
    """Build a learner of the registry, with ``params`` overriding its configuration.

    Parameters
    ----------
    name : str
        A key of ``LEARNERS``.
    **params
        Hyper-parameters of the estimator class.

    Returns
    -------
    estimator : BaseEstimator
        Unfitted.

    Examples
    --------
    >>> make_learner("supervised", n_components=10)
    SemiSupervisedTraceRatio(beta_g=0.0, beta_sr=0.0, n_components=10)
    """
    try:
        cls, defaults = LEARNERS[name]
    except KeyError:
        raise ValueError(
            f"name={name!r} is not a learner; choose from {sorted(LEARNERS)}"
        ) from None
    return cls(**{**defaults, **params})
