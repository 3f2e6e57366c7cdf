"""Shared helpers of the feature benchmarks: where the dev clips are and how to read them."""

from __future__ import annotations

import csv
import os
from pathlib import Path

from kinemetric.io import CanonicalMotion, load_motion, to_canonical

REPO = Path(__file__).resolve().parents[2]
MOCAP_DEV = Path(os.environ.get("KINEMETRIC_SHARED", REPO.parent / "shared")) / "data" / "mocap-dev"


def dev_rows() -> list[dict[str, str]]:
    """Rows of the dev manifest with absolute ``path`` and ``skeleton``."""
    manifest = MOCAP_DEV / "manifest.csv"
    if not manifest.is_file():
        raise SystemExit(f"dev clips not found at {MOCAP_DEV} (set KINEMETRIC_SHARED)")
    with manifest.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    for row in rows:
        row["path"] = str(MOCAP_DEV / row["path"])
        row["skeleton"] = str(MOCAP_DEV / row["skeleton"]) if row.get("skeleton") else ""
    return rows


def load_canonical(row: dict[str, str]) -> CanonicalMotion:
    """Parse one manifest row and map it onto the canonical joints."""
    motion = load_motion(row["path"], skeleton=row["skeleton"] or None)
    return to_canonical(motion)
