"""The dev clips of the quality benches: where they are, and their cached features."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from kinemetric.commands.evaluate import load_feature_set
from kinemetric.evaluate.experiment import FeatureSet

__all__ = ["REPO", "add_dev_arguments", "load_dev_features"]

#: The repository's root: the benches' caches and results are anchored here, not at the cwd.
REPO = Path(__file__).resolve().parents[1]


def add_dev_arguments(parser: argparse.ArgumentParser, *, out: bool = False) -> None:
    """Add ``--manifest`` ($KINEMETRIC_SHARED's dev manifest) and ``--features-cache``.

    ``out``: also ``--out``, the folder of the bench's results (``docs/results``).
    """
    shared = Path(os.environ.get("KINEMETRIC_SHARED", REPO.parent / "shared"))
    parser.add_argument(
        "--manifest", type=Path, default=shared / "data" / "mocap-dev" / "manifest.csv"
    )
    parser.add_argument("--features-cache", type=Path, default=REPO / "var" / "dev-features.npz")
    if out:
        parser.add_argument("--out", type=Path, default=REPO / "docs" / "results")


def load_dev_features(args: argparse.Namespace) -> FeatureSet:
    """Features of the manifest's clips, extracted once into the cache file.

    Exits with a message naming the path when the dev clips are not there.
    """
    if not args.manifest.is_file():
        raise SystemExit(f"dev clips not found at {args.manifest} (set KINEMETRIC_SHARED)")
    args.features_cache.parent.mkdir(parents=True, exist_ok=True)
    return load_feature_set(args.manifest, args.features_cache, progress=False)
