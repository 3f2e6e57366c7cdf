"""The dev clips of the quality benches: where they are, and their cached features."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from kinemetric.commands.evaluate import load_feature_set
from kinemetric.evaluate.experiment import FeatureSet

__all__ = ["add_dev_arguments", "load_dev_features"]


def add_dev_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--manifest`` ($KINEMETRIC_SHARED's dev manifest) and ``--features-cache``."""
    shared = Path(os.environ.get("KINEMETRIC_SHARED", "../shared"))
    parser.add_argument(
        "--manifest", type=Path, default=shared / "data" / "mocap-dev" / "manifest.csv"
    )
    parser.add_argument("--features-cache", type=Path, default=Path("var/dev-features.npz"))


def load_dev_features(args: argparse.Namespace) -> FeatureSet:
    """Features of the manifest's clips, extracted once into the cache file."""
    args.features_cache.parent.mkdir(parents=True, exist_ok=True)
    return load_feature_set(args.manifest, args.features_cache, progress=False)
