"""VGPD: the population variance over time of each GPD feature (METHOD.md sec 4).

Examples
--------
>>> import numpy as np
>>> compute_vgpd(np.array([[0.0, 1.0], [2.0, 1.0]]))
array([1., 0.])
"""

from __future__ import annotations

import numpy as np

__all__ = ["compute_vgpd"]


_BLOCK = 128  # feature columns per block of the variance pass


def compute_vgpd(gpd: np.ndarray) -> np.ndarray:
    """Compute the population variance over frames of each feature, in float64.

    Parameters
    ----------
    gpd : ndarray of shape (n_frames, n_features)
        Per-frame feature values (usually the raw, body-scaled GPD of
        :func:`~kinemetric.features.gpd.compute_gpd`; any column subset works, e.g. the JJ_d
        block for VJRD).

    Returns
    -------
    ndarray of shape (n_features,)
        ``(1 / T) * sum_t (g_t - mean_t g)^2``, computed in two passes (the mean, then the centred
        squares) so that a large offset does not cancel digits; 0 everywhere when
        ``n_frames < 2``.

    Notes
    -----
    The variance of the normalised features is ``vgpd * scale`` with the scale of
    :func:`kinemetric.features.normalize.fit_scale`, because the normalisation is affine per
    feature (METHOD.md sec 3).
    """
    g = np.asarray(gpd, dtype=np.float64)
    if g.ndim != 2:
        raise ValueError(f"gpd has shape {g.shape}, expected (n_frames, n_features)")
    if g.shape[0] < 2:
        return np.zeros(g.shape[1])
    return _variance_about(g, g.mean(axis=0))  # two passes: the mean, then the centred squares


def _variance_about(g: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """``mean over frames of (g - mean)^2`` for (n_frames >= 2, n_features) ``g``, float64.

    With ``mean = g.mean(axis=0)`` this is :func:`compute_vgpd` bit for bit (a caller that has
    the mean already saves its pass).
    """
    n_frames, n_features = g.shape
    out = np.empty(n_features)
    # Centre a block of columns at a time into one small reused buffer, and let einsum sum the
    # squares: no frame-sized temporary (whose first touch alone cost 4 ms of page faults for
    # 600 x 1683), and 3x faster than g.var(axis=0). GPD arrays are column-major, so each block
    # is a contiguous read.
    buf = np.empty((n_frames, _BLOCK), order="F")
    for start in range(0, n_features, _BLOCK):
        stop = min(start + _BLOCK, n_features)
        centred = np.subtract(g[:, start:stop], mean[start:stop], out=buf[:, : stop - start])
        out[start:stop] = np.einsum("ij,ij->j", centred, centred)
    out /= n_frames
    return out
