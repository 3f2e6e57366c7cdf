"""``kinemetric features``: the clip descriptor of one clip, or of every clip of a manifest.

::

    kinemetric features walk.bvh
    kinemetric features HDM_bd_walk_001_120.amc --skeleton HDM_bd.asf --json
    kinemetric features --manifest clips.csv --out features.npz --jobs 2 --descriptor vgpd

``--descriptor NAME`` picks the clip descriptor (:mod:`kinemetric.features.descriptor`; default
``motion``, ``vgpd`` is the paper's). One file prints its frames, frame rate, the descriptor, the
number of features and a per-block summary of the vector; with ``--json`` exactly
``{"frames", "fps", "descriptor", "dims", "vector", "vgpd"}`` (``vector``: ``dims`` floats, the raw
descriptor; ``vgpd``: 1683 floats). A file that cannot be read prints its error on stderr and exits
with 1.

A manifest is a CSV with the columns ``path`` and ``label`` (and optionally ``skeleton``, the ASF
of an AMC clip, and ``format``); paths are relative to the manifest's folder. Every clip is
featurised (in ``--jobs`` worker processes), with a progress bar on stderr, and the NPZ written to
``--out`` holds, row for row over the clips that succeeded:

``vectors`` (n_clips, dims) float64 raw descriptor vectors, ``descriptor`` (its key, e.g.
``motion@1``), ``vgpd`` (n_clips, 1683) float64, ``sketch`` (n_clips, n_levels, 1683) float32,
``n_frames_used``, ``frames``, ``fps``, ``body_size_m``, ``formats``, ``labels`` and ``paths`` (as
the manifest writes them), plus ``levels`` (the sketch levels), ``config`` (the FeatureConfig as
JSON) and ``failed`` (paths of the clips that failed). Clips that fail are listed on stderr with
their error and the exit code is 1, but the others are still written. A manifest that cannot be
used (missing file, missing columns, a listed file that does not exist) exits with 2 before any
work.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinemetric.errors import KinemetricError
from kinemetric.features.descriptor import DEFAULT_DESCRIPTOR, DESCRIPTORS

__all__ = ["ManifestError", "ManifestRow", "read_manifest", "register", "run"]

_REQUIRED_COLUMNS = ("path", "label")
_FORMATS = ("bvh", "amc", "c3d", "joints")


class ManifestError(KinemetricError, ValueError):
    """A manifest cannot be used: missing, unreadable, missing columns or listed files."""


@dataclass(frozen=True)
class ManifestRow:
    """One clip of a manifest.

    Parameters
    ----------
    path : str
        The path as the manifest writes it.
    file : Path
        The clip file, resolved against the manifest's folder.
    label : str
        The class label (empty for an unlabeled clip).
    skeleton : Path or None
        The ASF skeleton of an AMC clip.
    format : str or None
        The format, when the manifest gives one.
    """

    path: str
    file: Path
    label: str
    skeleton: Path | None = None
    format: str | None = None


def _err(message: str) -> None:
    sys.stderr.write(message + "\n")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``features`` subcommand.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``kinemetric`` command's subparsers.
    """
    p = subparsers.add_parser(
        "features",
        help="VGPD features of a clip, or of every clip of a manifest into an NPZ",
        description="Compute the 1683 VGPD features (METHOD.md secs 2-4) of a clip or a manifest.",
    )
    p.add_argument("file", type=Path, nargs="?", metavar="FILE", help="one clip")
    p.add_argument("--skeleton", type=Path, metavar="ASF", help="the ASF skeleton of an AMC")
    p.add_argument("--format", choices=_FORMATS, help="the format, if not told from the content")
    p.add_argument("--fps", type=float, help="the file's frame rate (AMC files have none)")
    p.add_argument("--json", action="store_true", help='print {"frames","fps","dims","vgpd"}')
    p.add_argument("--manifest", type=Path, metavar="CSV", help="CSV with path,label[,skeleton]")
    p.add_argument("--out", type=Path, metavar="FILE.npz", help="NPZ to write (with --manifest)")
    p.add_argument("--jobs", type=int, default=1, metavar="N", help="worker processes (default 1)")
    p.add_argument(
        "--target-fps", type=float, default=30.0, help="resample to this rate (default 30)"
    )
    p.add_argument(
        "--no-body-scale", action="store_true", help="keep lengths in metres (no body scaling)"
    )
    p.add_argument(
        "--descriptor",
        choices=sorted(DESCRIPTORS),
        default=DEFAULT_DESCRIPTOR,
        help=f"clip descriptor (default {DEFAULT_DESCRIPTOR}; vgpd is the paper's VGPD)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the command; return the exit code (0 ok, 1 a clip failed, 2 bad usage or manifest).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of :func:`register`'s parser.

    Returns
    -------
    int
        The exit code.
    """
    from kinemetric.pipeline import FeatureConfig

    if (args.file is None) == (args.manifest is None):
        _err("kinemetric features: give either FILE or --manifest CSV")
        return 2
    try:
        config = FeatureConfig(
            fps=args.target_fps, body_scale=not args.no_body_scale, descriptor=args.descriptor
        )
    except ValueError as err:
        _err(f"kinemetric features: {err}")
        return 2
    if args.file is not None:
        if args.out is not None:
            _err("kinemetric features: --out goes with --manifest")
            return 2
        return _run_one(args, config)
    if args.out is None:
        _err("kinemetric features: --manifest needs --out FILE.npz")
        return 2
    if args.jobs < 1:
        _err(f"kinemetric features: --jobs={args.jobs} must be >= 1")
        return 2
    try:
        rows = read_manifest(args.manifest)
    except ManifestError as err:
        _err(f"kinemetric features: {err}")
        return 2
    return _run_manifest(rows, args.out, config, jobs=args.jobs, progress=not args.no_progress)


def _run_one(args: argparse.Namespace, config) -> int:
    from kinemetric.commands.common import as_flags, nearby_skeleton
    from kinemetric.pipeline import extract_features

    skeleton = args.skeleton
    if skeleton is None and args.file.suffix.lower() == ".amc":
        skeleton = nearby_skeleton(args.file)
    try:
        features = extract_features(
            args.file, format=args.format, skeleton=skeleton, fps=args.fps, config=config
        )
    except (KinemetricError, OSError, ValueError) as err:
        _err(f"kinemetric features: {as_flags(str(err))}")
        return 1
    if args.json:
        payload = {
            "frames": features.frames,
            "fps": features.fps,
            "descriptor": features.descriptor,
            "dims": int(features.vector.shape[0]),
            "vector": features.vector.tolist(),
            "vgpd": features.vgpd.tolist(),
        }
        sys.stdout.write(json.dumps(payload) + "\n")
    else:
        sys.stdout.write(_summary(args.file, features, config))
    return 0


def _summary(path: Path, features, config) -> str:
    from kinemetric.features.descriptor import get_descriptor
    from kinemetric.features.gpd import BLOCK_OFFSETS

    unit = "H^2" if config.body_scale else "m^2"
    lines = [
        f"file:        {path}",
        f"format:      {features.format} ({features.source_joints} joints in the file)",
        f"frames:      {features.frames}",
        f"fps:         {features.fps:g}",
        f"frames used: {features.n_frames_used} (at {config.fps:g} fps)",
        f"body size:   {features.body_size_m:.3f} m"
        + ("" if config.body_scale else " (not applied)"),
        f"descriptor:  {features.descriptor}",
        f"dims:        {features.vector.shape[0]}",
        "descriptor blocks (mean / max of the raw values):",
    ]
    for name, sl in get_descriptor(features.descriptor).block_slices().items():
        block = features.vector[sl]
        count = sl.stop - sl.start
        lines.append(f"  {name:<11} {count:>4}  {block.mean():.4g} / {block.max():.4g}")
    lines.append(
        f"raw VGPD per GPD family (mean / max; lengths in {unit}, directions unitless, angles "
        "in rad^2):"
    )
    for name, (off, count) in BLOCK_OFFSETS.items():
        block = features.vgpd[off : off + count]
        lines.append(f"  {name:<5} {count:>4}  {block.mean():.4g} / {block.max():.4g}")
    return "\n".join(lines) + "\n"


def read_manifest(manifest: Path) -> list[ManifestRow]:
    """Read and check a manifest CSV.

    Parameters
    ----------
    manifest : Path
        CSV with the columns ``path`` and ``label``, and optionally ``skeleton`` and ``format``.

    Returns
    -------
    list of ManifestRow
        One row per clip, paths resolved against the manifest's folder.

    Raises
    ------
    ManifestError
        If the manifest is missing or unreadable, lacks a column, lists no clip, gives an
        unknown format, or lists a clip or skeleton file that does not exist.
    """
    try:
        with open(manifest, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            columns = reader.fieldnames or []
            raw = list(reader)
    except OSError as err:
        raise ManifestError(f"cannot read manifest {manifest}: {err.strerror or err}") from err
    except (UnicodeDecodeError, csv.Error) as err:
        raise ManifestError(f"manifest {manifest} is not a UTF-8 CSV file: {err}") from err
    missing_cols = [c for c in _REQUIRED_COLUMNS if c not in columns]
    if missing_cols:
        raise ManifestError(
            f"manifest {manifest} lacks the column(s) {', '.join(missing_cols)} "
            f"(it has: {', '.join(columns) or 'none'}); required: {', '.join(_REQUIRED_COLUMNS)}"
        )
    base = Path(manifest).parent
    rows, problems = [], []
    for line, rec in enumerate(raw, start=2):
        path = (rec.get("path") or "").strip()
        if not path:
            problems.append(f"line {line}: empty path")
            continue
        skeleton = (rec.get("skeleton") or "").strip()
        fmt = (rec.get("format") or "").strip().lower() or None
        if fmt is not None and fmt not in _FORMATS:
            problems.append(f"line {line}: format {fmt!r} is not one of {', '.join(_FORMATS)}")
        row = ManifestRow(
            path=path,
            file=base / path,
            label=(rec.get("label") or "").strip(),
            skeleton=base / skeleton if skeleton else None,
            format=fmt,
        )
        for what, file in (("clip", row.file), ("skeleton", row.skeleton)):
            if file is not None and not file.is_file():
                problems.append(f"line {line}: {what} file {file} does not exist")
        rows.append(row)
    if problems:
        shown = "\n  ".join(problems[:20])
        more = f"\n  ... and {len(problems) - 20} more" if len(problems) > 20 else ""
        raise ManifestError(f"manifest {manifest} cannot be used:\n  {shown}{more}")
    if not rows:
        raise ManifestError(f"manifest {manifest} lists no clips")
    return rows


def _featurise(task: tuple[int, ManifestRow, Any]) -> tuple[int, Any, str | None]:
    """Worker: ``(index, row, config) -> (index, ClipFeatures or None, error or None)``."""
    from kinemetric.pipeline import extract_features

    index, row, config = task
    try:
        features = extract_features(
            row.file, format=row.format, skeleton=row.skeleton, config=config
        )
    except Exception as err:  # a batch keeps going: every failure is reported with its clip
        return index, None, f"{type(err).__name__}: {err}"
    return index, features, None


def _run_manifest(rows: list[ManifestRow], out: Path, config, *, jobs: int, progress: bool) -> int:
    from tqdm import tqdm

    results: list[Any] = [None] * len(rows)
    errors: dict[int, str] = {}
    tasks = [(i, row, config) for i, row in enumerate(rows)]
    bar = tqdm(total=len(rows), unit="clip", file=sys.stderr, disable=not progress)
    try:
        if jobs == 1:
            done = map(_featurise, tasks)
            for index, features, error in done:
                results[index] = features
                if error is not None:
                    errors[index] = error
                bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                futures = [pool.submit(_featurise, task) for task in tasks]
                for future in as_completed(futures):
                    index, features, error = future.result()
                    results[index] = features
                    if error is not None:
                        errors[index] = error
                    bar.update(1)
    finally:
        bar.close()

    for index in sorted(errors):
        _err(f"failed: {rows[index].path}: {errors[index]}")
    ok = [i for i in range(len(rows)) if i not in errors]
    _write_npz(out, [rows[i] for i in ok], [results[i] for i in ok], config, errors, rows)
    _err(f"wrote {out}: {len(ok)} clip(s)" + (f", {len(errors)} failed" if errors else ""))
    return 1 if errors else 0


def _write_npz(out: Path, rows, feats, config, errors: dict[int, str], all_rows) -> None:
    from kinemetric.features.descriptor import get_descriptor
    from kinemetric.features.gpd import N_GPD_FEATURES
    from kinemetric.features.sketch import SKETCH_LEVELS

    n = len(feats)
    dims = get_descriptor(config.descriptor).n_features
    arrays: dict[str, Any] = {
        "vectors": np.stack([f.vector for f in feats]) if n else np.zeros((0, dims)),
        "descriptor": np.array(config.descriptor_key),
        "vgpd": np.stack([f.vgpd for f in feats]) if n else np.zeros((0, N_GPD_FEATURES)),
        "sketch": (
            np.stack([f.require_sketch() for f in feats])
            if n
            else np.zeros((0, len(SKETCH_LEVELS), N_GPD_FEATURES), dtype=np.float32)
        ),
        "n_frames_used": np.array([f.n_frames_used for f in feats], dtype=np.int64),
        "frames": np.array([f.frames for f in feats], dtype=np.int64),
        "fps": np.array([f.fps for f in feats], dtype=np.float64),
        "body_size_m": np.array([f.body_size_m for f in feats], dtype=np.float64),
        "formats": np.array([f.format for f in feats], dtype=str),
        "labels": np.array([r.label for r in rows], dtype=str),
        "paths": np.array([r.path for r in rows], dtype=str),
        "levels": np.asarray(SKETCH_LEVELS, dtype=np.float64),
        "config": np.array(json.dumps(config.to_dict())),
        "failed": np.array([all_rows[i].path for i in sorted(errors)], dtype=str),
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, out)
