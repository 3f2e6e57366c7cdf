"""Synthetic VGPD-like data for the learner tests: small, seeded, non-negative and correlated.

Shared by the tests of this folder (imported from here, never from the conftest)."""

from __future__ import annotations

import numpy as np


def vgpd_like(n_clips=90, n_features=40, n_classes=6, *, rank=6, noise=0.3, seed=0):
    """Non-negative low-rank mixture plus noise, with class structure.

    Returns ``X`` (n_clips, n_features) and the true class of every clip.
    """
    rng = np.random.default_rng(seed)
    basis = rng.gamma(2.0, 1.0, size=(rank, n_features))
    proto = rng.gamma(1.0, 1.0, size=(n_classes, rank))
    classes = np.arange(n_clips) % n_classes
    coef = proto[classes] * rng.uniform(0.7, 1.3, size=(n_clips, rank))
    X = coef @ basis + noise * rng.gamma(1.0, 1.0, size=(n_clips, n_features))
    return X, classes


def hide_labels(classes, *, labeled_classes, fraction=0.4, seed=0):
    """``y`` with -1 for clips outside ``labeled_classes`` and for ``1 - fraction`` of the rest."""
    rng = np.random.default_rng(seed)
    y = classes.copy()
    keep = np.isin(classes, labeled_classes) & (rng.random(classes.size) < fraction)
    # every labeled class keeps at least two labeled clips
    for c in labeled_classes:
        members = np.flatnonzero(classes == c)
        keep[members[:2]] = True
    y[~keep] = -1
    return y
