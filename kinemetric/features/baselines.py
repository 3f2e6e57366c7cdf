"""Baseline feature sets cut from the VGPD vector (METHOD.md sec 2.6 and sec 11).

- **VJRD** (baseline B2, Tang & Leung 2012): the temporal variance of the joint relative
  distances, which is the ``JJ_d`` block of VGPD (105 values), normalised with the same slice of
  the scale.
- **B1** (real-valued Müller-style relational values): the ``JP_d`` and ``LP_a`` blocks, which sit
  next to each other (offsets 1248-1637, 390 values).

A learner selects a set by name through :data:`FEATURE_SETS` (or :func:`feature_set_indices`), so
the same stored VGPD serves every baseline.

Examples
--------
>>> import numpy as np
>>> x = np.arange(1683.0)
>>> select_features(x, "vjrd")[[0, -1]].tolist()
[45.0, 149.0]
>>> select_features(x, "b1").shape
(390,)
"""

from __future__ import annotations

import numpy as np

from kinemetric.features.gpd import BLOCK_OFFSETS, N_GPD_FEATURES

__all__ = ["FEATURE_SETS", "b1_features", "feature_set_indices", "select_features", "vjrd"]

#: Named feature sets: each is the tuple of GPD blocks it keeps, in vector order.
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "gpd": tuple(BLOCK_OFFSETS),
    "vjrd": ("JJ_d",),
    "b1": ("JP_d", "LP_a"),
}


def feature_set_indices(name: str) -> np.ndarray:
    """Column indices of a named feature set in the 1683-vector.

    Parameters
    ----------
    name : {"gpd", "vjrd", "b1"}
        The set (see :data:`FEATURE_SETS`).

    Returns
    -------
    ndarray of shape (n_selected,)
        Increasing integer indices.
    """
    try:
        blocks = FEATURE_SETS[name]
    except KeyError:
        raise ValueError(f"feature set {name!r} is not one of {', '.join(FEATURE_SETS)}") from None
    return np.concatenate(
        [np.arange(off, off + n) for off, n in (BLOCK_OFFSETS[b] for b in blocks)]
    )


def select_features(vgpd: np.ndarray, name: str, scale: np.ndarray | None = None) -> np.ndarray:
    """Cut a named feature set out of VGPD vectors, optionally normalised.

    Parameters
    ----------
    vgpd : ndarray of shape (..., n_features)
        Raw VGPD (``n_features = 1683``).
    name : {"gpd", "vjrd", "b1"}
        The set.
    scale : ndarray of shape (n_features,), optional
        The full 1683 scale of :func:`~kinemetric.features.normalize.fit_scale`; its matching
        slice is applied.

    Returns
    -------
    ndarray of shape (..., n_selected)
        The selected (and scaled) columns.
    """
    x = np.asarray(vgpd, dtype=np.float64)
    if x.shape[-1] != N_GPD_FEATURES:
        raise ValueError(f"vgpd has {x.shape[-1]} features, expected {N_GPD_FEATURES}")
    idx = feature_set_indices(name)
    out = x[..., idx]
    if scale is not None:
        s = np.asarray(scale, dtype=np.float64)
        if s.shape != (N_GPD_FEATURES,):
            raise ValueError(f"scale has shape {s.shape}, expected ({N_GPD_FEATURES},)")
        out = out * s[idx]
    return out


def vjrd(vgpd: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """VJRD: the JJ_d block of VGPD (105 values per clip), scaled like the full vector.

    Parameters
    ----------
    vgpd : ndarray of shape (..., n_features)
        Raw VGPD.
    scale : ndarray of shape (n_features,), optional
        Full-length scale; its JJ_d slice is applied.

    Returns
    -------
    ndarray of shape (..., 105)
        VJRD vectors.
    """
    return select_features(vgpd, "vjrd", scale)


def b1_features(vgpd: np.ndarray, scale: np.ndarray | None = None) -> np.ndarray:
    """Baseline B1's features: the JP_d and LP_a blocks of VGPD (390 values per clip).

    Parameters
    ----------
    vgpd : ndarray of shape (..., n_features)
        Raw VGPD.
    scale : ndarray of shape (n_features,), optional
        Full-length scale; its matching slice is applied.

    Returns
    -------
    ndarray of shape (..., 390)
        B1 vectors.
    """
    return select_features(vgpd, "b1", scale)
