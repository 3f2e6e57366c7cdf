"""Label suggestions on the dev set: accuracy against coverage, and a reliability diagram.

Run ``nice -n 10 .venv/bin/python -m bench.suggestions`` (``--help`` for options). For each seed,
the labels of ``round(0.4 n)`` clips of every class (of ``n`` clips) are hidden, as in a library
being labeled; the model is trained as the training job does
(:func:`kinemetric.evaluate.selection.fit_with_validation`, the default grid, Euclidean when the
choice loses to it), every clip is embedded, and each hidden clip gets a suggestion
(:mod:`kinemetric.labeling`) with the calibrated confidence the service would show (isotonic on
held-out folds of the visible labels, :func:`kinemetric.labeling.calibrate`). The suggestions are
then scored against the hidden labels: overall accuracy, accuracy of the most confident share of
clips (coverage), and the reliability of the confidence (bins of confidence: their mean confidence
against their accuracy), pooled over seeds. Candidate methods (k-NN vote with several ``k``,
label spreading) and the Euclidean metric are scored on the same splits. Prints JSON lines, writes
``docs/results/suggestions.json`` and ``docs/results/suggestions_reliability.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from bench._devset import add_dev_arguments, load_dev_features
from kinemetric.evaluate.protocol import encode_labels, round_half_up
from kinemetric.evaluate.selection import fit_with_validation
from kinemetric.labeling import (
    DEFAULT_K,
    EUCLIDEAN_CALIBRATION,
    LEARNED_CALIBRATION,
    Suggestions,
    fit_calibration,
    propagate_labels,
    suggest_labels,
)
from kinemetric.learn import make_learner

HIDDEN_FRACTION = 0.4
COVERAGES = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
BINS = np.linspace(0.0, 1.0, 11)

Method = Callable[[np.ndarray, np.ndarray, int], Suggestions]
METHODS: dict[str, Method] = {
    "vote_k1": lambda Z, y, n: suggest_labels(Z, y, k=1, n_classes=n),
    "vote_k3": lambda Z, y, n: suggest_labels(Z, y, k=3, n_classes=n),
    "vote_k5": lambda Z, y, n: suggest_labels(Z, y, k=5, n_classes=n),
    "vote_k10": lambda Z, y, n: suggest_labels(Z, y, k=10, n_classes=n),
    "spread_k10": lambda Z, y, n: propagate_labels(Z, y, k=10, n_classes=n),
}
CHOSEN = f"vote_k{DEFAULT_K}"
SHIPPED = {"learned": LEARNED_CALIBRATION, "euclidean": EUCLIDEAN_CALIBRATION}
CALIBRATION_SEEDS = range(6)  # what LEARNED_/EUCLIDEAN_CALIBRATION were fitted on
EVALUATION_SEEDS = range(10, 30)  # disjoint from them


def hide_labels(codes: np.ndarray, seed: int, fraction: float = HIDDEN_FRACTION) -> np.ndarray:
    """Targets with the labels of ``round(fraction n)`` clips of each class hidden (``-1``).

    Every class keeps at least one visible label (the service can only suggest a known label).
    """
    rng = np.random.default_rng(seed)
    y = codes.copy()
    for cls in np.unique(codes):
        members = rng.permutation(np.flatnonzero(codes == cls))
        n_hide = min(members.size - 1, round_half_up(fraction * members.size))
        y[members[:n_hide]] = -1
    return y


def _embed(data, y: np.ndarray, seed: int, metric: str) -> tuple[np.ndarray, str]:
    """Embed every clip as the service would after training on ``y`` (or Euclidean)."""
    y_str = np.where(y >= 0, y.astype(str), "-1")
    if metric == "learned":
        result = fit_with_validation(
            data.X,
            y_str,
            data.sketch,
            data.n_frames,
            descriptor=data.descriptor,
            random_state=seed,
        )
        if not result.loses_to_euclidean:
            return result.estimator.transform(data.X), "learned"
    from kinemetric.evaluate._prescale import ScaleCache

    fit_in = ScaleCache(data.X, data.sketch, data.n_frames, data.descriptor).fit_inputs(
        "euclidean", {}
    )
    est = make_learner("euclidean", **fit_in.params).fit(fit_in.X, y_str)
    return est.transform(fit_in.prepare(data.X)), "euclidean"


def _coverage_accuracy(score: np.ndarray, right: np.ndarray) -> dict[str, float]:
    order = np.argsort(-score, kind="stable")
    out = {}
    for c in COVERAGES:
        n = max(1, round_half_up(c * score.size))
        out[f"{c:.1f}"] = float(right[order[:n]].mean())
    return out


def _one_seed(data, codes: np.ndarray, n_classes: int, seed: int) -> dict:
    y = hide_labels(codes, seed)
    hidden = np.flatnonzero(y < 0)
    row: dict = {"seed": seed, "n_hidden": int(hidden.size), "n_visible": int((y >= 0).sum())}
    for metric in ("learned", "euclidean"):
        Z, used = _embed(data, y, seed, metric)
        row[f"{metric}_metric_used"] = used
        for name, method in METHODS.items():
            if metric == "euclidean" and name != CHOSEN:
                continue
            s = method(Z, y, n_classes)
            right = (s.code == codes[s.index]).astype(float)
            row[f"{metric}/{name}"] = {
                "accuracy": float(right.mean()),
                "coverage": _coverage_accuracy(s.score, right),
                "score": s.score.tolist(),
                "right": right.tolist(),
            }
            if name == CHOSEN:
                conf = SHIPPED[metric](s.score)
                half = max(1, round_half_up(0.5 * conf.size))
                threshold = float(np.sort(conf)[::-1][half - 1])
                kept = conf >= threshold
                row[f"{metric}/{name}"].update(
                    confidence=conf.tolist(),
                    threshold_at_half=threshold,
                    covered_at_threshold=float(kept.mean()),
                    accuracy_at_threshold=float(right[kept].mean()),
                )
    return row


def _reliability(conf: np.ndarray, right: np.ndarray) -> list[dict]:
    rows = []
    which = np.clip(np.digitize(conf, BINS[1:-1]), 0, BINS.size - 2)
    for b in range(BINS.size - 1):
        mask = which == b
        if not mask.any():
            continue
        rows.append(
            {
                "bin": f"{BINS[b]:.1f}-{BINS[b + 1]:.1f}",
                "n": int(mask.sum()),
                "mean_confidence": float(conf[mask].mean()),
                "accuracy": float(right[mask].mean()),
            }
        )
    return rows


def _mean_se(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(a.std(ddof=1) / np.sqrt(a.size)) if a.size > 1 else 0.0


def _summary(rows: list[dict]) -> dict:
    keys = [k for k in rows[0] if "/" in k]
    out: dict = {"seeds": [r["seed"] for r in rows], "methods": {}}
    for key in keys:
        entry: dict = {
            "accuracy": _mean_se([r[key]["accuracy"] for r in rows]),
            "coverage": {
                c: _mean_se([r[key]["coverage"][c] for r in rows]) for c in rows[0][key]["coverage"]
            },
        }
        if "confidence" in rows[0][key]:
            conf = np.concatenate([r[key]["confidence"] for r in rows])
            right = np.concatenate([r[key]["right"] for r in rows])
            entry["reliability"] = _reliability(conf, right)
            entry["ece"] = float(
                sum(
                    b["n"] * abs(b["mean_confidence"] - b["accuracy"]) for b in entry["reliability"]
                )
                / conf.size
            )
            for f in ("threshold_at_half", "covered_at_threshold", "accuracy_at_threshold"):
                entry[f] = _mean_se([r[key][f] for r in rows])
        out["methods"][key] = entry
    out["learned_metric_activated"] = sum(r["learned_metric_used"] == "learned" for r in rows)
    return out


def _fit_constants(rows: list[dict]) -> dict:
    """Platt constants of the chosen method per metric, fitted on these seeds' hidden clips."""
    out = {}
    for metric in ("learned", "euclidean"):
        key = f"{metric}/{CHOSEN}"
        score = np.concatenate([r[key]["score"] for r in rows])
        right = np.concatenate([r[key]["right"] for r in rows])
        out[metric] = dataclasses.asdict(fit_calibration(score, right))
    return out


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4.2))
    for key, style in ((f"learned/{CHOSEN}", "o-"), (f"euclidean/{CHOSEN}", "s--")):
        rel = summary["methods"][key]["reliability"]
        ax1.plot(
            [b["mean_confidence"] for b in rel], [b["accuracy"] for b in rel], style, label=key
        )
        cov = summary["methods"][key]["coverage"]
        xs = [float(c) for c in cov]
        ax2.errorbar(
            xs,
            [cov[f"{x:.1f}"][0] for x in xs],
            yerr=[cov[f"{x:.1f}"][1] for x in xs],
            fmt=style,
            label=key,
        )
    ax1.plot([0, 1], [0, 1], ":", color="grey", label="perfect calibration")
    ax1.set(xlabel="mean confidence of the bin", ylabel="accuracy of the bin", title="Reliability")
    ax2.axhline(0.85, color="grey", linestyle=":", label="target 0.85")
    ax2.set(
        xlabel="coverage (most confident share of hidden clips)",
        ylabel="accuracy",
        title=f"Accuracy vs coverage ({len(summary['seeds'])} seeds, mean ± se)",
    )
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv: list[str] | None = None) -> int:
    """Run the seeds, print one JSON line per seed and the summary, write the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=list(EVALUATION_SEEDS),
        help="seeds (default 10..29, disjoint from the calibration seeds 0..5)",
    )
    parser.add_argument(
        "--fit-calibration",
        action="store_true",
        help="fit the Platt constants on --seeds (use --seeds 0 1 2 3 4 5) and print them",
    )
    add_dev_arguments(parser, out=True)
    args = parser.parse_args(argv)
    data = load_dev_features(args)
    classes, codes = encode_labels(data.labels)
    rows = []
    with threadpool_limits(1), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # convergence chatter of the grid's fits
        for seed in args.seeds:
            rows.append(_one_seed(data, codes, classes.size, seed))
            brief = {k: round(v["accuracy"], 3) for k, v in rows[-1].items() if "/" in k}
            print(json.dumps({"seed": seed, **brief}), flush=True)
    if args.fit_calibration:
        print(json.dumps(_fit_constants(rows), indent=1))
        return 0
    summary = _summary(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "suggestions.json").write_text(json.dumps(summary, indent=1) + "\n")
    _plot(summary, args.out / "suggestions_reliability.png")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
