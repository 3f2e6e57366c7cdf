"""Per-frame GPD, per-clip VGPD, quantile sketches and normalisation scales (METHOD.md secs 2-4).

See ``docs/FEATURES.md`` for the design and the measured accuracy of the sketches.
"""

from kinemetric.features.baselines import (
    FEATURE_SETS,
    b1_features,
    feature_set_indices,
    select_features,
    vjrd,
)
from kinemetric.features.gpd import (
    BLOCK_OFFSETS,
    BLOCK_ORDER,
    LINES,
    N_GPD_FEATURES,
    PLANES,
    block_slice,
    compute_gpd,
    estimate_body_size,
    feature_names,
)
from kinemetric.features.normalize import (
    NORM_MODES,
    exact_percentile_range,
    fit_scale,
    per_clip_vgpd,
)
from kinemetric.features.sketch import (
    N_SKETCH_LEVELS,
    SKETCH_LEVELS,
    compute_sketch,
    merge_sketches,
    sketch_quantiles,
)
from kinemetric.features.vgpd import compute_vgpd

__all__ = [
    "BLOCK_OFFSETS",
    "BLOCK_ORDER",
    "FEATURE_SETS",
    "LINES",
    "NORM_MODES",
    "N_GPD_FEATURES",
    "N_SKETCH_LEVELS",
    "PLANES",
    "SKETCH_LEVELS",
    "b1_features",
    "block_slice",
    "compute_gpd",
    "compute_sketch",
    "compute_vgpd",
    "estimate_body_size",
    "exact_percentile_range",
    "feature_names",
    "feature_set_indices",
    "fit_scale",
    "merge_sketches",
    "per_clip_vgpd",
    "select_features",
    "sketch_quantiles",
    "vjrd",
]
