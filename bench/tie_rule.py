"""Evidence for the activation tie rule: how often a k-standard-error band calls noise a change.

Run ``.venv/bin/python -m bench.tie_rule`` (``--help`` for options). For each seed, half of the
dev clips (``$KINEMETRIC_SHARED/data/mocap-dev``) lose their label, as in a library being
labeled, and :func:`kinemetric.evaluate.selection.fit_with_validation` runs the default grid
with that seed's validation split. Every non-preferred configuration is then compared with the
preferred one query by query (:func:`~kinemetric.evaluate.selection.paired_difference`), and the
chosen one with Euclidean. The configurations differ by about 0.01-0.02 R-precision on average
over seeds (RESULTS.md, "Model selection"), so on one split a rule that calls most of them
"better" or "worse" is reading noise. Prints one JSON line per seed, then the summary that
docs/RESULTS.md ("The activation tie rule") quotes.
"""

from __future__ import annotations

import argparse
import json
import warnings
from unittest import mock

import numpy as np
from threadpoolctl import threadpool_limits

import kinemetric.evaluate.selection as selection
from bench._devset import add_dev_arguments, load_dev_features


def _one_seed(data, seed: int) -> dict:
    """Per-query R-precision of every grid row on one split, reduced to paired differences."""
    rng = np.random.default_rng(seed)
    y = data.labels.astype(str).copy()
    y[rng.random(y.size) < 0.5] = "-1"  # half the clips unlabeled
    scored = []
    real = selection.evaluate_retrieval

    def capture(*args, **kwargs):
        scores = real(*args, **kwargs)
        scored.append(scores.query_r_precision)
        return scores

    with mock.patch.object(selection, "evaluate_retrieval", capture):
        result = selection.fit_with_validation(
            data.X,
            y,
            data.sketch,
            data.n_frames,
            descriptor=data.descriptor,
            random_state=seed,
            rule="best",
        )
    per_row = scored[1 : 1 + len(result.metrics["grid"])]  # after the Euclidean baseline
    versus = [selection.paired_difference(q, per_row[0]) for q in per_row[1:]]
    return {
        "seed": seed,
        "n_validation": result.metrics["n_validation"],
        "vs_preferred": [(d["mean"], d["se"]) for d in versus],
        "chosen_vs_euclidean": result.metrics["paired"]["euclidean"],
    }


def _summary(rows: list[dict]) -> dict:
    means = np.array([[m for m, _ in r["vs_preferred"]] for r in rows])  # (n_seeds, n_configs)
    ses = np.array([[s for _, s in r["vs_preferred"]] for r in rows])
    out = {
        "seeds": len(rows),
        "validation_queries_median": float(np.median([r["n_validation"] for r in rows])),
        "config_mean_diff_over_seeds": np.round(means.mean(axis=0), 4).tolist(),
        "sd_over_seeds_of_the_diff": round(float(means.std(axis=0, ddof=1).mean()), 4),
        "median_se_per_split": round(float(np.median(ses)), 4),
        "euclidean_verdicts": {
            v: sum(r["chosen_vs_euclidean"]["verdict"] == v for r in rows)
            for v in ("better", "tie", "worse")
        },
    }
    for k in (1.0, 2.0):
        out[f"called_different_at_{k:g}_se"] = {
            "better": int(np.sum(means > k * ses)),
            "worse": int(np.sum(means < -k * ses)),
            "of": int(means.size),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the seeds and print their lines and the summary."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20, help="splits 0..N-1 (default 20)")
    add_dev_arguments(parser)
    args = parser.parse_args(argv)
    data = load_dev_features(args)
    rows = []
    with threadpool_limits(1), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # convergence chatter of the grid's fits
        for seed in range(args.seeds):
            rows.append(_one_seed(data, seed))
            print(json.dumps(rows[-1]), flush=True)
    print(json.dumps(_summary(rows), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
