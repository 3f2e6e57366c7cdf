"""The feature configuration of the service: what ingestion stores and what a query by file uses.

Ingestion (``worker.jobs.ingest``) and search by upload (``service.services.search``) both compute
features with :data:`FEATURE_CONFIG`, so a query's vector is always comparable with the stored
ones. The service stores and searches the VGPD (``vgpd@1``) until its clips can be reindexed for
another descriptor.
"""

from __future__ import annotations

from kinemetric.pipeline import FeatureConfig

__all__ = ["FEATURE_CONFIG"]

#: Every stored vector, and every query computed from an uploaded file, uses this configuration
#: (with the deployment's ``max_frames``).
FEATURE_CONFIG = FeatureConfig(descriptor="vgpd")
