"""The feature configuration of the service: what ingestion stores and what a query by file uses.

Ingestion (``worker.jobs.ingest``), the reindex job (``worker.jobs.reindex``) and search by upload
(``service.api.services.search``) all compute features with :func:`feature_config`, so a query's
vector is always comparable with the stored ones of the same descriptor: the frame rate and the
body scaling are those of :data:`FEATURE_CONFIG`, and only the descriptor and the frame cap vary.

Which descriptor each uses: ingestion computes the configured one (``Settings.descriptor``,
``KINEMETRIC_DESCRIPTOR``; by default the library's ``motion@1``) and those search uses now; a
query by file computes the descriptor of the snapshot that answers it (the active model's, else
the catalog's Euclidean one), so it is compared with vectors of that very descriptor.
"""

from __future__ import annotations

import dataclasses

from kinemetric.features.descriptor import get_descriptor
from kinemetric.pipeline import FeatureConfig

__all__ = ["FEATURE_CONFIG", "feature_config"]

#: The frame rate and body scaling of every stored vector and every query computed from an
#: uploaded file; :func:`feature_config` sets the descriptor and the frame cap of each use.
FEATURE_CONFIG = FeatureConfig()


def feature_config(descriptor: str, *, max_frames: int | None = None) -> FeatureConfig:
    """Return the service's feature configuration for one descriptor.

    Parameters
    ----------
    descriptor : str
        A descriptor name (``"vgpd"``) or key (``"motion@1"``).
    max_frames : int, optional
        Most frames after resampling to 30 fps (``KINEMETRIC_MAX_FRAMES``); None: no cap. It
        only refuses clips, never changes the features of a clip it accepts.

    Returns
    -------
    FeatureConfig
        :data:`FEATURE_CONFIG` with that descriptor and frame cap.

    Raises
    ------
    ValueError
        For a descriptor this library does not compute (an unknown name, another version).
    """
    spec = get_descriptor(descriptor)
    return dataclasses.replace(FEATURE_CONFIG, descriptor=spec.name, max_frames=max_frames)
