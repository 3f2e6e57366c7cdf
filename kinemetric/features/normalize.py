"""Normalisation of VGPD vectors (METHOD.md sec 3), as a per-feature scale on the raw variances.

Every option of sec 3 maps a feature affinely, ``n = (g - m) / (M - m)``, so the variance of the
normalised feature is ``VGPD_raw / (M - m)^2``: the stored raw VGPD is multiplied by
``scale = 1 / (M - m)^2`` (0 where ``M - m < 1e-12``) and the frames are never needed again.

- ``global_robust`` (default): ``m`` and ``M`` are the 0.1st and 99.9th percentiles of each
  feature over all frames of the training clips, merged from the clips' sketches
  (:mod:`kinemetric.features.sketch`).
- ``theoretical``: data-free ranges. Angles (``LL_a``, ``LP_a``, ``PP_a``) span ``[0, pi]``;
  ``JJ_o`` components ``[-1, 1]`` (the map ``(v + 1) / 2``); lengths (``J_c``, ``JJ_d``, ``JL_d``,
  ``JP_d``) are divided by ``2 H``. With body-size scaling on (the default) the lengths are
  already in units of the clip's own body size H, so ``H = 1`` and the length scale is ``1 / 4``
  whatever the actor's size; without it, pass ``body_size`` in metres (e.g. 1.7 for a typical
  adult: the same H for every clip). ``J_c`` and ``JP_d`` are signed, so their values span about
  ``[-H, 2H]``; only the width ``2H`` matters for the scale.
- ``none``: scale 1 (the raw variances).
- ``per_clip`` is not a global scale: each clip is stretched by its own range,
  :func:`per_clip_vgpd`.

Examples
--------
>>> import numpy as np
>>> scale, lo, hi = fit_scale(None, None, "theoretical")
>>> float(scale[842]), float(hi[842])  # the first LL_a angle: 1 / pi^2, range [0, pi]
(0.10132118364233778, 3.141592653589793)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from kinemetric.features.gpd import N_GPD_FEATURES, block_slice
from kinemetric.features.sketch import SKETCH_LEVELS, sketch_quantiles

__all__ = [
    "MIN_RANGE",
    "NORM_MODES",
    "exact_percentile_range",
    "fit_scale",
    "per_clip_vgpd",
    "scale_from_range",
]

#: Global normalisation modes of :func:`fit_scale` (``per_clip`` is :func:`per_clip_vgpd`).
NORM_MODES = ("global_robust", "theoretical", "none")

#: A feature whose range ``M - m`` is below this is constant: its scale is 0.
MIN_RANGE = 1e-12

_ANGLE_BLOCKS = ("LL_a", "LP_a", "PP_a")
_LENGTH_BLOCKS = ("J_c", "JJ_d", "JL_d", "JP_d")


def scale_from_range(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Variance scale ``1 / (hi - lo)^2`` of the affine map to [0, 1], 0 for a flat feature.

    Parameters
    ----------
    lo, hi : ndarray of shape (n_features,)
        The values mapped to 0 and 1.

    Returns
    -------
    ndarray of shape (n_features,)
        float64 scale; 0 where ``hi - lo < MIN_RANGE``.
    """
    width = np.asarray(hi, dtype=np.float64) - np.asarray(lo, dtype=np.float64)
    ok = width >= MIN_RANGE
    return np.where(ok, 1.0 / np.where(ok, width, 1.0) ** 2, 0.0)


def fit_scale(
    sketches: np.ndarray | None,
    n_frames: np.ndarray | Sequence[int] | None,
    mode: str = "global_robust",
    *,
    lo_percentile: float = 0.1,
    hi_percentile: float = 99.9,
    body_size: float = 1.0,
    levels: np.ndarray | Sequence[float] = SKETCH_LEVELS,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fit the per-feature variance scale of a normalisation mode.

    Parameters
    ----------
    sketches : ndarray of shape (n_clips, n_levels, n_features) or None
        Sketches of the training clips (``ClipFeatures.sketch``); needed for ``global_robust``.
    n_frames : array_like of shape (n_clips,) or None
        Frames behind each sketch (``ClipFeatures.n_frames_used``).
    mode : {"global_robust", "theoretical", "none"}, default "global_robust"
        The normalisation (see the module docstring).
    lo_percentile, hi_percentile : float, default 0.1 and 99.9
        ``global_robust`` only: the percentiles taken as ``m`` and ``M``.
    body_size : float, default 1.0
        ``theoretical`` only: H in the units of the stored lengths (1 when body-scaled).
    levels : array_like of shape (n_levels,), default SKETCH_LEVELS
        The levels the sketches were made with.

    Returns
    -------
    scale : ndarray of shape (n_features,)
        ``1 / (M - m)^2`` (0 where ``M - m < 1e-12``); normalised VGPD is ``vgpd * scale``.
    lo, hi : ndarray of shape (n_features,)
        ``m`` and ``M``.

    Raises
    ------
    ValueError
        For an unknown mode, ``per_clip`` (not a global scale), or missing or malformed sketches.
    """
    if mode == "per_clip":
        raise ValueError(
            "mode='per_clip' is not a global scale: normalise each clip with per_clip_vgpd()"
        )
    if mode not in NORM_MODES:
        raise ValueError(f"mode={mode!r} is not one of {', '.join(NORM_MODES)}")
    if mode == "none":
        lo, hi = np.zeros(N_GPD_FEATURES), np.ones(N_GPD_FEATURES)
    elif mode == "theoretical":
        if not (np.isfinite(body_size) and body_size > 0):
            raise ValueError(f"body_size={body_size!r} must be a positive finite number")
        lo, hi = np.zeros(N_GPD_FEATURES), np.ones(N_GPD_FEATURES)
        for name in _ANGLE_BLOCKS:
            hi[block_slice(name)] = np.pi
        lo[block_slice("JJ_o")] = -1.0
        for name in _LENGTH_BLOCKS:
            hi[block_slice(name)] = 2.0 * body_size
    else:
        if sketches is None or n_frames is None:
            raise ValueError("mode='global_robust' needs the training clips' sketches and n_frames")
        if not 0 <= lo_percentile < hi_percentile <= 100:
            raise ValueError(
                f"lo_percentile={lo_percentile!r}, hi_percentile={hi_percentile!r}: "
                "expected 0 <= lo < hi <= 100"
            )
        q = np.array([lo_percentile, hi_percentile]) / 100.0
        lo, hi = sketch_quantiles(sketches, n_frames, q, levels=levels)
    return scale_from_range(lo, hi), lo, hi


def per_clip_vgpd(vgpd: np.ndarray, sketch: np.ndarray) -> np.ndarray:
    """VGPD of one clip under the ``per_clip`` normalisation (its own min and max per feature).

    Parameters
    ----------
    vgpd : ndarray of shape (..., n_features)
        Raw VGPD of the clip (or of clips stacked on leading axes).
    sketch : ndarray of shape (..., n_levels, n_features)
        Its sketch: level 0 is the minimum and the last level the maximum over its frames.

    Returns
    -------
    ndarray of shape (..., n_features)
        ``vgpd / (max - min)^2``, 0 where ``max - min < 1e-12``. The extremes come from the
        float32 sketch, so a feature whose variation is below float32 resolution (about 6e-8 of
        its magnitude) counts as flat.
    """
    s = np.asarray(sketch, dtype=np.float64)
    return np.asarray(vgpd, dtype=np.float64) * scale_from_range(s[..., 0, :], s[..., -1, :])


def exact_percentile_range(
    gpd_frames_list: Sequence[np.ndarray], lo: float = 0.1, hi: float = 99.9
) -> tuple[np.ndarray, np.ndarray]:
    """Exact percentiles over the pooled frames of many clips (the reference for the sketches).

    Parameters
    ----------
    gpd_frames_list : sequence of ndarray of shape (n_frames_i, n_features)
        Raw per-frame features of each clip.
    lo, hi : float, default 0.1 and 99.9
        Percentiles, numpy's ``"linear"`` method.

    Returns
    -------
    m, M : ndarray of shape (n_features,)
        The ``lo`` and ``hi`` percentiles of every feature over all frames.
    """
    if len(gpd_frames_list) == 0:
        raise ValueError("gpd_frames_list is empty")
    pooled = np.concatenate([np.asarray(g, dtype=np.float64) for g in gpd_frames_list], axis=0)
    m, big_m = np.percentile(pooled, [lo, hi], axis=0)
    return m, big_m
