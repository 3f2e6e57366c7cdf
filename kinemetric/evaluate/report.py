"""Aggregate per-seed scores into ``report.json``, ``report.md`` and ``pr_curves.png``.

Every figure is the mean and standard deviation (``ddof=1``; 0 with a single seed) over seeds of
the per-seed mean over queries. Groups (METHOD.md sec 10.2): ``labeled`` (queries of classes some of
whose training clips were labeled) and ``unlabeled_only``; also per class, per source (the
source's queries against the whole database) and within source (against the database clips of the
query's own source only, METHOD.md sec 10.3).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from kinemetric.evaluate.metrics import RECALL_LEVELS, RetrievalScores, breakdown

__all__ = [
    "GROUPS",
    "METRICS",
    "SeedResult",
    "build_report",
    "plot_pr_curves",
    "render_markdown",
    "write_report",
]

METRICS: tuple[str, ...] = ("r_precision", "map", "nn1")
PAIRED_BASELINES: tuple[str, ...] = ("euclidean", "supervised")
_PAIRED_PARTS: tuple[str, ...] = ("overall", "labeled", "unlabeled_only", "within_source")
GROUPS: tuple[str, ...] = ("labeled", "unlabeled_only")
_METRIC_TITLES = {"r_precision": "R-precision", "map": "mAP", "nn1": "1-NN"}


@dataclass(frozen=True, eq=False)
class SeedResult:
    """Scores of one method on one seed.

    Attributes
    ----------
    method : str
        Display name of the method.
    seed : int
        Seed of the split.
    scores : RetrievalScores
        Every query against the whole database.
    query_labels, query_groups, query_sources : ndarray of shape (n_queries,)
        Class, ``"labeled"``/``"unlabeled_only"`` group and source of each query.
    within_source : RetrievalScores
        Every query against the database clips of its own source only (per-query values in the
        order of the queries).
    fit_seconds : float
        Time to fit the method on the training clips.
    embed_dims : int or None
        Dimension of the embedding the ranking used (None for query-dependent distances).
    details : dict
        Method-specific facts of the fit (JSON-ready), reported per seed.
    """

    method: str
    seed: int
    scores: RetrievalScores
    query_labels: NDArray
    query_groups: NDArray
    query_sources: NDArray
    within_source: RetrievalScores
    fit_seconds: float
    embed_dims: int | None = None
    details: dict[str, Any] = field(default_factory=dict)


def build_report(
    results: Sequence[SeedResult], *, config: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Aggregate seed results into the JSON report.

    Parameters
    ----------
    results : sequence of SeedResult
        One entry per method and seed (every method must have run on the same seeds).
    config : mapping, optional
        Run settings to record under ``"config"`` (manifest, methods' params, options).

    Returns
    -------
    dict
        ``{"seeds": [...], "n_queries": int, "methods": {name: {"r_precision": {"mean", "std"},
        "map": ..., "nn1": ..., "groups": {"labeled": {...}, "unlabeled_only": {...}},
        "per_source": ..., "within_source": ..., "per_class": ..., "pr_curve": ...,
        "per_seed": [...], "fit_seconds": ...}}, "config": {...}}``, JSON-ready (NaN as null).
    """
    if not results:
        raise ValueError("no results to report")
    methods: dict[str, list[SeedResult]] = {}
    for r in results:
        methods.setdefault(r.method, []).append(r)
    seeds = [r.seed for r in next(iter(methods.values()))]
    for name, runs in methods.items():
        if [r.seed for r in runs] != seeds:
            raise ValueError(f"method {name} ran on seeds {[r.seed for r in runs]}, not {seeds}")
    n_queries = sorted({r.scores.n_queries for r in results})
    report: dict[str, Any] = {
        "seeds": seeds,
        "n_queries": n_queries[0] if len(n_queries) == 1 else n_queries,
        "n_scored_queries": _mean([r.scores.n_scored for r in results]),
        "methods": {name: _method_entry(runs) for name, runs in methods.items()},
        "config": dict(config or {}),
    }
    report["paired"] = {
        base: {
            name: _paired(report["methods"][name], report["methods"][base])
            for name in methods
            if name != base
        }
        for base in PAIRED_BASELINES
        if base in methods
    }
    return _json_clean(report)


def render_markdown(report: Mapping[str, Any], *, title: str = "Retrieval evaluation") -> str:
    """Render the method x metric tables (mean ± std over seeds) as Markdown.

    Parameters
    ----------
    report : mapping
        As :func:`build_report` returns.
    title : str, optional
        First heading.

    Returns
    -------
    str
        Markdown text: overall table, per group, per source, within source, and per class.
    """
    methods: Mapping[str, Any] = report["methods"]
    seeds = report["seeds"]
    lines = [f"# {title}", ""]
    lines.append(
        f"Seeds {', '.join(map(str, seeds))}; {report['n_queries']} queries per seed. "
        "Mean ± std over seeds of the per-seed mean over queries."
    )
    lines += ["", "## All queries", ""]
    header = ["method", *[_METRIC_TITLES[m] for m in METRICS]]
    header += [f"R-prec {g.replace('_', '-')}" for g in GROUPS]
    header += ["R-prec within source", "fit s"]
    rows = []
    for name, entry in methods.items():
        row = [name, *[_pm(entry[m]) for m in METRICS]]
        row += [_pm(entry["groups"][g]["r_precision"]) for g in GROUPS]
        row += [_pm(entry["within_source"]["r_precision"])]
        row += [f"{entry['fit_seconds']['mean']:.2f}"]
        rows.append(row)
    lines += _table(header, rows)
    for group in GROUPS:
        lines += ["", f"## Queries of {group.replace('_', '-')} classes", ""]
        rows = [
            [name, *[_pm(entry["groups"][group][m]) for m in METRICS]]
            for name, entry in methods.items()
        ]
        lines += _table(["method", *[_METRIC_TITLES[m] for m in METRICS]], rows)
    sources = sorted({src for e in methods.values() for src in e["per_source"]})
    if sources:
        lines += [
            "",
            "## R-precision per source (queries of a source against the whole database)",
            "",
        ]
        rows = [
            [name, *[_pm(entry["per_source"].get(src, {}).get("r_precision")) for src in sources]]
            for name, entry in methods.items()
        ]
        lines += _table(["method", *sources], rows)
        lines += [
            "",
            "## Within source (each query against the database clips of its own source only)",
            "",
        ]
        header = ["method", *[_METRIC_TITLES[m] for m in METRICS]]
        header += [f"R-prec {g.replace('_', '-')}" for g in GROUPS]
        header += [f"R-prec {src}" for src in sources]
        rows = []
        for name, entry in methods.items():
            within = entry["within_source"]
            row = [name, *[_pm(within[m]) for m in METRICS]]
            row += [_pm(within["groups"][g]["r_precision"]) for g in GROUPS]
            row += [_pm(within["per_source"].get(src, {}).get("r_precision")) for src in sources]
            rows.append(row)
        lines += _table(header, rows)
    for base, rows_by_method in report.get("paired", {}).items():
        lines += [
            "",
            f"## R-precision minus {base}'s, paired by seed (mean ± std; wins/ties/losses)",
            "",
        ]
        header = ["method", *[part.replace("_", "-") for part in _PAIRED_PARTS]]
        rows = [
            [name, *[_paired_cell(diff[part]) for part in _PAIRED_PARTS]]
            for name, diff in rows_by_method.items()
        ]
        lines += _table(header, rows)
    classes = sorted({c for e in methods.values() for c in e["per_class"]})
    if classes:
        lines += ["", "## R-precision per class (mean over seeds)", ""]
        names = list(methods)
        rows = []
        for cls in classes:
            first = methods[names[0]]["per_class"].get(cls, {})
            group = first.get("group", "")
            rows.append(
                [
                    cls,
                    group.replace("_", "-"),
                    *[
                        _fmt(
                            methods[n]["per_class"].get(cls, {}).get("r_precision", {}).get("mean")
                        )
                        for n in names
                    ],
                ]
            )
        lines += _table(["class", "labeled in", *names], rows)
    return "\n".join(lines) + "\n"


def plot_pr_curves(report: Mapping[str, Any], path: str | Path) -> Path:
    """Draw the interpolated P-R curves of every method, overall and per group (cf. [LS14] Fig. 2).

    Parameters
    ----------
    report : mapping
        As :func:`build_report` returns.
    path : str or Path
        PNG file to write.

    Returns
    -------
    Path
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (("overall", "all queries"), *((g, f"{g.replace('_', '-')} classes") for g in GROUPS))
    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4.8), sharey=True)
    try:
        for ax, (key, title) in zip(axes, panels, strict=True):
            for name, entry in report["methods"].items():
                curve = entry["pr_curve"].get(key)
                if curve is None:
                    continue
                values = np.array([np.nan if v is None else v for v in curve], dtype=float)
                ax.plot(RECALL_LEVELS, values, marker="o", markersize=3, label=name)
            ax.set_title(title)
            ax.set_xlabel("recall")
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1.02)
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("interpolated precision")
        handles, names = axes[0].get_legend_handles_labels()
        n_cols = min(len(names), 6) or 1
        fig.legend(handles, names, loc="lower center", ncol=n_cols, fontsize=8, frameon=False)
        fig.suptitle(f"11-point interpolated P-R, mean over seeds {report['seeds']}")
        n_rows = -(-len(names) // n_cols) if names else 0
        fig.tight_layout(rect=(0, 0.05 + 0.04 * n_rows, 1, 1))
        path = Path(path)
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)
    return path


def write_report(
    results: Sequence[SeedResult],
    out_dir: str | Path,
    *,
    config: Mapping[str, Any] | None = None,
    title: str = "Retrieval evaluation",
) -> dict[str, Path]:
    """Write ``report.json``, ``report.md`` and ``pr_curves.png`` into ``out_dir``.

    Parameters
    ----------
    results : sequence of SeedResult
        One entry per method and seed.
    out_dir : str or Path
        Folder to write into (created if missing).
    config : mapping, optional
        Run settings recorded in the JSON.
    title : str, optional
        Heading of the Markdown report.

    Returns
    -------
    dict
        ``{"json": path, "markdown": path, "plot": path}``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = build_report(results, config=config)
    json_path = out / "report.json"
    json_path.write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")
    md_path = out / "report.md"
    md_path.write_text(render_markdown(report, title=title))
    png_path = plot_pr_curves(report, out / "pr_curves.png")
    return {"json": json_path, "markdown": md_path, "plot": png_path}


def _method_entry(runs: Sequence[SeedResult]) -> dict[str, Any]:
    entry: dict[str, Any] = _stats_block([r.scores for r in runs])
    by_group = [breakdown(r.scores, r.query_groups) for r in runs]
    entry["groups"] = {g: _stats_block([b.get(g) for b in by_group]) for g in GROUPS}
    by_source = [breakdown(r.scores, r.query_sources) for r in runs]
    entry["per_source"] = _keyed_blocks(by_source)
    within_groups = [breakdown(r.within_source, r.query_groups) for r in runs]
    entry["within_source"] = {
        **_stats_block([r.within_source for r in runs]),
        "groups": {g: _stats_block([b.get(g) for b in within_groups]) for g in GROUPS},
        "per_source": _keyed_blocks([breakdown(r.within_source, r.query_sources) for r in runs]),
    }
    by_class = [breakdown(r.scores, r.query_labels) for r in runs]
    per_class = _keyed_blocks(by_class)
    for cls, block in per_class.items():
        labeled_in = sum(
            bool(np.any((r.query_labels == cls) & (r.query_groups == "labeled"))) for r in runs
        )
        block["labeled_in_seeds"] = labeled_in
        block["group"] = f"{labeled_in}/{len(runs)} seeds"
    entry["per_class"] = per_class
    entry["pr_curve"] = {
        "recall": [float(v) for v in RECALL_LEVELS],
        "overall": _mean_curve([r.scores for r in runs]),
        **{g: _mean_curve([b.get(g) for b in by_group]) for g in GROUPS},
    }
    entry["fit_seconds"] = _stat([r.fit_seconds for r in runs])
    dims = [r.embed_dims for r in runs if r.embed_dims is not None]
    entry["embed_dims"] = _stat(dims) if dims else None
    entry["per_seed"] = [
        {
            "seed": r.seed,
            **{m: float(getattr(r.scores, m)) for m in METRICS},
            "groups": {g: {m: _value(by_group[i].get(g), m) for m in METRICS} for g in GROUPS},
            "within_source": {m: float(getattr(r.within_source, m)) for m in METRICS},
            "fit_seconds": r.fit_seconds,
            **({"details": r.details} if r.details else {}),
        }
        for i, r in enumerate(runs)
    ]
    return entry


def _paired(entry: Mapping[str, Any], base: Mapping[str, Any]) -> dict[str, Any]:
    """Per-seed R-precision differences ``entry - base`` on the same splits."""
    out = {}
    for part in _PAIRED_PARTS:
        diffs = []
        for mine, theirs in zip(entry["per_seed"], base["per_seed"], strict=True):
            a, b = _part_value(mine, part), _part_value(theirs, part)
            if a is not None and b is not None and math.isfinite(a) and math.isfinite(b):
                diffs.append(a - b)
        d = np.asarray(diffs)
        out[part] = {
            **_stat(diffs),
            "wins": int(np.sum(d > 1e-12)),
            "ties": int(np.sum(np.abs(d) <= 1e-12)),
            "losses": int(np.sum(d < -1e-12)),
        }
    return out


def _part_value(seed_entry: Mapping[str, Any], part: str) -> float | None:
    if part == "overall":
        return seed_entry["r_precision"]
    if part == "within_source":
        return seed_entry["within_source"]["r_precision"]
    return seed_entry["groups"][part]["r_precision"]


def _stats_block(scores: Sequence[RetrievalScores | None]) -> dict[str, Any]:
    block: dict[str, Any] = {m: _stat([_value(s, m) for s in scores]) for m in METRICS}
    block["n_queries"] = _mean([s.n_scored if s is not None else 0 for s in scores])
    return block


def _keyed_blocks(per_seed: Sequence[Mapping[Any, RetrievalScores]]) -> dict[str, Any]:
    keys = sorted({str(k) for d in per_seed for k in d})
    out = {}
    for key in keys:
        picked = [next((v for k, v in d.items() if str(k) == key), None) for d in per_seed]
        out[key] = _stats_block(picked)
    return out


def _value(scores: RetrievalScores | None, metric: str) -> float:
    return float("nan") if scores is None else float(getattr(scores, metric))


def _stat(values: Sequence[float]) -> dict[str, Any]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"mean": None, "std": None, "n_seeds": 0}
    std = float(np.std(v, ddof=1)) if v.size > 1 else 0.0
    return {"mean": float(np.mean(v)), "std": std, "n_seeds": int(v.size)}


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def _mean_curve(scores: Sequence[RetrievalScores | None]) -> list[float | None]:
    curves = [s.pr_curve for s in scores if s is not None and s.n_scored > 0]
    if not curves:
        return [None] * len(RECALL_LEVELS)
    return [float(v) for v in np.mean(curves, axis=0)]


def _json_clean(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_clean(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _fmt(value: float | None) -> str:
    return "–" if value is None else f"{value:.3f}"


def _pm(stat: Mapping[str, Any] | None) -> str:
    if not stat or stat.get("mean") is None:
        return "–"
    return f"{stat['mean']:.3f} ± {stat['std']:.3f}"


def _paired_cell(stat: Mapping[str, Any]) -> str:
    if stat.get("mean") is None:
        return "–"
    return (
        f"{stat['mean']:+.3f} ± {stat['std']:.3f} ({stat['wins']}/{stat['ties']}/{stat['losses']})"
    )


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines
