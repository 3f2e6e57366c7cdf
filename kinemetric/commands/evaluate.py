"""``kinemetric evaluate``: the retrieval protocol of METHOD.md sec 10 on a labeled manifest.

::

    kinemetric evaluate --manifest ../shared/data/mocap-dev/manifest.csv --out var/eval
    kinemetric evaluate --manifest M.csv --seeds 5 --out var/eval-ablation
        --methods euclidean,semi_supervised,semi_supervised#no_g
        --params semi_supervised#no_g.beta_g=0

Features are extracted once per manifest and feature configuration and cached in an NPZ file
(``--features-cache``, default ``OUT/features.npz``), keyed by the content of the manifest (and of
``clip_details.csv`` beside it), the feature configuration and the source of the readers and the
feature pipeline; a stale cache is rebuilt.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import dataclasses
import hashlib
import json
import logging
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits
from tqdm import tqdm

from kinemetric.errors import KinemetricError

__all__ = [
    "CACHE_VERSION",
    "load_feature_set",
    "parse_params",
    "parse_seeds",
    "read_sources",
    "register",
    "run",
]

log = logging.getLogger(__name__)

CACHE_VERSION = 2
_DETAILS_FILE = "clip_details.csv"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``evaluate`` subcommand.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``kinemetric`` command's subparsers.
    """
    from kinemetric.evaluate.experiment import METHODS
    from kinemetric.features.descriptor import DEFAULT_DESCRIPTOR, DESCRIPTORS

    p = subparsers.add_parser(
        "evaluate",
        help="score retrieval methods on a labeled manifest (R-precision, mAP, 1-NN, P-R)",
        description=(
            "Run the split protocol of METHOD.md sec 10 (stratified queries / database / "
            "training, 77% of classes labeled, 40% of their training clips labeled) for each "
            "seed and method; write report.json, report.md and pr_curves.png into --out."
        ),
    )
    p.add_argument("--manifest", required=True, type=Path, help="CSV with path,label columns")
    p.add_argument("--out", required=True, type=Path, help="folder for the reports")
    p.add_argument(
        "--seeds",
        default="5",
        help="number of seeds (runs seeds 0..N-1) or a comma-separated list (default 5)",
    )
    p.add_argument(
        "--methods",
        default=",".join(METHODS),
        help=(
            "comma-separated methods, of: " + ", ".join(METHODS) + "; also 'selected' (what "
            "the training job activates: fit_with_validation over its grid, Euclidean when the "
            "choice loses); a '#variant' suffix (semi_supervised#no_g) evaluates a second "
            "setting of one learner"
        ),
    )
    p.add_argument(
        "--params",
        action="append",
        default=[],
        metavar="SPEC",
        help=(
            "learner parameters, METHOD.key=value[,...] (values parsed as JSON when they can be) "
            'or a JSON object {"METHOD": {"key": value}}; repeatable'
        ),
    )
    p.add_argument(
        "--descriptor",
        choices=sorted(DESCRIPTORS),
        default=DEFAULT_DESCRIPTOR,
        help=(
            f"clip descriptor every method is fitted on (default {DEFAULT_DESCRIPTOR}; vgpd is "
            "the paper's; b1_relational and vjrd_afs always use the VGPD)"
        ),
    )
    p.add_argument(
        "--features-cache", type=Path, help="NPZ feature cache (default OUT/features.npz)"
    )
    p.add_argument(
        "--feature-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="field of the feature configuration, e.g. body_scale=false; repeatable",
    )
    p.add_argument(
        "--transductive",
        action="store_true",
        help="fit on training plus database clips (unlabeled), as a service that trains on all",
    )
    p.add_argument(
        "--query-fraction", type=float, default=0.1, help="per-class share of queries (0.1)"
    )
    p.add_argument(
        "--source-from",
        choices=("auto", "details", "column", "folder"),
        default="auto",
        help=(
            "where a clip's source comes from: clip_details.csv beside the manifest, a 'source' "
            "column, or the path's first folder (auto: the first of these that exists)"
        ),
    )
    p.add_argument(
        "--blas-threads",
        type=int,
        default=1,
        help=(
            "BLAS threads while fitting (default 1: the matrices are small, and extra threads on "
            "a shared machine slow LAPACK down many times over); 0 leaves the library default"
        ),
    )
    p.add_argument(
        "--feature-norm",
        choices=("learner", "per_clip"),
        default="learner",
        help=(
            "learner: each method normalises raw VGPD with its own `norm` (global_robust by "
            "default); per_clip: the paper-literal ablation, every clip's GPD rescaled by its own "
            "min/max (methods then get norm='none' unless --params sets it)"
        ),
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="worker processes, one seed each at a time (default 1; results do not depend on it)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the evaluation described by parsed arguments.

    Parameters
    ----------
    args : argparse.Namespace
        As :func:`register`'s parser builds it.

    Returns
    -------
    int
        Exit status: 0 on success, 2 on bad arguments or input.
    """
    import importlib.util

    from kinemetric.evaluate.experiment import parse_method_specs, run_evaluation
    from kinemetric.evaluate.report import write_report

    if importlib.util.find_spec("matplotlib") is None:  # checked before hours of work, not after
        return _fail(
            ModuleNotFoundError(
                "the report's pr_curves.png needs matplotlib: pip install 'kinemetric[eval]'"
            )
        )
    try:
        seeds = parse_seeds(args.seeds)
        params = parse_params(args.params)
        specs = parse_method_specs(
            [m.strip() for m in args.methods.split(",") if m.strip()], params
        )
        feature_options = parse_params([f"features.{o}" for o in args.feature_option]).get(
            "features", {}
        )
        if "descriptor" in feature_options and feature_options["descriptor"] != args.descriptor:
            raise ValueError("give the descriptor with --descriptor, not --feature-option")
        feature_options["descriptor"] = args.descriptor
        out: Path = args.out
        out.mkdir(parents=True, exist_ok=True)
        cache = args.features_cache or out / "features.npz"
        data = load_feature_set(
            args.manifest,
            cache,
            feature_options=feature_options,
            source_from=args.source_from,
            progress=not args.no_progress,
        )
    except (ValueError, KinemetricError, OSError) as exc:
        return _fail(exc)
    if args.feature_norm == "per_clip":
        data = data.per_clip()
        specs = [dataclasses.replace(s, params={"norm": "none", **s.params}) for s in specs]
    n_runs = len(seeds) * len(specs)
    limits = threadpool_limits(limits=args.blas_threads) if args.blas_threads > 0 else None
    with (
        tqdm(total=n_runs, desc="evaluate", unit="fit", disable=args.no_progress) as bar,
        limits or contextlib.nullcontext(),
    ):

        def _advance(result) -> None:
            bar.set_postfix_str(
                f"seed {result.seed} {result.method} R={result.scores.r_precision:.3f}"
            )
            bar.update(1)

        try:
            results, splits = run_evaluation(
                data,
                specs,
                seeds=seeds,
                transductive=args.transductive,
                query_fraction=args.query_fraction,
                on_result=_advance,
                jobs=args.jobs,
                blas_threads=args.blas_threads if args.blas_threads > 0 else None,
            )
        except (ValueError, KinemetricError) as exc:  # a learner refusing its parameters
            return _fail(exc)
    config = {
        "manifest": str(args.manifest),
        "n_clips": data.n_clips,
        "n_classes": int(np.unique(data.labels).size),
        "sources": sorted(set(data.sources.tolist())),
        "methods": {s.name: {"learner": s.learner, "params": s.params} for s in specs},
        "transductive": bool(args.transductive),
        "query_fraction": args.query_fraction,
        "feature_options": feature_options,
        "descriptor": data.descriptor,
        "feature_norm": args.feature_norm,
        "blas_threads": args.blas_threads,
        "jobs": args.jobs,
        "splits": [{"seed": s.seed, **s.describe()} for s in splits],
    }
    paths = write_report(
        results, out, config=config, title=f"Retrieval evaluation: {args.manifest}"
    )
    for path in paths.values():
        print(path)  # noqa: T201
    return 0


def _fail(exc: BaseException) -> int:
    print(f"kinemetric evaluate: error: {exc}", file=sys.stderr)  # noqa: T201
    return 2


def parse_seeds(text: str) -> list[int]:
    """Read ``--seeds``: a count ``N`` (seeds ``0..N-1``) or a comma-separated list.

    Parameters
    ----------
    text : str
        The option's value.

    Returns
    -------
    list of int

    Examples
    --------
    >>> parse_seeds("3"), parse_seeds("4,7")
    ([0, 1, 2], [4, 7])
    """
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    try:
        values = [int(p) for p in parts]
    except ValueError as exc:
        raise ValueError(f"--seeds {text!r}: give a count or a comma-separated list") from exc
    if len(values) == 1:
        if values[0] < 1:
            raise ValueError(f"--seeds {text!r}: the count must be at least 1")
        return list(range(values[0]))
    if len(set(values)) != len(values) or not values:
        raise ValueError(f"--seeds {text!r}: seeds must be distinct")
    return values


def parse_params(specs: Sequence[str]) -> dict[str, dict[str, Any]]:
    """Read ``--params`` values into ``{method: {key: value}}``.

    Parameters
    ----------
    specs : sequence of str
        Each either ``METHOD.key=value[,METHOD.key=value...]`` or a JSON object
        ``{"METHOD": {"key": value}}``. Values are parsed as JSON when possible (numbers, true,
        false, null, lists), else kept as strings.

    Returns
    -------
    dict
        Later specs override earlier ones key by key.

    Examples
    --------
    >>> parse_params(["semi_supervised.beta_g=0.3,semi_supervised.norm=per_clip"])
    {'semi_supervised': {'beta_g': 0.3, 'norm': 'per_clip'}}
    """
    out: dict[str, dict[str, Any]] = {}
    for spec in specs:
        spec = spec.strip()
        if not spec:
            continue
        if spec.startswith("{"):
            try:
                parsed = json.loads(spec)
            except json.JSONDecodeError as exc:
                raise ValueError(f"--params {spec!r} is not valid JSON: {exc}") from exc
            if not isinstance(parsed, dict) or not all(
                isinstance(v, dict) for v in parsed.values()
            ):
                raise ValueError('--params JSON must look like {"METHOD": {"key": value}}')
            for method, values in parsed.items():
                out.setdefault(method, {}).update(values)
            continue
        for item in _split_items(spec):
            key, eq, raw = item.partition("=")
            method, dot, name = key.strip().rpartition(".")
            if not eq or not dot or not method or not name:
                raise ValueError(f"--params item {item!r}: expected METHOD.key=value")
            out.setdefault(method, {})[name] = _parse_value(raw.strip())
    return out


def read_sources(
    manifest: str | Path, rows: Sequence[Mapping[str, str]], *, source_from: str = "auto"
) -> np.ndarray:
    """Find the source of each manifest row.

    Parameters
    ----------
    manifest : str or Path
        The manifest file (``clip_details.csv`` is looked for beside it).
    rows : sequence of mappings
        The manifest's rows, with a ``path`` column (relative as in the file).
    source_from : {"auto", "details", "column", "folder"}, default="auto"
        ``details``: the ``source`` column of ``clip_details.csv`` matched by ``path``;
        ``column``: the manifest's ``source`` column; ``folder``: the path's first folder;
        ``auto``: the first of these that is available.

    Returns
    -------
    ndarray of str, shape (n_rows,)
    """
    details = Path(manifest).parent / _DETAILS_FILE
    if source_from in ("auto", "details") and details.is_file():
        with details.open(newline="") as fh:
            by_path = {r["path"]: r.get("source", "") for r in csv.DictReader(fh)}
        found = [by_path.get(r["path"], "") for r in rows]
        if all(found):
            return np.array(found)
        if source_from == "details":
            missing = sum(not f for f in found)
            raise ValueError(f"{details}: no source for {missing} of the manifest's clips")
    elif source_from == "details":
        raise ValueError(f"--source-from details: {details} does not exist")
    if source_from in ("auto", "column") and rows and all(r.get("source") for r in rows):
        return np.array([r["source"] for r in rows])
    if source_from == "column":
        raise ValueError(f"{manifest}: --source-from column, but some rows have no 'source'")
    return np.array([_first_folder(r["path"]) for r in rows])


def load_feature_set(
    manifest: str | Path,
    cache: str | Path | None,
    *,
    feature_options: Mapping[str, Any] | None = None,
    source_from: str = "auto",
    progress: bool = True,
):
    """Return the features of a manifest's clips, from the cache when it is current.

    Parameters
    ----------
    manifest : str or Path
        CSV with at least ``path`` and ``label`` columns (paths relative to its folder).
    cache : str or Path or None
        NPZ cache file; None disables caching.
    feature_options : mapping, optional
        Fields of the feature configuration that differ from the defaults.
    source_from : str, default="auto"
        See :func:`read_sources`.
    progress : bool, default=True
        Show a progress bar while extracting.

    Returns
    -------
    kinemetric.evaluate.experiment.FeatureSet
    """
    from kinemetric.evaluate.experiment import FeatureSet

    manifest = Path(manifest)
    with manifest.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows or "path" not in rows[0] or "label" not in rows[0]:
        raise ValueError(f"{manifest}: needs a header with 'path' and 'label' and some rows")
    options = dict(feature_options or {})
    key = _cache_key(manifest, options)
    arrays = _read_cache(cache, key) if cache is not None else None
    if arrays is None:
        arrays = _extract(manifest, options, progress=progress)
        if cache is not None:
            _write_cache(cache, key, arrays)
    labels = np.array([r["label"] for r in rows])
    if arrays["vgpd"].shape[0] != len(rows):
        raise ValueError(
            f"{manifest}: features cover {arrays['vgpd'].shape[0]} clips, manifest has {len(rows)}"
        )
    return FeatureSet(
        vgpd=np.asarray(arrays["vgpd"], dtype=np.float64),
        sketch=arrays["sketch"],
        n_frames=np.asarray(arrays["n_frames_used"], dtype=np.int64),
        labels=labels,
        sources=read_sources(manifest, rows, source_from=source_from),
        paths=np.array([r["path"] for r in rows]),
        vectors=np.asarray(arrays["vectors"], dtype=np.float64),
        descriptor=str(arrays["descriptor"]),
    )


def _extract(manifest: Path, options: Mapping[str, Any], *, progress: bool) -> dict:
    """Extract every manifest clip as ``kinemetric features --manifest`` does.

    The manifest is read and checked by :func:`kinemetric.commands.features.read_manifest` and each
    clip goes through :func:`kinemetric.pipeline.extract_features`, so the cache holds the same
    numbers as that command's NPZ. Unlike that command, a clip that fails stops the evaluation:
    the protocol's splits need every labeled clip.
    """
    from kinemetric.commands.features import read_manifest
    from kinemetric.pipeline import extract_features

    config = _feature_config(options)
    clips = read_manifest(manifest)
    vgpd, vectors, sketch, n_frames = [], [], [], []
    for clip in tqdm(clips, desc="features", unit="clip", disable=not progress):
        try:
            feats = extract_features(
                clip.file, format=clip.format, skeleton=clip.skeleton, config=config
            )
        except KinemetricError as exc:
            raise KinemetricError(f"{manifest}: clip {clip.path}: {exc}") from exc
        vgpd.append(feats.vgpd)
        vectors.append(feats.vector)
        sketch.append(feats.require_sketch())
        n_frames.append(feats.n_frames_used)
    return {
        "vgpd": np.stack(vgpd).astype(np.float64),
        "vectors": np.stack(vectors).astype(np.float64),
        "descriptor": np.array(config.descriptor_key),
        "sketch": np.stack(sketch),
        "n_frames_used": np.asarray(n_frames, dtype=np.int64),
        "labels": np.array([c.label for c in clips]),
        "paths": np.array([c.path for c in clips]),
    }


def _feature_config(options: Mapping[str, Any]):
    from kinemetric.pipeline import FeatureConfig

    try:
        return FeatureConfig(**dict(options))
    except TypeError as exc:
        known = ", ".join(f.name for f in dataclasses.fields(FeatureConfig))
        raise ValueError(f"--feature-option: {exc}; the options are {known}") from exc


def _cache_key(manifest: Path, options: Mapping[str, Any]) -> str:
    h = hashlib.sha256()
    h.update(f"kinemetric-evaluate-cache/{CACHE_VERSION}\n".encode())
    h.update(manifest.read_bytes())
    details = manifest.parent / _DETAILS_FILE
    if details.is_file():
        h.update(details.read_bytes())
    h.update(json.dumps(_feature_config_dict(options), sort_keys=True, default=str).encode())
    h.update(_feature_code_fingerprint().encode())
    return h.hexdigest()


def _feature_code_fingerprint() -> str:
    """Hash of the source of the readers and the feature pipeline: new code, new cache."""
    import kinemetric

    root = Path(kinemetric.__file__).parent
    h = hashlib.sha256()
    for path in sorted([root / "pipeline.py", *root.glob("features/*.py"), *root.glob("io/*.py")]):
        if path.is_file():
            h.update(path.relative_to(root).as_posix().encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def _feature_config_dict(options: Mapping[str, Any]) -> dict[str, Any]:
    return _feature_config(options).to_dict()


def _read_cache(path: str | Path, key: str) -> dict[str, np.ndarray] | None:
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as npz:
            if str(npz["cache_key"]) != key:
                log.info("feature cache %s is for other inputs; rebuilding", path)
                return None
            return {k: npz[k] for k in npz.files if k != "cache_key"}
    except (OSError, KeyError, ValueError) as exc:
        log.warning("feature cache %s unreadable (%s); rebuilding", path, exc)
        return None


def _write_cache(path: str | Path, key: str, arrays: Mapping[str, np.ndarray]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    payload: dict[str, Any] = {"cache_key": np.array(key), **arrays}
    np.savez(tmp, **payload)
    tmp.replace(path)


def _split_items(spec: str) -> list[str]:
    """Split ``a.x=1,a.y=[1,2],b.z=3`` at the commas that start a new ``METHOD.key=``."""
    items: list[str] = []
    depth = 0
    current = ""
    for ch in spec:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            items.append(current)
            current = ""
        else:
            current += ch
    items.append(current)
    return [i for i in (s.strip() for s in items) if i]


def _parse_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def _first_folder(path: str) -> str:
    parts = PurePosixPath(path.replace("\\", "/")).parts
    return parts[0] if len(parts) > 1 else ""
